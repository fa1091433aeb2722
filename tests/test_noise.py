"""Mixture densities against scipy.stats; labels from sample_with_intermediates; checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from toapos.models.mixture import MixtureParams
from toapos.models.noise import (
    check_params,
    gaussian_params,
    los_nlos_params,
    mixture_cdf,
    mixture_distribution,
    mixture_log_prob,
    mixture_params,
)

# the library functions compiled as one program each (eager, every primitive of them would
# compile on its own, per shape); the error checks below call them eagerly
LOG_PROB = jax.jit(mixture_log_prob)
CDF = jax.jit(mixture_cdf)
DIST_LOG_PROB = jax.jit(lambda p, x: mixture_distribution(p).log_prob(x))
DIST_CDF = jax.jit(lambda p, x: mixture_distribution(p).cdf(x))
SAMPLE_LABELS = jax.jit(lambda p, key, n: mixture_distribution(p).sample_with_intermediates(
    key, (n,)), static_argnums=2)


def _random_params(rng, k, d):
    w = rng.dirichlet(np.ones(k))
    mu = rng.normal(size=(k, d)) * 3
    a = rng.normal(size=(k, d, d))
    cov = a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(d)
    return MixtureParams(jnp.asarray(w), jnp.asarray(mu), jnp.asarray(cov))


def _scipy_logpdf(params, x):
    w, mu, cov = (np.asarray(a) for a in params)
    dens = sum(w[k] * stats.multivariate_normal(mu[k], cov[k]).pdf(x) for k in range(len(w)))
    return np.log(dens)


@pytest.mark.parametrize(("k", "d"), [(1, 1), (3, 1), (2, 3)])
def test_log_prob_matches_scipy(rng, k, d):
    params = _random_params(rng, k, d)
    x = rng.normal(size=(7, 5, d)) * 3
    got = np.asarray(LOG_PROB(params, x))
    assert got.shape == (7, 5)
    want = _scipy_logpdf(params, x.reshape(-1, d)).reshape(7, 5)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    # the NumPyro distribution gives the same density
    np.testing.assert_allclose(DIST_LOG_PROB(params, x), want, rtol=1e-10)


def test_log_prob_single_point_and_float32(rng):
    params = _random_params(rng, 2, 2)
    x = rng.normal(size=2)
    assert LOG_PROB(params, x).shape == ()
    np.testing.assert_allclose(
        LOG_PROB(params, x), float(_scipy_logpdf(params, x)), rtol=1e-10
    )
    p32 = MixtureParams(*(jnp.asarray(np.asarray(a), jnp.float32) for a in params))
    out = LOG_PROB(p32, jnp.asarray(x, jnp.float32))
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(out, float(_scipy_logpdf(params, x)), rtol=1e-5)


def test_log_prob_far_tail_is_finite():
    params = mixture_params([0.5, 0.5], [0.0, 1.0], [1.0, 1.0])
    out = LOG_PROB(params, np.array([[1e3]]))
    assert np.isfinite(out).all()
    # logsumexp keeps far tails exact: the dominant component alone
    np.testing.assert_allclose(out, np.log(0.5) + stats.norm(1.0, 1.0).logpdf(1e3), rtol=1e-12)


def test_cdf_matches_scipy(rng):
    params = _random_params(rng, 3, 1)
    x = np.linspace(-10, 10, 41)
    w, mu, cov = (np.asarray(a) for a in params)
    want = sum(w[k] * stats.norm(mu[k, 0], np.sqrt(cov[k, 0, 0])).cdf(x) for k in range(3))
    np.testing.assert_allclose(CDF(params, x), want, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(DIST_CDF(params, x[:, None]), want, rtol=1e-10)
    with pytest.raises(ValueError, match="one-dimensional"):
        mixture_cdf(_random_params(rng, 2, 2), x)


def test_gaussian_params_is_one_component():
    p = gaussian_params(1.5, 4.0)
    assert p.weights.shape == (1,) and p.means.shape == (1, 1) and p.covariances.shape == (1, 1, 1)
    x = np.linspace(-5, 5, 11)[:, None]
    np.testing.assert_allclose(
        LOG_PROB(p, x), stats.norm(1.5, 2.0).logpdf(x[:, 0]), rtol=1e-12
    )
    p2 = gaussian_params(jnp.array([1.0, 2.0]), jnp.diag(jnp.array([1.0, 0.25])))
    assert p2.covariances.shape == (1, 2, 2)


def test_labels_have_right_frequencies_and_component_laws():
    eps = 0.3
    p = los_nlos_params(sigma_los=2.0, nlos_prob=eps, nlos_mean=50.0, nlos_std=10.0)
    n = 20000
    e, (s,) = SAMPLE_LABELS(p, jax.random.PRNGKey(1), n)
    assert e.shape == (n, 1) and s.shape == (n,)
    s, e = np.asarray(s), np.asarray(e[:, 0])
    # binomial tolerance: 5 standard errors
    assert abs(s.mean() - eps) < 5 * np.sqrt(eps * (1 - eps) / n)
    # each label's samples come from its own component
    assert stats.kstest(e[s == 0], stats.norm(0.0, 2.0).cdf).pvalue > 1e-3
    assert stats.kstest(e[s == 1], stats.norm(50.0, 10.0).cdf).pvalue > 1e-3
    d = mixture_distribution(p)
    # moments: mean (1 - eps) 0 + eps 50; variance by the law of total variance
    np.testing.assert_allclose(d.mean, [eps * 50.0], rtol=1e-12)
    var = (1 - eps) * 4.0 + eps * 100.0 + eps * (1 - eps) * 50.0**2
    np.testing.assert_allclose(d.variance, [var], rtol=1e-12)
    assert abs(e.mean() - eps * 50.0) < 5 * np.sqrt(var / n)


def test_two_dimensional_samples_have_component_covariances(rng):
    params = _random_params(rng, 2, 2)
    e, (s,) = SAMPLE_LABELS(params, jax.random.PRNGKey(3), 20000)
    e, s = np.asarray(e), np.asarray(s)
    for k in range(2):
        ek = e[s == k]
        cov = np.asarray(params.covariances[k])
        # sample covariance within a few standard errors (Wishart sd ~ sqrt((c_ii c_jj + c_ij^2)/n))
        se = np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov**2) / len(ek))
        assert np.all(np.abs(np.cov(ek, rowvar=False) - cov) < 5 * se)
        assert np.all(
            np.abs(ek.mean(axis=0) - params.means[k]) < 5 * np.sqrt(np.diag(cov) / len(ek))
        )


def test_distribution_is_a_pytree_through_jit_and_vmap(rng):
    params = _random_params(rng, 2, 2)
    x = jnp.asarray(rng.normal(size=(4, 2)))
    d = mixture_distribution(params)
    got = jax.jit(lambda dd, xx: dd.log_prob(xx))(d, x)
    np.testing.assert_allclose(got, LOG_PROB(params, x), rtol=1e-12)
    # a batch of parameter sets, vmapped through the constructor and log_prob
    stacked = jax.tree_util.tree_map(lambda a: jnp.asarray(np.stack([a, a])), params)
    out = jax.jit(jax.vmap(lambda p: mixture_distribution(p).log_prob(x)))(stacked)
    assert out.shape == (2, 4)
    np.testing.assert_allclose(np.asarray(out)[1], LOG_PROB(params, x), rtol=1e-12)
    out2 = jax.jit(jax.vmap(mixture_log_prob, in_axes=(0, None)))(stacked, x)
    np.testing.assert_allclose(out2, out, rtol=1e-12)


def test_grad_matches_the_closed_form(rng):
    """d/dpsi of sum_n log p(x_n), 1-D, by hand: with N_k = N(x; mu_k, v_k), p = sum w_k N_k and
    r_k = w_k N_k / p: d/dw_k = N_k / p, d/dmu_k = r_k (x - mu_k) / v_k,
    d/dv_k = r_k ((x - mu_k)^2 / v_k - 1) / (2 v_k)."""
    params = _random_params(rng, 2, 1)
    x = np.array([0.3, 5.0])
    g = jax.jit(jax.grad(lambda p: mixture_log_prob(p, jnp.asarray(x)[:, None]).sum()))(params)
    w, mu, v = (np.asarray(a).ravel() for a in params)
    dens = stats.norm(mu, np.sqrt(v)).pdf(x[:, None])  # (N, K)
    r = w * dens / (dens @ w)[:, None]
    np.testing.assert_allclose(g.weights, (dens / (dens @ w)[:, None]).sum(0), rtol=1e-9)
    np.testing.assert_allclose(g.means[:, 0], (r * (x[:, None] - mu) / v).sum(0), rtol=1e-9)
    np.testing.assert_allclose(g.covariances[:, 0, 0],
                               (r * ((x[:, None] - mu) ** 2 / v - 1) / (2 * v)).sum(0), rtol=1e-9)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (([0.5, 0.6], [0.0, 1.0], [1.0, 1.0]), "sum to 1"),
        (([1.2, -0.2], [0.0, 1.0], [1.0, 1.0]), "non-negative"),
        (([0.5, 0.5], [0.0, 1.0], [1.0, -1.0]), "component 1 is not positive definite"),
        (([0.5, 0.5], [0.0, 1.0], [1.0]), "inconsistent"),
        (([0.5, 0.5], [0.0, np.nan], [1.0, 1.0]), "non-finite"),
    ],
)
def test_constructor_checks(args, match):
    with pytest.raises(ValueError, match=match):
        mixture_params(*args)


def test_check_params_rejects_asymmetric_and_bad_shapes():
    with pytest.raises(ValueError, match="symmetric"):
        check_params(
            MixtureParams(jnp.ones(1), jnp.zeros((1, 2)), jnp.array([[[1.0, 0.5], [0.0, 1.0]]]))
        )
    with pytest.raises(ValueError, match="shape"):
        mixture_log_prob(gaussian_params(0.0, 1.0), jnp.zeros(3))
    with pytest.raises(ValueError, match="nlos_prob"):
        los_nlos_params(1.0, 1.5, 10.0, 5.0)
    with pytest.raises(ValueError, match="positive"):
        los_nlos_params(0.0, 0.1, 10.0, 5.0)


def test_whiten_beyond_the_unrolled_sizes_matches_a_solve(rng):
    """D > 8 takes the triangular-solve branch of :func:`whiten`; both give L^-1 diff."""
    from toapos.models.noise import whiten

    for d in (3, 10):
        p = _random_params(rng, 2, d)
        chol = np.linalg.cholesky(np.asarray(p.covariances))
        diff = rng.normal(size=(5, 2, d))
        want = np.stack([np.linalg.solve(chol[k], diff[:, k].T).T for k in range(2)], axis=1)
        np.testing.assert_allclose(np.asarray(jax.jit(whiten)(chol, diff)), want, rtol=1e-10,
                                   atol=1e-12)


def test_one_dimensional_path_equals_the_general_density(rng):
    from toapos.models.noise import mixture_log_prob_1d

    params = _random_params(rng, 4, 1)
    x = jnp.asarray(rng.normal(size=(6,)) * 5)
    rows = jax.tree.map(lambda a: np.broadcast_to(a, (6,) + a.shape), params)
    np.testing.assert_allclose(np.asarray(jax.jit(mixture_log_prob_1d)(rows, x)),
                               np.asarray(LOG_PROB(params, x[:, None])), rtol=1e-12)


def test_sum_and_difference_are_the_exact_convolutions(rng):
    """Monte Carlo of e_a +- e_b against the closed-form K_a K_b mixtures (KS, moments)."""
    from toapos.models.noise import mixture_difference_1d, mixture_moments_1d, mixture_sum_1d

    a = mixture_params([0.7, 0.3], [0.0, 20.0], [4.0, 100.0])
    b = mixture_params([0.5, 0.2, 0.3], [1.0, -3.0, 8.0], [1.0, 9.0, 25.0])
    ka, kb = jax.random.split(jax.random.PRNGKey(3))
    n = 200_000
    sample = jax.jit(lambda p, key: mixture_distribution(p).sample(key, (n,))[:, 0])
    ea, eb = np.asarray(sample(a, ka)), np.asarray(sample(b, kb))
    for dens, d in ((jax.jit(mixture_sum_1d)(a, b), ea + eb),
                    (jax.jit(mixture_difference_1d)(a, b), ea - eb)):
        assert dens.weights.shape == (6,)
        np.testing.assert_allclose(float(np.sum(np.asarray(dens.weights))), 1.0, rtol=1e-12)
        mean, var = (float(v) for v in jax.jit(mixture_moments_1d)(dens))
        assert abs(d.mean() - mean) < 5 * np.sqrt(var / n)
        assert abs(d.var() - var) < 15 * var * np.sqrt(2.0 / n)  # generous: heavy-ish tails
        ks = stats.kstest(d, lambda q, p=dens: np.asarray(CDF(p, jnp.asarray(q))))
        assert ks.pvalue > 1e-3


def test_uniform_background_density_and_its_zero_weight_case(rng):
    from toapos.models.noise import UniformBackground, mixture_log_prob_1d

    params = mixture_params([0.6, 0.4], [0.0, 10.0], [1.0, 16.0])
    x = np.array([-500.0, -3.0, 0.5, 12.0, 900.0])
    bg = UniformBackground(jnp.asarray(0.05), jnp.asarray(-400.0), jnp.asarray(400.0))
    got = np.asarray(LOG_PROB(params, x[:, None], bg))
    lp_gauss = np.asarray(LOG_PROB(params, x[:, None]))
    inside = (np.asarray(x) >= -400) & (np.asarray(x) <= 400)
    with np.errstate(divide="ignore"):
        want = np.logaddexp(np.log(0.95) + lp_gauss, np.log(0.05 / 800.0 * inside))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    rows = jax.tree.map(lambda a: np.broadcast_to(a, (5,) + a.shape), params)
    bgs = jax.tree.map(lambda a: np.broadcast_to(a, (5,)), bg)
    np.testing.assert_allclose(np.asarray(jax.jit(mixture_log_prob_1d)(rows, x, bgs)), want,
                               rtol=1e-12)
    none = bg._replace(weight=jnp.asarray(0.0))
    np.testing.assert_allclose(np.asarray(LOG_PROB(params, x[:, None], none)),
                               lp_gauss, rtol=1e-12)
    g = jax.jit(jax.grad(lambda v: mixture_log_prob(params, v[None], none)))(jnp.asarray(2.0))
    assert np.isfinite(float(g))


def test_closed_form_derivatives_equal_autodiff(rng):
    """log p, d/dx and d2/dx2 of 1-D mixtures (with and without a background) = jax.grad."""
    from toapos.models.noise import (
        UniformBackground,
        mixture_log_prob_1d,
        mixture_log_prob_derivatives_1d,
    )

    params = _random_params(rng, 3, 1)
    x = jnp.asarray(np.r_[rng.normal(size=5) * 6, 40.0, -35.0])  # two points in the far tail
    rows = jax.tree.map(lambda a: jnp.broadcast_to(a, (7,) + a.shape), params)
    bg = UniformBackground(jnp.full(7, 0.03), jnp.full(7, -50.0), jnp.full(7, 60.0))
    for back in (None, bg):
        def one(i, v, back=back):
            sub = jax.tree.map(lambda a: a[i], rows)
            b = None if back is None else jax.tree.map(lambda a: a[i], back)
            return mixture_log_prob_1d(sub, v, b)

        lp, d1, d2 = jax.jit(mixture_log_prob_derivatives_1d)(rows, x, back)
        idx = jnp.arange(7)
        np.testing.assert_allclose(lp, jax.jit(mixture_log_prob_1d)(rows, x, back), rtol=1e-12)
        # the autodiff oracles compiled (eager, each primitive would compile on its own)
        np.testing.assert_allclose(d1, jax.jit(jax.vmap(jax.grad(one, 1)))(idx, x), rtol=1e-9,
                                   atol=1e-12)
        np.testing.assert_allclose(d2, jax.jit(jax.vmap(jax.grad(jax.grad(one, 1), 1)))(idx, x),
                                   rtol=1e-9, atol=1e-12)
