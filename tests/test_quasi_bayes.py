"""Quasi-Bayes (Algorithm 7): zero penalty = EM, monotone objective, exact M-step, guards."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_em import INIT_RANDOM, ITERS, RUN

from toapos.inference import em
from toapos.inference import quasi_bayes as qb
from toapos.inference.mixture_fit import fit_mixture
from toapos.models.mixture import MixtureParams, default_prior
from toapos.models.noise import component_log_probs

RUN_QB = jax.jit(qb.run_qb, static_argnames="max_iter")


@pytest.fixture(scope="module")
def x2d():
    rng = np.random.default_rng(7)
    a = rng.multivariate_normal([1.0, 2.0], np.diag([1.0, 0.25]), 300)
    b = rng.multivariate_normal([-2.0, 1.0], np.diag([1.0, 0.25]), 300)
    return jnp.asarray(np.concatenate([a, b]))


def test_zero_penalty_equals_em(x2d):
    for seed in range(2):
        p0 = INIT_RANDOM(jax.random.PRNGKey(seed), x2d, 2)
        pen = qb.zero_penalty(2, 2)
        a = RUN_QB(x2d, p0, pen, max_iter=ITERS, tol=-jnp.inf)
        b = RUN(x2d, p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=0.0)
        for u, v in zip(a.params, b.params, strict=True):
            np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(a.objective_trace, b.objective_trace, rtol=1e-10)


def test_penalised_objective_never_decreases(x2d):
    prior = default_prior(x2d, 2)
    pen = qb.penalty_from_prior(prior)
    starts = [INIT_RANDOM(jax.random.PRNGKey(s), x2d, 2) for s in range(2)]
    starts.append(jax.jit(qb.init_from_prior)(jax.random.PRNGKey(5), prior))
    for p0 in starts:
        r = RUN_QB(x2d, p0, pen, max_iter=ITERS, tol=-jnp.inf)
        tr = np.asarray(r.objective_trace)
        assert bool(r.ok) and np.all(np.isfinite(tr))
        assert np.all(np.diff(tr) >= -1e-9 * np.abs(tr[1:]))
        # the trace is the penalised objective (6.23), not the plain log-likelihood
        assert tr[-1] == pytest.approx(float(jax.jit(qb.qb_objective)(r.params, x2d, pen)),
                                       rel=1e-12)


def test_m_step_is_the_exact_maximiser(x2d):
    """The gradient of the penalised expected complete-data log-likelihood vanishes there."""
    prior = default_prior(x2d, 2)
    pen = qb.penalty_from_prior(prior)
    p0 = INIT_RANDOM(jax.random.PRNGKey(1), x2d, 2)
    log_resp, _ = jax.jit(em.e_step)(p0, x2d)
    resp = jnp.exp(log_resp)

    def q(means, covs):
        p = MixtureParams(p0.weights, means, 0.5 * (covs + jnp.swapaxes(covs, 1, 2)))
        return jnp.sum(resp * component_log_probs(p, x2d)) + qb.penalty(p, pen)

    new, ok = jax.jit(qb.qb_m_step)(x2d, resp, pen)
    g_mu, g_cov = jax.jit(jax.grad(q, argnums=(0, 1)))(new.means, new.covariances)
    assert bool(ok)
    assert float(jnp.max(jnp.abs(g_mu))) < 1e-8 and float(jnp.max(jnp.abs(g_cov))) < 1e-8
    # (6.26) pi is the EM update
    np.testing.assert_allclose(new.weights, resp.mean(0), rtol=1e-12)


def test_infeasible_a_raises_and_a_rules(x2d):
    x = np.asarray(x2d)
    bad = default_prior(x2d, 2)._replace(nu0=jnp.full((2,), -1000.0))
    with pytest.raises(ValueError, match=r"a \+ N_k <= 0"):
        fit_mixture(x, 2, method="qb", prior=bad, num_restarts=1)
    fk = fit_mixture(x, 2, method="qb", num_restarts=1)
    fd = fit_mixture(x, 2, method="qb", num_restarts=1, a_rule="D")
    assert fk.info["a"] == [2.0, 2.0] and fd.info["a"] == [2.0, 2.0]  # nu0 = 4, K = D = 2



def test_qb_does_not_collapse_on_ties():
    rng = np.random.default_rng(0)
    x = np.r_[np.zeros(40), rng.normal(0, 1, 60)]
    f1 = fit_mixture(x, 2, method="qb", num_restarts=1, init="random", a_rule="D")
    assert f1.info["a"] == [2.0, 2.0]  # nu0 = D + 2 = 3, a = nu0 - D
    fit = fit_mixture(x, 2, method="qb", num_restarts=1, init="random")
    assert fit.info["a"] == [1.0, 1.0]  # a = nu0 - K
    assert np.all(np.isfinite(fit.covariances))
    assert np.min(fit.covariances) > 1e-3  # B = Omega0 keeps the variance away from 0
    fp = fit_mixture(x, 2, method="qb", init="prior", num_restarts=1)
    assert np.isfinite(fp.log_likelihood) and fp.info["init"] == "prior"


@pytest.mark.parametrize("dim", [1, 2])
def test_weighted_qb_equals_row_expanded_and_fused_1d(x2d, dim):
    x = np.asarray(x2d)[:300, :dim]
    counts = np.random.default_rng(3).integers(0, 4, len(x))
    prior = default_prior(x, 2)
    pen = qb.penalty_from_prior(prior)
    p0 = INIT_RANDOM(jax.random.PRNGKey(2), jnp.asarray(x), 2)
    a = RUN_QB(jnp.asarray(x), p0, pen, max_iter=ITERS, tol=-jnp.inf,
               weights=jnp.asarray(counts, float))
    b = RUN_QB(jnp.asarray(np.repeat(x, counts, axis=0)), p0, pen, max_iter=ITERS, tol=-jnp.inf)
    for u, v in zip(a.params, b.params, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(a.objective_trace, b.objective_trace, rtol=1e-10)
    if dim == 1:  # the fused one-pass 1-D iteration equals the general one
        w = jnp.asarray(counts, float)
        bg = jax.jit(em.default_background)(jnp.asarray(x), w)._replace(weight=jnp.asarray(0.1))
        f = jax.jit(lambda x, w, pen, p, b: qb.make_qb_update_1d(x, w, pen)(p, b))(
            jnp.asarray(x), w, pen, p0, bg)
        g = jax.jit(qb.qb_update)(p0, jnp.asarray(x), w, pen, 0.0, bg)
        for u, v in zip(f[0], g[0], strict=True):
            np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(f[1].weight, g[1].weight, rtol=1e-10)
        np.testing.assert_allclose(f[2], g[2], rtol=1e-12)
