"""Gibbs sampler (Algorithm 6): IW draws, prior density, K = 1 conjugate posterior, recovery."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from test_selection import bimodal

from toapos.inference import gibbs
from toapos.inference.mixture_fit import fit_mixture
from toapos.models.mixture import MixtureParams, default_prior


def test_loop_free_gamma_sampler_matches_scipy():
    shapes = jnp.array([0.3, 1.0, 1.5, 7.0, 250.0])
    g = np.asarray(jax.vmap(lambda k: gibbs.sample_gamma(k, shapes))(
        jax.random.split(jax.random.PRNGKey(9), 4000)))
    for j, a in enumerate(np.asarray(shapes)):
        assert stats.kstest(g[:, j], stats.gamma(a).cdf).pvalue > 1e-3


@pytest.mark.slow
def test_inverse_wishart_moments_match_scipy():
    nu, omega = 9.0, jnp.array([[2.0, 0.5], [0.5, 1.0]])
    n = 20000
    draws = jax.vmap(lambda k: gibbs.sample_inverse_wishart(k, nu, omega))(
        jax.random.split(jax.random.PRNGKey(0), n))
    ref = stats.invwishart(df=nu, scale=np.asarray(omega))
    ref_draws = ref.rvs(size=n, random_state=1)
    mean = np.asarray(draws).mean(0)
    se = np.asarray(draws).std(0) / np.sqrt(n)
    assert np.all(np.abs(mean - ref.mean()) < 5 * se)
    # second moments of the precision: E[S^-1] = nu Omega^-1 (Wishart mean)
    prec = np.linalg.inv(np.asarray(draws))
    se_p = prec.std(0) / np.sqrt(n)
    assert np.all(np.abs(prec.mean(0) - nu * np.linalg.inv(omega)) < 5 * se_p)
    assert np.all(np.abs(np.var(np.asarray(draws)[:, 0, 0]) / np.var(ref_draws[:, 0, 0]) - 1) < 0.2)


def test_log_prior_matches_scipy():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(50, 2)))
    prior = default_prior(x, 2, alpha0=1.5)
    p = jax.jit(gibbs.sample_prior)(jax.random.PRNGKey(3), prior)
    want = stats.dirichlet(np.asarray(prior.alpha0)).logpdf(np.asarray(p.weights))
    for k in range(2):
        cov = np.asarray(p.covariances[k])
        want += stats.multivariate_normal(np.asarray(prior.m0[k]),
                                          cov / float(prior.tau[k])).logpdf(np.asarray(p.means[k]))
        want += stats.invwishart(df=float(prior.nu0[k]),
                                 scale=np.asarray(prior.omega0[k])).logpdf(cov)
    assert float(jax.jit(gibbs.log_prior)(p, prior)) == pytest.approx(want, rel=1e-10)


@pytest.mark.slow
def test_empty_component_draws_from_prior():
    """With N_k = 0 (6.18)-(6.19) reduce to the prior: standardised mean ~ N(0, I)."""
    x = jnp.asarray(np.random.default_rng(1).normal(size=(40, 2)))
    prior = default_prior(x, 2)
    labels = jnp.zeros(40, dtype=jnp.int32)  # component 1 empty
    n = 4000
    p, nk = jax.vmap(lambda k: gibbs.sample_params_given_labels(k, x, labels, prior))(
        jax.random.split(jax.random.PRNGKey(2), n))
    assert np.all(np.asarray(nk)[:, 1] == 0)
    chol = np.linalg.cholesky(np.asarray(p.covariances[:, 1]))
    z = np.linalg.solve(chol, (np.asarray(p.means[:, 1]) - np.asarray(prior.m0[1]))[..., None])
    z = z[..., 0] * np.sqrt(float(prior.tau[1]))
    assert np.all(np.abs(z.mean(0)) < 5 / np.sqrt(n)) and np.all(np.abs(z.var(0) - 1) < 0.1)
    prec = np.linalg.inv(np.asarray(p.covariances[:, 1]))
    want = float(prior.nu0[1]) * np.linalg.inv(np.asarray(prior.omega0[1]))
    assert np.all(np.abs(prec.mean(0) - want) < 5 * prec.std(0) / np.sqrt(n))


# the same data shape and sampler sizes as tests/test_selection.py (one compile per K)
GIBBS = {"num_chains": 2, "num_warmup": 10, "num_samples": 50}


def test_k1_matches_conjugate_niw_posterior():
    """K = 1: Normal-inverse-gamma posterior (6.18)-(6.19) in closed form."""
    x = bimodal(3)
    prior = default_prior(x, 1, tau=0.5)
    fit = fit_mixture(x, 1, method="gibbs", prior=prior, seed=4, **GIBBS)
    n = len(x)
    tau, m0, nu0, om = (float(prior.tau[0]), float(prior.m0[0, 0]), float(prior.nu0[0]),
                        float(prior.omega0[0, 0, 0]))
    xbar = x.mean()
    psi = om + np.sum((x - xbar) ** 2) + n * tau / (n + tau) * (m0 - xbar) ** 2
    nu = nu0 + n
    mean_var = psi / (nu - 1 - 1)  # inverse-gamma mean, D = 1
    mean_mu = (tau * m0 + n * xbar) / (tau + n)
    mu = fit.samples["means"].reshape(-1)
    var = fit.samples["covariances"].reshape(-1)
    m = len(mu)
    # K = 1: labels are fixed, so draws are independent: MCSE = sd / sqrt(S)
    assert abs(mu.mean() - mean_mu) < 4 * mu.std() / np.sqrt(m)
    assert abs(var.mean() - mean_var) < 4 * var.std() / np.sqrt(m)
    sd_var = mean_var * np.sqrt(2 / (nu - 4))  # sd of an inverse gamma with shape nu/2
    assert var.std() == pytest.approx(sd_var, rel=0.35)
    assert mu.var() == pytest.approx(mean_var / (tau + n), rel=0.35)  # Var(mu) = E[s2]/(tau+N)
    np.testing.assert_allclose(fit.weights, [1.0])


def test_two_component_fit_aligned_and_recovers():
    x = bimodal(5)
    n = len(x)
    fit = fit_mixture(x, 2, method="gibbs", seed=1, **GIBBS)
    assert fit.samples["means"].shape == (2, 50, 2, 1)
    assert fit.samples["covariances"].shape == (2, 50, 2, 1, 1)
    # every chain, every draw carries the same labelling after alignment
    per_chain = fit.samples["means"].mean(axis=1)
    np.testing.assert_allclose(per_chain[0], per_chain[1], atol=0.5)
    order = np.argsort(fit.means[:, 0])
    np.testing.assert_allclose(fit.means[order, 0], [0.0, 8.0], atol=5 * 1.5 / np.sqrt(n / 2))
    np.testing.assert_allclose(fit.weights, [0.5, 0.5], atol=5 * np.sqrt(0.25 / n))
    assert np.isfinite(fit.log_likelihood) and fit.info["max_r_hat"] < 1.1
    raw = {k: jnp.asarray(v) for k, v in fit.samples.items()}
    est, _ = gibbs.point_estimate(MixtureParams(**raw), jnp.std(jnp.asarray(x)[:, None], 0),
                                 how="last")
    np.testing.assert_allclose(est.means, fit.samples["means"][0, -1])
    assert np.isfinite(fit.objective_trace).all()
