"""Gibbs sampler (Algorithm 6): IW draws, prior density, K = 1 conjugate posterior, recovery."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from test_selection import bimodal

from toapos.inference import em, gibbs
from toapos.inference.mixture_fit import fit_mixture
from toapos.models.mixture import MixtureParams, default_prior
from toapos.models.noise import component_log_probs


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
    fit = fit_mixture(x, 1, method="gibbs", prior=prior, seed=4, outliers=None, **GIBBS)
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


def test_two_component_fit_matches_the_posterior_given_the_labels():
    """Two clusters 8 apart (sd 1 and 1.5): the labels are all but certain (split at 4), so the
    posterior is the conjugate one given them (6.18)-(6.19): E[pi_k] = (alpha0 + N_k) /
    (K alpha0 + N), E[mu_k] = (tau m0 + N_k xbar_k) / (tau + N_k), E[Sigma_k] = psi_k /
    (nu0 + N_k - 2).  The aligned posterior means agree within 4 Monte Carlo standard errors
    (effective size at least half the draws), the draws' spread with the posterior sd, and every
    aligned draw keeps one labelling."""
    x = bimodal(5)
    prior = default_prior(x, 2)
    fit = fit_mixture(x, 2, method="gibbs", seed=1, prior=prior, outliers=None, **GIBBS)
    assert fit.info["max_r_hat"] < 1.1
    mu = fit.samples["means"][..., 0]  # (chains, draws, K)
    s = mu.shape[0] * mu.shape[1]
    lo, hi = np.argsort(fit.means[:, 0])
    assert np.all(mu[..., lo] < 4.0) and np.all(mu[..., hi] > 4.0)
    tau, m0, nu0, om, alpha0 = (float(prior.tau[0]), float(prior.m0[0, 0]),
                                float(prior.nu0[0]), float(prior.omega0[0, 0, 0]),
                                float(prior.alpha0[0]))
    for k, rows in ((lo, x < 4.0), (hi, x >= 4.0)):
        n_k, xbar = rows.sum(), x[rows].mean()
        psi = om + np.sum((x[rows] - xbar) ** 2) + n_k * tau / (n_k + tau) * (m0 - xbar) ** 2
        var = psi / (nu0 + n_k - 2)
        a, b = alpha0 + n_k, alpha0 + len(x) - n_k
        want = {"weights": (a / (a + b), np.sqrt(a * b / ((a + b) ** 2 * (a + b + 1)))),
                "means": ((tau * m0 + n_k * xbar) / (tau + n_k), np.sqrt(var / (tau + n_k))),
                "covariances": (var, var * np.sqrt(2 / (nu0 + n_k - 4)))}
        got = {"weights": fit.weights[k], "means": fit.means[k, 0],
               "covariances": fit.covariances[k, 0, 0]}
        draws = {"weights": fit.samples["weights"][..., k], "means": mu[..., k],
                 "covariances": fit.samples["covariances"][..., k, 0, 0]}
        for name, (mean, sd) in want.items():
            assert abs(got[name] - mean) < 4 * sd * np.sqrt(2 / s), (name, k, got[name], mean)
            assert np.std(draws[name]) == pytest.approx(sd, rel=0.35), (name, k)


# ---- the fused sweep behind run_chain: each ingredient against an independent reference ----


def _splitmix64_python(seed, i):
    """Reference SplitMix64 (Steele, Lea & Flood 2014) in Python integers: i-th output."""
    mask = (1 << 64) - 1
    z = (seed + i * 0x9E3779B97F4A7C15) & mask
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
    return z ^ (z >> 31)


def test_splitmix64_stream_matches_reference_and_is_uniform():
    seed = 0x1234_5678_9ABC_DEF0
    got = np.asarray(gibbs._splitmix64(jnp.uint64(seed), jnp.arange(1, 6, dtype=jnp.uint64)))
    assert [int(v) for v in got] == [_splitmix64_python(seed, i) for i in range(1, 6)]
    assert _splitmix64_python(0, 1) == 0xE220A8397B1DCDAF  # first output of seed 0 (splitmix64.c)
    stream = gibbs._make_stream(jax.random.PRNGKey(0))
    u = np.asarray(jax.vmap(lambda t: gibbs._stream_uniforms(stream, t, 500, jnp.float64))(
        jnp.arange(40)))
    assert u.min() > 0 and u.max() < 1
    assert stats.kstest(u.ravel(), "uniform").pvalue > 1e-3
    # consecutive sweeps and neighbouring points are uncorrelated (|r| < 5 / sqrt(n))
    assert abs(np.corrcoef(u[:-1].ravel(), u[1:].ravel())[0, 1]) < 5 / np.sqrt(u[1:].size)
    assert abs(np.corrcoef(u[:, :-1].ravel(), u[:, 1:].ravel())[0, 1]) < 5 / np.sqrt(u.size)
    f32 = np.asarray(gibbs._bits_to_uniform(jnp.asarray(got), jnp.float32))
    assert f32.dtype == np.float32 and np.all((f32 > 0) & (f32 < 1))
    # without a SplitMix64 seed the stream falls back to jax.random
    fb = gibbs._stream_uniforms(gibbs._Stream(None, jax.random.PRNGKey(1)), jnp.asarray(3), 64,
                                jnp.float64)
    assert fb.shape == (64,) and bool(jnp.all((fb > 0) & (fb < 1)))


@pytest.mark.parametrize("d", [1, 2, 3])
def test_unrolled_cholesky_and_triangular_inverse(d, rng):
    a = rng.normal(size=(4, d, d))
    spd = a @ np.swapaxes(a, -1, -2) + d * np.eye(d)
    chol = np.asarray(gibbs._chol_small(jnp.asarray(spd)))
    np.testing.assert_allclose(chol, np.linalg.cholesky(spd), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(gibbs._tri_inv_small(jnp.asarray(chol))),
                               np.linalg.inv(chol), rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def mixture_case():
    """2-D data, a 3-component state and random labels, in standardised coordinates."""
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(60, 2)) * [3.0, 0.5] + [10.0, -2.0])
    prior = default_prior(x, 3, tau=0.3)
    params = jax.jit(gibbs.sample_prior)(jax.random.PRNGKey(5), prior)
    c, s = jax.jit(gibbs._standardise)(x)
    return x, prior, params, c, s, jnp.asarray(rng.integers(0, 3, 60))


def test_feature_coefficients_give_component_log_densities(mixture_case):
    x, prior, params, c, s, _ = mixture_case

    @partial(jax.jit, static_argnames="k")  # one program per k, not a compile per primitive
    def run(params, x, c, s, k):
        z = (x - c) / s
        pz = gibbs._params_to_z(params, c, s)
        phi = gibbs._features(z)
        logit = (gibbs._coefficients_from_params(pz) @ phi).T  # (N, K)
        sub = MixtureParams(pz.weights[:k] / jnp.sum(pz.weights[:k]), pz.means[:k],
                            pz.covariances[:k])
        _, ll = gibbs._label_pass(gibbs._coefficients_from_params(sub), phi, phi.sum(1),
                                  jnp.full((60,), 0.5))
        return logit, component_log_probs(pz, z), ll, em.log_likelihood(sub, z)

    for k in (1, 2, 3):
        logit, want, ll, ll_want = run(params, x, c, s, k)
        np.testing.assert_allclose(logit, want, rtol=1e-10)
        # the label pass returns log p(z | psi), which is log p(x | psi) + N sum log s
        assert float(ll) == pytest.approx(float(ll_want), rel=1e-12)


@pytest.mark.parametrize("k", [2, 3])
def test_label_pass_draws_the_conditional_6_17(k, mixture_case):
    """Label frequencies over many uniforms match the responsibilities (6.17) point by point."""
    x, _, params, c, s, _ = mixture_case

    @jax.jit
    def setup(params, x, c, s):  # one program, not a compile per primitive
        z = (x - c) / s
        pz = gibbs._params_to_z(params, c, s)
        pz = MixtureParams(pz.weights[:k] / jnp.sum(pz.weights[:k]), pz.means[:k],
                           pz.covariances[:k])
        return (gibbs._coefficients_from_params(pz), gibbs._features(z),
                jax.nn.softmax(component_log_probs(pz, z), axis=1))

    coef, phi, resp = setup(params, x, c, s)
    eye = jnp.asarray(np.eye(60))

    def counts(u):  # N_k of each single point: push phi = e_n through the pass
        return jax.vmap(lambda e: gibbs._label_pass(coef, phi * e, (phi * e).sum(1), u)[0][:, 0])(
            eye)

    m = 4000
    u = jax.random.uniform(jax.random.PRNGKey(2), (m, 60), minval=1e-12)
    freq = np.asarray(jax.jit(lambda u: jnp.mean(jax.vmap(counts)(u), axis=0))(u))  # (N, K)
    resp = np.asarray(resp)
    assert np.all(np.abs(freq - resp) < 5 * np.sqrt(resp * (1 - resp) / m) + 1e-9)


def test_posterior_hyperparameters_match_direct_formulas(mixture_case):
    """(6.18b), (6.19a-c) from the feature statistics equal the one-hot formulas in data units."""
    x, prior, _, c, s, labels = mixture_case
    z = (x - c) / s
    onehot = jax.nn.one_hot(labels, 3, dtype=x.dtype)
    stats_ = onehot.T @ gibbs._features(z).T
    nk, nu, scale, post_mean, kappa = gibbs._posterior_hyper(stats_, gibbs._prior_to_z(prior, c, s))
    ss = np.outer(s, s)
    for k in range(3):
        xk = np.asarray(x)[np.asarray(labels) == k]
        n = len(xk)
        ebar = xk.mean(0)
        tau, m0 = float(prior.tau[k]), np.asarray(prior.m0[k])
        theta = (xk - ebar).T @ (xk - ebar) + n * tau / (n + tau) * np.outer(m0 - ebar, m0 - ebar)
        assert float(nk[k]) == n and float(nu[k]) == float(prior.nu0[k]) + n
        np.testing.assert_allclose(np.asarray(scale[k]) * ss, np.asarray(prior.omega0[k]) + theta,
                                   rtol=1e-10)
        np.testing.assert_allclose(c + s * np.asarray(post_mean[k]),
                                   (tau * m0 + n * ebar) / (tau + n), rtol=1e-10)
        assert float(kappa[k]) == pytest.approx(tau + n)


def test_param_pass_coefficients_match_its_draws(mixture_case):
    """The precision/log-det carried to the next label pass are those of the drawn covariances."""
    x, prior, _, c, s, labels = mixture_case
    z = (x - c) / s
    stats_ = jax.nn.one_hot(labels, 3, dtype=x.dtype).T @ gibbs._features(z).T
    n_gamma, n_norm = gibbs._num_param_uniforms(3, 2)
    u = jax.random.uniform(jax.random.PRNGKey(4), (gibbs._UNIFORMS_PER_GAMMA * n_gamma + n_norm,),
                           minval=1e-12)
    coef, p, nk = gibbs._param_pass(stats_, u, gibbs._prior_to_z(prior, c, s))
    np.testing.assert_allclose(np.asarray(coef), np.asarray(gibbs._coefficients_from_params(p)),
                               rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(p.weights).sum(), 1.0)
    assert np.all(np.linalg.eigvalsh(np.asarray(p.covariances)) > 0)


def test_relabelling_equals_the_plain_fixed_point_iteration():
    """relabel_chains (feature rows, early stop) = align_to_reference iterated 10 times."""
    from toapos.inference.relabel import align_to_reference, relabel_chains

    x = jnp.asarray(bimodal(2)[:, None])
    k = 3  # label switching happens often from prior starts with K = 3
    raw = jax.jit(gibbs.fit_gibbs, static_argnames=("num_chains", "num_warmup", "num_samples",
                                                    "init"))(
        jax.random.PRNGKey(k), x, default_prior(x, k), num_chains=2, num_warmup=0,
        num_samples=60, init="prior")
    scale = jnp.asarray(np.std(np.asarray(x), axis=0))
    want, perms = jax.jit(relabel_chains)(raw.params, scale)
    flat = jax.tree.map(lambda a: np.asarray(a).reshape((-1,) + a.shape[2:]), raw.params)
    ref = jax.tree.map(lambda a: np.asarray(a)[0, -1], raw.params)

    @jax.jit
    def align_then_mean(flat, ref):
        aligned, plain = align_to_reference(flat, ref, scale)
        return jax.tree.map(lambda a: jnp.mean(a, axis=0), aligned), plain

    for _ in range(10):  # the plain fixed point: align to the reference, then to the mean
        ref, plain = align_then_mean(flat, ref)
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(perms).reshape(plain.shape))
    assert len(np.unique(np.asarray(perms).reshape(-1, k), axis=0)) > 1  # relabelling did work
    _, got = jax.jit(gibbs.point_estimate)(raw.params, scale)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("d", [1, 2])
def test_unconstrained_map_round_trip_and_jacobian(d, rng):
    """u(psi) inverts, and log|d psi / d u| equals the autodiff log-determinant of the map
    u -> (pi_1..pi_{K-1}, mu, vech Sigma)."""
    k = 3
    u = jnp.asarray(rng.normal(size=gibbs.num_unconstrained(k, d)) * 0.5)
    iu, ju = np.tril_indices(d)

    def flat(v):
        p, _, _ = gibbs.from_unconstrained(v, k, d)
        return jnp.concatenate([p.weights[:-1], p.means.reshape(-1),
                                p.covariances[:, iu, ju].reshape(-1)])

    @jax.jit  # one program, not an eager compile per primitive (compilation is the cost)
    def run(v):
        params, chol, log_jac = gibbs.from_unconstrained(v, k, d)
        return (params, chol, log_jac, gibbs.to_unconstrained(params),
                jax.jacfwd(flat)(v))

    params, chol, log_jac, back, jac = run(u)
    np.testing.assert_allclose(back, u, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(chol) @ np.swapaxes(np.asarray(chol), -1, -2),
                               params.covariances, rtol=1e-12)
    want = np.linalg.slogdet(np.asarray(jac))[1]
    assert float(log_jac) == pytest.approx(want, rel=1e-10)


def test_mh_weight_is_posterior_over_proposal(rng):
    """The independence sampler's log weight = log p(e|psi) + log p(psi) (models.mixture, checked
    against scipy) + log|d psi/d u| - log q(u): each piece from an independent route."""
    from toapos.models import mixture as mm

    k, d = 2, 1
    x = jnp.asarray(bimodal(1)[:, None])
    prior = default_prior(x, k)
    p_dim = gibbs.num_unconstrained(k, d)
    q = gibbs.Proposal(jnp.zeros(1), jnp.zeros((1, p_dim)), jnp.asarray(np.eye(p_dim)[None] * 2.0),
                       jnp.asarray(5.0))

    @jax.jit
    def pieces(u):  # the sampler's weight and each independent piece, one program
        c, s = gibbs._standardise(x)
        z = (x - c) / s
        prior_z = gibbs._prior_to_z(prior, c, s)
        params, chol, log_jac = gibbs.from_unconstrained(u, k, d)
        coef, rest = gibbs._target_terms(prior_z, q, params, chol, log_jac, u)
        _, _, ll = gibbs._log_lik_rows(coef @ gibbs._features(z))
        return (ll + rest, em.log_likelihood(params, z), mm.log_prior(params, prior_z), log_jac,
                gibbs._proposal_log_prob(q, u))

    for _ in range(3):
        u = jnp.asarray(rng.normal(size=p_dim))
        got, ll_e, log_prior, log_jac, log_q_kept = (float(v) for v in pieces(u))
        log_q = stats.multivariate_t(np.zeros(p_dim), 4.0 * np.eye(p_dim), df=5).logpdf(
            np.asarray(u))
        want = ll_e + log_prior + log_jac - log_q
        norm = log_q_kept - log_q  # the dropped constant
        assert got + norm == pytest.approx(want, rel=1e-9)


def _assert_conjugate_k1(draws, x, prior):
    """K = 1 draws (after 100 burn-in) against the conjugate posterior's mean of mu and of the
    variance, within 4 Monte Carlo standard errors (ArviZ's ESS)."""
    import arviz as az

    n, xs = x.shape[0], np.asarray(x[:, 0])
    tau, m0, nu0, om = (float(prior.tau[0]), float(prior.m0[0, 0]), float(prior.nu0[0]),
                        float(prior.omega0[0, 0, 0]))
    xbar = xs.mean()
    psi = om + np.sum((xs - xbar) ** 2) + n * tau / (n + tau) * (m0 - xbar) ** 2
    want = {"mu": (tau * m0 + n * xbar) / (tau + n), "var": psi / (nu0 + n - 2)}
    got = {"mu": np.asarray(draws.means)[:, 100:, 0, 0],
           "var": np.asarray(draws.covariances)[:, 100:, 0, 0, 0]}
    for name, v in got.items():
        mcse = v.std() / np.sqrt(float(az.ess(v)))
        assert abs(v.mean() - want[name]) < 4 * mcse, name


def _k1_case():
    """K = 1 data, prior, a deliberately poor proposal and 4 chain starts."""
    x = jnp.asarray(bimodal(3)[:, None])
    prior = default_prior(x, 1, tau=0.5)
    p_dim = gibbs.num_unconstrained(1, 1)
    q = gibbs.Proposal(jnp.zeros(1), jnp.full((1, p_dim), 0.3), jnp.eye(p_dim)[None] * 0.5,
                       jnp.asarray(7.0))
    start = MixtureParams(jnp.ones((4, 1)), jnp.zeros((4, 1, 1)), jnp.ones((4, 1, 1, 1)))
    return x, prior, q, start


def test_imh_kernel_k1_matches_conjugate_posterior():
    """K = 1 through the MH-within-Gibbs kernel (a deliberately poor proposal): the draws
    still follow the Normal-inverse-gamma posterior (6.18)-(6.19) (MCSE from ArviZ's ESS)."""
    x, prior, q, start = _k1_case()
    draws, _, _, acc, _ = gibbs._mwg_chains(jax.random.split(jax.random.PRNGKey(0), 4), x,
                                            prior, start, q, None, jnp.zeros(4),
                                            num_sweeps=600, num_moves=2)
    assert 0.0 < float(jnp.mean(acc[..., 0])) < 1.0 and float(jnp.max(acc[..., 1])) == 0.0
    _assert_conjugate_k1(draws, x, prior)


def test_mh_program_in_blocks_padded_and_with_the_moves_off():
    """One compiled MH program serves every phase of a fit [N-51]: (a) three calls of 200
    sweeps, each continuing the stream and the state of the last, with the proposal padded by
    two components of weight 0, give the draws of one call of 600 sweeps with the plain
    proposal (the program of test_imh_kernel_k1_matches_conjugate_posterior); (b) the same
    block program with the moves off accepts nothing and is Algorithm 6 alone: K = 1 draws
    from the Normal-inverse-gamma posterior (6.18)-(6.19)."""
    x, prior, q, start = _k1_case()
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    whole = gibbs._mwg_chains(keys, x, prior, start, q, None, jnp.zeros(4), num_sweeps=600,
                              num_moves=2)
    sizes = {"num_moves": 2, "move_w0": False, "num_rw": 0, "symmetric": False}
    padded = gibbs._pad_proposal(q, 3)
    assert padded.loc.shape == (3, q.loc.shape[1])
    # w0 None, as fit_gibbs_imh passes it without a background: the blocks after the first
    # continue from None (no w0 draws), so a w0 array in the first call compiled it twice
    before = gibbs._mwg_chains._cache_size()
    blocks = gibbs._run_blocks(keys, x, prior, start, padded, None, None, None,
                               num_sweeps=600, block=200, sizes=sizes)
    for a, b in zip(jax.tree.leaves(blocks[0]), jax.tree.leaves(whole[0]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(blocks[3], whole[3])
    off = gibbs._run_blocks(keys, x, prior, start, padded, None, None, None,
                            num_sweeps=600, block=200, sizes=sizes, moves_on=False)
    assert gibbs._mwg_chains._cache_size() - before == 1  # one program for all six calls
    assert float(np.max(off[3])) == 0.0
    _assert_conjugate_k1(MixtureParams(*off[0]), x, prior)


def test_one_component_proposal_is_the_em_fit_in_closed_form(rng):
    """J = 1: fit_proposal's closed form (no EM to compile) is EM's one-component fit of the
    whitened draws, mapped back (em.fit_em, reg_covar 1e-3, the inflation 1.2)."""
    k, d, m = 2, 1, 300
    draws = MixtureParams(jnp.asarray(rng.dirichlet([5.0, 5.0], m)),
                          jnp.asarray(rng.normal(size=(m, k, d)) + [[0.0], [3.0]]),
                          jnp.asarray(np.exp(rng.normal(size=(m, k, d, 1)) * 0.2)))
    x = jnp.asarray(bimodal(2)[:, None])
    q = gibbs._fit_proposal_jit(jax.random.PRNGKey(0), draws, x, num_components=1)
    c, s = gibbs._standardise(x)
    u = jax.jit(jax.vmap(lambda p: gibbs.to_unconstrained(gibbs._params_to_z(p, c, s))))(draws)
    root = np.linalg.cholesky(np.cov(np.asarray(u), rowvar=False))
    mean = np.asarray(u).mean(0)
    w = np.linalg.solve(root, (np.asarray(u) - mean).T).T
    best, _ = jax.jit(lambda key, w: em.fit_em(key, w, 1, num_restarts=1, init="kmeans++",
                                               reg_covar=1e-3))(jax.random.PRNGKey(0),
                                                                jnp.asarray(w))
    want_cov = 1.44 * root @ np.asarray(best.params.covariances[0]) @ root.T
    np.testing.assert_allclose(q.loc[0], mean + root @ np.asarray(best.params.means[0]),
                               rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(q.chol[0] @ q.chol[0].T, want_cov, rtol=1e-6, atol=1e-10)


def test_joint_is_the_default_and_imh_alg6_stay_available():
    """The three kernels through fit_mixture; the default's run (4 adaptation stages of 10,
    20 kept, thinned by 8) compiles its MH program once, its refits at most twice (J = 1 and
    J), its relabelling once, and a second run of the same shapes nothing [N-51]; its kept
    draws are draws 8, 16, 24, ... of the same run unthinned (one stream, the same block
    program) [N-66]."""
    x = bimodal(5)
    programs = (gibbs._mwg_chains, gibbs._refit_jit, gibbs._relabel_jit)
    before = [f._cache_size() for f in programs]
    sizes = {"num_chains": 2, "num_warmup": 50, "num_samples": 20}
    fit = fit_mixture(x, 2, method="gibbs", seed=1, **sizes)
    after = [f._cache_size() for f in programs]
    new = [b - a for a, b in zip(before, after, strict=True)]
    assert new[0] <= 1 and new[1] <= 2 and new[2] <= 2, new  # relabel: the fits', the draws'
    fit_mixture(x, 2, method="gibbs", seed=2, **sizes)
    assert [f._cache_size() for f in programs] == after
    assert fit.info["thin"] == gibbs._MH_KERNELS["joint"]["thin"] == 8
    assert gibbs.default_sizes() == (16, 500) and gibbs.default_sizes("alg6") == (8, 1000)
    xj = jnp.asarray(x[:, None])
    bg, _ = em.prepare_background(xj, 2, "uniform")
    prior = default_prior(xj, 2, weights=em.init_weights(xj, None, bg))
    settings = {**gibbs._MH_KERNELS["joint"], "thin": 1}
    _, _, w0_long = gibbs.fit_gibbs_imh(jax.random.key(1, impl="rbg"), xj, prior, num_chains=2,
                                        num_warmup=50, num_samples=160, background=bg,
                                        **settings)
    np.testing.assert_allclose(fit.samples["outlier_weight"], np.asarray(w0_long)[:, 7::8],
                               rtol=1e-12)
    with pytest.raises(ValueError, match="thin"):
        gibbs.fit_gibbs_imh(jax.random.key(1, impl="rbg"), xj, prior, num_chains=2,
                            num_warmup=50, num_samples=20, background=bg, **settings | {"thin": 0})
    assert fit.info["kernel"] == "joint" and 0.0 < fit.info["acceptance"] <= 1.0
    assert fit.info["acceptance_random_walk"] == 0.0
    imh = fit_mixture(x, 2, method="gibbs", seed=1, kernel="imh", **GIBBS)
    ref = gibbs.fit_mixture_gibbs(x[:, None], 2, seed=1, kernel="alg6", **GIBBS)
    assert imh.info["kernel"] == "imh" and 0.0 < imh.info["acceptance"] <= 1.0
    assert ref.info["kernel"] == "alg6" and "acceptance" not in ref.info
    for f, m in ((fit, 20), (imh, 50), (ref, 50)):
        inv = f.info["invariant"]
        assert inv["log_likelihood"].shape == (2, m) and inv["log_density"].shape == (2, m, 5)
        assert np.isfinite(f.info["r_hat_max_invariant"])
        assert f.converged == (max(f.info["r_hat_max"], f.info["r_hat_max_invariant"]) < 1.01)
    with pytest.raises(ValueError, match="kernel"):
        gibbs.fit_mixture_gibbs(x[:, None], 2, kernel="nope")
    with pytest.raises(ValueError, match="kernel"):
        fit_mixture(x, 2, method="em", kernel="alg6")


@pytest.mark.parametrize("d", [1, 2])
def test_relabelling_u_is_the_permuted_mixture(d, rng):
    """sigma(u) (permute_unconstrained and its matrix) is u of the mixture whose component k is
    the old component perm[k]; the map keeps a trailing w0 and has |det| = 1 (so the target
    density in u is label-symmetric, N-51)."""
    k = 3
    p_psi = gibbs.num_unconstrained(k, d)
    u = jnp.asarray(rng.normal(size=p_psi + 1) * 0.5)
    maps = gibbs._permutation_maps(k, d, p_psi + 1)
    for perm, a in zip(gibbs._permutations(k), maps, strict=True):
        v = gibbs.permute_unconstrained(u, jnp.asarray(perm), k, d)
        np.testing.assert_allclose(a @ np.asarray(u), v, rtol=1e-12, atol=1e-12)
        got, _, _ = gibbs.from_unconstrained(v[:p_psi], k, d)
        want, _, _ = gibbs.from_unconstrained(u[:p_psi], k, d)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, np.asarray(w)[perm], rtol=1e-10, atol=1e-12)
        assert float(v[-1]) == float(u[-1])
        assert abs(np.linalg.det(a)) == pytest.approx(1.0)


def test_symmetrised_proposal_density_is_the_average_over_labellings(rng):
    """log q_sym(u) = log (1/K!) sum_sigma q(sigma u) with q a mixture of multivariate t's
    (scipy), up to the constant that _proposal_log_prob drops."""
    k, d = 3, 1
    p = gibbs.num_unconstrained(k, d) + 1
    chol = np.stack([np.tril(rng.normal(size=(p, p)) * 0.2) + np.eye(p) for _ in range(2)])
    loc = rng.normal(size=(2, p))
    q = gibbs.Proposal(jnp.log(jnp.asarray([0.3, 0.7])), jnp.asarray(loc), jnp.asarray(chol),
                       jnp.asarray(5.0))
    q_inv = jnp.asarray(np.linalg.inv(chol))
    maps = jnp.asarray(gibbs._permutation_maps(k, d, p))
    const = stats.multivariate_t(np.zeros(p), np.eye(p), df=5).logpdf(np.zeros(p))
    for _ in range(3):
        u = rng.normal(size=p)
        dens = [sum(w * stats.multivariate_t(loc[j], chol[j] @ chol[j].T, df=5).pdf(a @ u)
                    for j, w in enumerate((0.3, 0.7))) for a in np.asarray(maps)]
        want = np.log(np.mean(dens))
        got = float(gibbs._proposal_log_prob_sym(q, q_inv, maps, jnp.asarray(u)))
        assert got + const - np.log(len(dens)) == pytest.approx(want, rel=1e-9)
        ident = float(gibbs._proposal_log_prob_sym(q, q_inv, maps[:1], jnp.asarray(u)))
        assert ident == pytest.approx(float(gibbs._proposal_log_prob(q, jnp.asarray(u))),
                                      rel=1e-10)


def test_random_walk_moves_k1_match_conjugate_posterior():
    """K = 1 through random-walk moves alone (no independence move, no Gibbs sweep): the
    Normal-inverse-gamma posterior (6.18)-(6.19) (MCSE from ArviZ's ESS)."""

    x = jnp.asarray(bimodal(3)[:, None])
    prior = default_prior(x, 1, tau=0.5)
    p_dim = gibbs.num_unconstrained(1, 1)
    q = gibbs.Proposal(jnp.zeros(1), jnp.zeros((1, p_dim)), jnp.eye(p_dim)[None],
                       jnp.asarray(7.0))
    start = MixtureParams(jnp.ones((4, 1)), jnp.full((4, 1, 1), jnp.mean(x)),
                          jnp.full((4, 1, 1, 1), jnp.var(x)))
    rw = jnp.broadcast_to(jnp.eye(p_dim) * 0.12, (4, p_dim, p_dim))
    draws, _, _, acc, _ = gibbs._mwg_chains(jax.random.split(jax.random.PRNGKey(2), 4), x,
                                            prior, start, q, None, jnp.zeros(4), rw,
                                            num_sweeps=1500, num_moves=0, num_rw=2,
                                            sweep=False)
    assert float(jnp.max(acc[..., 0])) == 0.0 and 0.0 < float(jnp.mean(acc[..., 1])) < 1.0
    _assert_conjugate_k1(draws, x, prior)


@pytest.mark.slow
def test_fused_chain_agrees_with_reference_gibbs_step():
    """run_chain (fused sweep) and a scan of gibbs_step target the same posterior (MCSE bound)."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(150, 2)) * [1.0, 0.5]
                    + np.where(np.arange(150) < 75, 0.0, 2.5)[:, None])
    prior = default_prior(x, 2)

    def ref_chain(key):
        k0, k1 = jax.random.split(key)

        def step(p, k):
            new, _, _ = gibbs.gibbs_step(k, p, x, prior)
            return new, new

        _, d = jax.lax.scan(step, em.init_kmeans_plus_plus(k0, x, 2), jax.random.split(k1, 3500))
        return jax.tree.map(lambda a: a[500:], d)

    def fast_chain(key):
        k0, k1 = jax.random.split(key)
        return gibbs.run_chain(k1, x, prior, num_warmup=500, num_samples=3000,
                               init=em.init_kmeans_plus_plus(k0, x, 2))[0]

    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    scale = jnp.std(x, 0)
    _, ref = gibbs.point_estimate(jax.jit(jax.vmap(ref_chain))(keys), scale)
    _, fast = gibbs.point_estimate(jax.jit(jax.vmap(fast_chain))(keys), scale)
    for a, b in zip(ref, fast, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        se = np.sqrt(a.mean(1).var(0, ddof=1) / 8 + b.mean(1).var(0, ddof=1) / 8) + 1e-12
        assert np.all(np.abs(a.mean((0, 1)) - b.mean((0, 1))) < 5 * se)
        np.testing.assert_allclose(b.std((0, 1)), a.std((0, 1)), rtol=0.15, atol=1e-12)


# ---- the uniform outlier background [N-36] ----

def _small_bimodal(n=300, seed=0):
    rng = np.random.default_rng(seed)
    return np.where(rng.random(n) < 0.6, rng.normal(0.0, 1.0, n), rng.normal(4.0, 1.5, n))


@pytest.mark.slow  # ~18 s: two Gibbs runs, with and without the background
def test_background_of_weight_zero_is_the_chain_without_one():
    """w0 = 0 stays 0 and the draws are those without a background (both kernels; K = 3, as
    K = 2 without a background takes the one-exponential label path).  Sizes: the IMH run of
    15 warm-up and 5 kept iterations is 5 + 5 Algorithm-6 sweeps (the direct chain's sizes),
    then 5 + 5 MH iterations: one compiled shape per stage, shared (compilation is the cost)."""
    x = jnp.asarray(_small_bimodal())[:, None]
    prior = default_prior(x, 3)
    key = jax.random.key(1, impl="rbg")
    bg0 = em.default_background(x)._replace(weight=jnp.asarray(0.0))
    sizes = {"num_chains": 2, "num_warmup": 5, "num_samples": 5}
    a = gibbs._fit_gibbs_jit(key, x, prior, init="kmeans++", background=None, **sizes)
    b = gibbs._fit_gibbs_jit(key, x, prior, init="kmeans++", background=bg0, **sizes)
    assert float(jnp.max(b.outlier_weight)) == 0.0
    np.testing.assert_allclose(b.params.means, a.params.means, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b.log_joint, a.log_joint, rtol=1e-10)
    r1, _, none = gibbs.fit_gibbs_imh(key, x, prior, num_chains=2, num_warmup=15, num_samples=5)
    r2, _, w0 = gibbs.fit_gibbs_imh(key, x, prior, num_chains=2, num_warmup=15, num_samples=5,
                                    background=bg0)
    assert none is None and float(jnp.max(w0)) == 0.0
    np.testing.assert_allclose(r2.covariances, r1.covariances, rtol=1e-9, atol=1e-12)


def test_outlier_weight_conditional_is_the_beta_of_the_labels():
    """w0 | labels ~ Beta(1 + N_0, sum alpha0 + N - N_0) (scipy), from the chain's uniforms."""
    out = gibbs._Outliers(jnp.asarray(0.0), jnp.asarray(3.0))
    u = jax.random.uniform(jax.random.PRNGKey(4), (20000, gibbs._OUTLIER_UNIFORMS),
                           dtype=jnp.float64, minval=1e-300)
    draws = jax.jit(jax.vmap(lambda v: gibbs._draw_outlier_weight(v, 12.0, 200, jnp.asarray(0.1),
                                                                  out)))(u)
    assert stats.kstest(np.asarray(draws), stats.beta(13.0, 3.0 + 188.0).cdf).pvalue > 1e-3
    w = jnp.asarray(0.2)
    prior3 = default_prior(jnp.arange(5.0)[:, None], 3)
    assert float(gibbs.log_outlier_prior(w, prior3)) \
        == pytest.approx(stats.beta(1.0, 3.0).logpdf(0.2))


@pytest.mark.slow
def test_gibbs_background_takes_the_gross_outliers():
    """7 % gross errors near +-3e5: w0 near their share, the Gaussian part as on the inliers."""
    rng = np.random.default_rng(5)
    inl = _small_bimodal(400, 6)
    m = 30
    x = rng.permutation(np.r_[inl, rng.choice([-1.0, 1.0], m) * 3e5 + rng.normal(0.0, 50.0, m)])
    fit = fit_mixture(x, 2, method="gibbs", num_chains=2, num_warmup=100, num_samples=100)
    share = m / len(x)
    w0 = fit.samples["outlier_weight"]
    assert w0.shape == (2, 100) and fit.background is not None
    assert abs(fit.background.weight - share) < 4 * np.sqrt(share * (1 - share) / len(x))
    assert fit.background.low < -3e5 and fit.background.high > 3e5
    np.testing.assert_allclose(np.sort(fit.means[:, 0]), [0.0, 4.0], atol=0.6)
    assert np.all(np.sqrt(fit.covariances[:, 0, 0]) < 3.0)
    assert fit.info["num_gross_outliers"] == m
    assert np.isfinite(fit.info["r_hat_max_invariant"])


# ---- the joint kernel's moves alone leave p(psi, w0 | e) invariant [N-51] ----

def _importance_reference(x, prior, background, num_draws=40_000, seed=3):
    """Self-normalised importance sampling from the prior (6.12)-(6.14) x Beta(w0 | 1, sum
    alpha0): weights p(e | psi, w0) from models.noise.mixture_log_prob (no sampler code)."""
    from toapos.models.noise import mixture_log_prob

    @jax.jit
    def run(key):
        k_p, k_w = jax.random.split(key)
        draws = jax.vmap(lambda kk: gibbs.sample_prior(kk, prior))(jax.random.split(k_p,
                                                                                    num_draws))
        w0 = jax.random.beta(k_w, 1.0, jnp.sum(prior.alpha0), (num_draws,), jnp.float64)
        ll = jax.vmap(lambda p, w: jnp.sum(mixture_log_prob(
            p, x, background._replace(weight=w))))(draws, w0)
        return draws, w0, ll

    draws, w0, ll = run(jax.random.PRNGKey(seed))
    w = np.exp(np.asarray(ll) - np.max(np.asarray(ll)))
    return draws, np.asarray(w0), w / w.sum()


def _invariants(draws, w0, x_points):
    """Label-invariant functions per draw: w0, the smaller mean, log-density at two points."""
    from toapos.models.noise import mixture_log_prob

    lead = np.shape(w0)
    flat = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[len(lead):]), draws)
    means = np.asarray(draws.means)[..., 0]
    dens = jax.jit(jax.vmap(lambda p: mixture_log_prob(p, jnp.asarray(x_points)[:, None])))
    log_density = np.asarray(dens(flat)).reshape(lead + (len(x_points),))
    return {"w0": np.asarray(w0), "min_mean": means.min(-1),
            **{f"log_density_{i}": log_density[..., i] for i in range(len(x_points))}}


@pytest.mark.slow
@pytest.mark.parametrize("moves", [{"num_moves": 1, "num_rw": 0}, {"num_moves": 0, "num_rw": 2}])
def test_joint_moves_alone_leave_the_posterior_invariant(moves):
    """K = 2, N = 16 with the background: chains of the label-symmetrised independence move on
    (psi, w0) (or of the random-walk moves) WITHOUT the Gibbs sweep match the importance-sampling
    reference on label-invariant moments, within 5 combined Monte Carlo standard errors (chains:
    ArviZ's ESS; reference: Kish's effective size)."""
    import arviz as az

    rng = np.random.default_rng(11)
    x = jnp.asarray(np.r_[rng.normal(0.0, 1.0, 10), rng.normal(3.0, 1.0, 6)][:, None])
    prior = default_prior(x, 2, tau=1.0)
    bg = em.default_background(x)
    ref, w0_ref, wts = _importance_reference(x, prior, bg)
    kish = 1.0 / np.sum(wts**2)
    assert kish > 500
    # a fixed proposal: fitted to a resample of the reference (any fixed q is exact)
    idx = np.random.default_rng(0).choice(len(wts), 4000, p=wts)
    pick = jax.tree.map(lambda a: a[idx], ref)
    aligned, _ = gibbs._relabel(jax.tree.map(lambda a: a[None], pick), jnp.std(x, 0))
    flat = gibbs._flatten_chains(aligned)
    q = gibbs._fit_proposal_jit(jax.random.PRNGKey(1), flat, x, num_components=2,
                                background=bg, outlier_weight=jnp.asarray(w0_ref[idx]))
    c = 4
    rw = gibbs._rw_chol_jit(jax.tree.map(lambda a: a.reshape((c, -1) + a.shape[1:]), flat), x,
                            bg, jnp.asarray(w0_ref[idx]).reshape(c, -1), jnp.full((c,), 0.7))
    start = jax.tree.map(lambda a: a[:c], flat)
    draws, _, _, acc, w0 = gibbs._mwg_chains(
        jax.random.split(jax.random.PRNGKey(5), c), x, prior, start, q, bg,
        jnp.asarray(w0_ref[idx][:c]), rw, num_sweeps=2500, move_w0=True, symmetric=True,
        sweep=False, **moves)
    share = np.asarray(acc).mean((0, 1))
    assert 0.05 < max(share) < 1.0
    points = (0.0, 3.0)
    got = _invariants(draws, w0, points)
    want = _invariants(ref, w0_ref, points)
    for name, v in got.items():
        v = v[:, 300:]
        m_ref = np.sum(wts * want[name])
        sd_ref = np.sqrt(np.sum(wts * (want[name] - m_ref) ** 2))
        se = np.sqrt(v.var() / float(az.ess(v)) + sd_ref**2 / kish)
        assert abs(v.mean() - m_ref) < 5 * se, (name, v.mean(), m_ref, se)
