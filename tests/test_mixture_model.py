"""The NumPyro program with the thesis's prior: densities against scipy.stats."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import pytest
from numpyro.infer import Predictive
from numpyro.infer.util import log_density
from scipy import stats

from toapos.models.mixture import (
    MixtureParams,
    MixturePrior,
    default_prior,
    log_prior,
    mixture_model,
)

# the library's densities compiled as one program each (eager, every primitive of them would
# compile on its own, per shape)
LOG_PRIOR = jax.jit(log_prior)
LOG_DENSITY = jax.jit(lambda x, k, prior, params, sites: log_density(
    mixture_model, (x, k, prior), params, sites)[0], static_argnums=1)


def _chol(cov):
    return jnp.asarray(np.linalg.cholesky(np.asarray(cov)))


def _prior(rng, k, d, nu_extra=2.0):
    a = rng.normal(size=(k, d, d))
    omega = a @ np.swapaxes(a, -1, -2) + np.eye(d)
    return MixturePrior(
        alpha0=jnp.asarray(rng.uniform(0.5, 3.0, size=k)),
        m0=jnp.asarray(rng.normal(size=(k, d))),
        tau=jnp.asarray(rng.uniform(0.05, 2.0, size=k)),
        nu0=jnp.asarray(d + nu_extra + rng.uniform(0, 2, size=k)),
        omega0=jnp.asarray(omega),
    )


def _params(rng, k, d):
    a = rng.normal(size=(k, d, d))
    cov = a @ np.swapaxes(a, -1, -2) + 0.3 * np.eye(d)
    return MixtureParams(
        jnp.asarray(rng.dirichlet(np.ones(k))),
        jnp.asarray(rng.normal(size=(k, d))),
        jnp.asarray(cov),
    )


def _scipy_log_prior(params, prior):
    w, mu, cov = (np.asarray(a) for a in params)
    out = stats.dirichlet(np.asarray(prior.alpha0)).logpdf(w)
    for k in range(len(w)):
        nu, om, tau = float(prior.nu0[k]), np.asarray(prior.omega0[k]), float(prior.tau[k])
        out += stats.invwishart(df=nu, scale=om).logpdf(cov[k])
        out += stats.multivariate_normal(np.asarray(prior.m0[k]), cov[k] / tau).logpdf(mu[k])
    return out


@pytest.mark.parametrize(("k", "d"), [(3, 1), (2, 3)])
def test_log_prior_matches_scipy(rng, k, d):
    prior, params = _prior(rng, k, d), _params(rng, k, d)
    np.testing.assert_allclose(
        LOG_PRIOR(params, prior), _scipy_log_prior(params, prior), rtol=1e-10
    )


def test_one_dimensional_prior_is_normal_inverse_gamma(rng):
    prior, params = _prior(rng, 2, 1), _params(rng, 2, 1)
    w, mu, cov = (np.asarray(a) for a in params)
    want = stats.dirichlet(np.asarray(prior.alpha0)).logpdf(w)
    for k in range(2):
        nu, om, tau = float(prior.nu0[k]), float(prior.omega0[k, 0, 0]), float(prior.tau[k])
        s2 = cov[k, 0, 0]
        want += stats.invgamma(nu / 2, scale=om / 2).logpdf(s2)
        want += stats.norm(float(prior.m0[k, 0]), np.sqrt(s2 / tau)).logpdf(mu[k, 0])
    np.testing.assert_allclose(LOG_PRIOR(params, prior), want, rtol=1e-10)


def _log_jacobian_chol(chol):
    """log |d vech(L L^T) / d vech(L)| by autodiff (independent of the closed form)."""
    d = chol.shape[-1]
    i, j = np.tril_indices(d)

    def f(v):
        lmat = jnp.zeros((d, d)).at[i, j].set(v)
        return (lmat @ lmat.T)[i, j]

    jac = jax.jacfwd(f)(chol[i, j])
    return np.linalg.slogdet(np.asarray(jac))[1]


@pytest.mark.parametrize("d", [2])  # D = 1 is the inverse-gamma special case tested above
def test_model_joint_density_matches_scipy(rng, d):
    k, n = 2, 6
    prior, params = _prior(rng, k, d), _params(rng, k, d)
    x = rng.normal(size=(n, d))
    chol = _chol(params.covariances)

    @jax.jit
    def joint(sites):
        lp, trace = log_density(mixture_model, (jnp.asarray(x), k, prior), {}, sites)
        return lp, trace["covariances"]["value"]

    lp, covariances = joint({"chol_cov": chol, "means": params.means, "weights": params.weights})
    w, mu, cov = (np.asarray(a) for a in params)
    loglik = np.log(
        sum(w[c] * stats.multivariate_normal(mu[c], cov[c]).pdf(x) for c in range(k))
    ).sum()
    # density of the Cholesky factor = density of Sigma times |dSigma/dL|
    jac = sum(_log_jacobian_chol(np.asarray(chol[c])) for c in range(k))
    want = _scipy_log_prior(params, prior) + jac + loglik
    np.testing.assert_allclose(lp, want, rtol=1e-10)
    np.testing.assert_allclose(covariances, cov, rtol=1e-12)


def test_prior_predictive_variance_is_inverse_gamma(key):
    prior = MixturePrior(
        alpha0=jnp.ones(2),
        m0=jnp.zeros((2, 1)),
        tau=jnp.ones(2),
        nu0=jnp.array([5.0, 5.0]),
        omega0=jnp.full((2, 1, 1), 3.0),
    )
    predictive = Predictive(mixture_model, num_samples=4000)
    draws = jax.jit(lambda kk: predictive(kk, None, 2, prior, num_observations=3))(key)
    s2 = np.asarray(draws["covariances"])[:, 0, 0, 0]
    assert stats.kstest(s2, stats.invgamma(2.5, scale=1.5).cdf).pvalue > 1e-3
    assert draws["obs"].shape == (4000, 3, 1)
    assert draws["weights"].shape == (4000, 2)


def test_default_prior_is_used_when_none(rng):
    x = jnp.asarray(rng.normal(size=20))
    params = _params(rng, 3, 1)
    sites = {
        "chol_cov": _chol(params.covariances),
        "means": params.means,
        "weights": params.weights,
    }

    @jax.jit
    def traced(x, sites):  # one program, not a compile per primitive
        with numpyro.handlers.trace() as tr, numpyro.handlers.substitute(data=sites):
            mixture_model(x, 3)
        return tr["means"]["fn"].loc, tr["chol_cov"]["fn"].concentration, tr["obs"]["value"]

    loc, concentration, obs = traced(x, sites)
    prior = default_prior(x, 3)
    np.testing.assert_allclose(loc, prior.m0)
    np.testing.assert_allclose(concentration, prior.nu0)
    assert obs.shape == (20, 1)


def test_prior_predictive_needs_prior():
    with pytest.raises(ValueError, match="prior predictive"):
        mixture_model(None, 2)


def test_outlier_background_adds_a_beta_weight_and_a_uniform_label(rng):
    """With ``outliers`` the joint gains log Beta(w0 | 1, sum alpha0) and each observation's
    density becomes w0 / (b - a) + (1 - w0) p_mix (scipy); with w0 = 0 it is the plain one."""
    from toapos.models.noise import GaussianMixture, MixtureWithBackground, UniformBackground

    k, n = 3, 8
    prior, params = _prior(rng, k, 1), _params(rng, k, 1)
    x = rng.normal(size=(n, 1)) * 3
    bg = UniformBackground(jnp.asarray(0.0), jnp.asarray(-20.0), jnp.asarray(25.0))
    sites = {"chol_cov": _chol(params.covariances), "means": params.means,
             "weights": params.weights}
    plain = LOG_DENSITY(jnp.asarray(x), k, prior, {}, sites)
    w, mu, cov = (np.asarray(a) for a in params)
    p_mix = sum(w[c] * stats.norm(mu[c, 0], np.sqrt(cov[c, 0, 0])).pdf(x[:, 0]) for c in range(k))
    for w0 in (0.0, 0.07):
        lp = LOG_DENSITY(jnp.asarray(x), k, prior, {"outliers": bg},
                         {**sites, "outlier_weight": jnp.asarray(w0)})
        extra = np.sum(np.log(w0 / 45.0 + (1 - w0) * p_mix) - np.log(p_mix))
        beta = stats.beta(1.0, float(np.sum(prior.alpha0))).logpdf(w0)
        np.testing.assert_allclose(float(lp), float(plain) + beta + extra, rtol=1e-10)
    d = MixtureWithBackground(GaussianMixture(params.weights, params.means,
                                              _chol(params.covariances)),
                              bg._replace(weight=jnp.asarray(0.0)))
    np.testing.assert_allclose(jax.jit(lambda d, x: d.log_prob(x))(d, jnp.asarray(x)),
                               np.log(p_mix), rtol=1e-10)


def test_background_draws_carry_the_outlier_label(key):
    from toapos.models.noise import GaussianMixture, MixtureWithBackground, UniformBackground

    mix = GaussianMixture(jnp.array([1.0]), jnp.array([[0.0]]), jnp.array([[[1.0]]]))
    d = MixtureWithBackground(mix, UniformBackground(jnp.asarray(0.2), jnp.asarray(100.0),
                                                     jnp.asarray(200.0)))
    e, [s] = jax.jit(lambda d, key: d.sample_with_intermediates(key, (20000,)))(d, key)
    out = np.asarray(s) == -1
    assert abs(out.mean() - 0.2) < 4 * np.sqrt(0.2 * 0.8 / 20000)
    vals = np.asarray(e)[:, 0]
    assert np.all((vals[out] >= 100.0) & (vals[out] <= 200.0)) and np.all(np.abs(vals[~out]) < 10)
    assert stats.kstest((vals[out] - 100.0) / 100.0, "uniform").pvalue > 1e-3
    # a box for D = 2: log density log(w0 / area) + ... as the scipy mixture
    mix2 = GaussianMixture(jnp.ones(1), jnp.zeros((1, 2)), jnp.eye(2)[None])
    box = UniformBackground(jnp.asarray(0.3), jnp.array([-10.0, -20.0]), jnp.array([10.0, 20.0]))
    pts = np.array([[0.5, -1.0], [9.0, 19.0], [11.0, 0.0]])
    want = np.log(0.3 / 800.0 * np.all(np.abs(pts) <= [10, 20], axis=1)
                  + 0.7 * stats.multivariate_normal(np.zeros(2), np.eye(2)).pdf(pts))
    np.testing.assert_allclose(jax.jit(lambda d, x: d.log_prob(x))(
        MixtureWithBackground(mix2, box), jnp.asarray(pts)), want, rtol=1e-10)
