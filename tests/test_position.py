"""Position posteriors: NUTS and emcee against a dense 2-D grid evaluation (eqs. 2.3-2.8, 3.2)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.diagnostics import effective_sample_size
from numpyro.infer import MCMC, NUTS, init_to_value

from toapos.inference.emcee_driver import sample_emcee
from toapos.models import measurements as mm
from toapos.models.noise import GaussianNoise, MixtureNoise, los_nlos_params
from toapos.models.position import log_likelihood, log_posterior, position_model


def _grid_moments(lp, xs, ys):
    """Posterior mean, covariance, P(y > 0) and kurtosis by dense grid evaluation (the oracle)."""
    g = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    logp = np.asarray(jax.jit(jax.vmap(lp))(jnp.asarray(g)))
    p = np.exp(logp - logp.max())
    p /= p.sum()
    mean = p @ g
    cov = (g - mean).T @ ((g - mean) * p[:, None])
    kurt = (p @ (g - mean) ** 4) / np.diag(cov) ** 2
    return mean, cov, float(p[g[:, 1] > 0].sum()), kurt


def _check(draws, ess, mean, cov, kurt, label):
    """Means within 4 MC standard errors, variances within 4 sqrt((kurtosis - 1) / ess) relative.

    Var(s^2) / sigma^4 = (kappa - 1) / n for n independent draws (kappa = 3 for a Gaussian gives
    the familiar 2 / n); the kurtosis comes from the grid, n from the samplers' ESS.
    """
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_array_less(np.abs(draws.mean(0) - mean), 4 * sd / np.sqrt(ess),
                                 err_msg=label)
    rel = np.abs(np.var(draws, axis=0) / np.diag(cov) - 1)
    np.testing.assert_array_less(rel, 4 * np.sqrt((kurt - 1) / ess), err_msg=label)


def _nuts(key, init, args, num_samples=600):
    mc = MCMC(NUTS(position_model, init_strategy=init_to_value(values={"theta": init})),
              num_warmup=250, num_samples=num_samples, num_chains=4, chain_method="vectorized",
              progress_bar=False)
    mc.run(key, *args)
    return np.asarray(mc.get_samples(group_by_chain=True)["theta"])


@pytest.mark.slow  # ~15 s: NUTS, emcee and the grid on one posterior
def test_bimodal_two_toa_nuts_emcee_grid(key):
    """Two TOA stations: mirror ambiguity about the baseline, made unequal by a Gaussian prior.

    The device is 110 m off a 1000 m baseline with sigma = 10 m, so the two mirror modes overlap
    enough for both samplers to move between them; the grid gives the mode masses exactly.
    """
    stations = jnp.array([[0.0, 0.0], [1000.0, 0.0]])
    spec = mm.make_spec(["toa", "toa"], stations)
    y = mm.predict(jnp.array([500.0, 110.0]), spec) + jnp.array([3.0, -2.0])
    noise = GaussianNoise(jnp.eye(2) * 100.0)
    pm, pc = jnp.array([500.0, 60.0]), jnp.diag(jnp.array([200.0, 150.0]) ** 2)
    lp = lambda t: log_posterior(t, y, spec, noise, pm, pc)  # noqa: E731
    xs, ys = np.linspace(300, 700, 301), np.linspace(-320, 320, 481)
    mean, cov, mass, kurt = _grid_moments(lp, xs, ys)
    assert 0.55 < mass < 0.7  # bimodal with unequal masses

    chains = _nuts(key, jnp.array([500.0, 0.0]), (y, spec, noise, pm, pc))
    draws = chains.reshape(-1, 2)
    ess = effective_sample_size(chains)
    _check(draws, ess, mean, cov, kurt, "nuts")
    ind = (chains[..., 1:] > 0).astype(float)
    ess_m = float(effective_sample_size(ind)[0])
    assert abs(ind.mean() - mass) < 4 * np.sqrt(mass * (1 - mass) / ess_m)

    init = np.array([500.0, 0.0]) + np.random.default_rng(1).normal(0, 20, (32, 2))
    res = sample_emcee(0, lp, init, num_steps=1500, num_burn=300)
    flat = res.flat()
    _check(flat, res.effective_sample_size(), mean, cov, kurt, "emcee")
    ess_e = float(np.min(res.effective_sample_size()))
    assert abs((flat[:, 1] > 0).mean() - mass) < 4 * np.sqrt(mass * (1 - mass) / ess_e)
    assert 0.2 < res.acceptance.mean() < 0.9


@pytest.mark.slow
def test_unimodal_mixture_noise_flat_prior(key):
    """Four TOAs with NLOS-mixture noise and a flat prior: NUTS, emcee and the grid agree."""
    stations = jnp.array([[0.0, 0.0], [800.0, 0.0], [400.0, 700.0], [-200.0, 500.0]])
    spec = mm.make_spec(["toa"] * 4, stations)
    p = los_nlos_params(8.0, 0.3, 60.0, 40.0)
    noise = MixtureNoise(jax.tree.map(lambda a: jnp.broadcast_to(a, (4,) + a.shape), p))
    y = mm.predict(jnp.array([300.0, 250.0]), spec) + jnp.array([4.0, 70.0, -6.0, 2.0])
    lp = lambda t: log_likelihood(t, y, spec, noise)  # noqa: E731
    mean, cov, _, kurt = _grid_moments(lp, np.linspace(150, 450, 301), np.linspace(100, 400, 301))
    chains = _nuts(key, jnp.array([300.0, 250.0]), (y, spec, noise), num_samples=2000)
    _check(chains.reshape(-1, 2), effective_sample_size(chains), mean, cov, kurt, "nuts")
    init = np.array([300.0, 250.0]) + np.random.default_rng(2).normal(0, 5, (32, 2))
    res = sample_emcee(3, lp, init, num_steps=6000, num_burn=1000)
    _check(res.flat(), res.effective_sample_size(), mean, cov, kurt, "emcee")


def test_gaussian_log_likelihood_is_normalised():
    """exp(log p(y | theta)) integrates to 1 over y (1-D check via the closed form)."""
    spec = mm.make_spec(["toa"], [[0.0, 0.0]])
    noise = GaussianNoise(jnp.eye(1) * 4.0)
    ys = jnp.linspace(-20.0, 40.0, 6001)
    vals = jax.jit(jax.vmap(lambda yy: log_likelihood(jnp.array([10.0, 0.0]), yy[None], spec,
                                                      noise)))(ys)
    assert abs(float(np.trapezoid(np.exp(np.asarray(vals)), np.asarray(ys))) - 1.0) < 1e-6


def test_emcee_argument_checks():
    with pytest.raises(ValueError, match="even number"):
        sample_emcee(0, lambda t: -jnp.sum(t**2), np.zeros((3, 2)))
