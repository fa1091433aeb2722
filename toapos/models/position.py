"""A device position given measurements and any error density, as a NumPyro program.

SPEC.md 2 and 3.2 in Bayesian form: theta ~ prior (flat, or Gaussian N(m, P)), and the measurement
vector y of one epoch has the log-likelihood of :mod:`toapos.inference.static`:

* :class:`~toapos.inference.static.GaussianNoise`: log N(y; h(theta), R) (any covariance R, e.g.
  the correlated TDOA covariance of SPEC.md 5.4);
* :class:`~toapos.inference.static.MixtureNoise`: sum_m log p_m(y_m - h_m(theta)) with an
  independent 1-D Gaussian mixture per row (robust, NLOS-aware).

The same ``h`` (:func:`toapos.models.measurements.predict`, AOA residuals wrapped) serves the
estimators, this model and the filters.  The likelihood enters through ``numpyro.factor`` (the
residual of an angle is wrapped, so it is not a plain ``obs`` site).

>>> from numpyro.infer import MCMC, NUTS                                   # doctest: +SKIP
>>> MCMC(NUTS(position_model), num_warmup=500, num_samples=1000).run(key, y, spec, noise)
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax import Array

from toapos.inference.static import GaussianNoise, negative_log_likelihood
from toapos.models import measurements as mm

__all__ = ["log_likelihood", "log_posterior", "position_model"]


def log_likelihood(theta: Array, y: Array, spec: mm.MeasurementSpec, noise) -> Array:
    """log p(y | theta) with its normalising constant (Gaussian: -1/2 log det(2 pi R)).

    Args:
        theta: ``(2,)`` position [m]; y: ``(M,)``; spec: the stack; noise: Gaussian or mixture.
    """
    ll = -negative_log_likelihood(theta, y, spec, noise)
    if isinstance(noise, GaussianNoise):
        chol = jnp.linalg.cholesky(noise.cov)
        m = jnp.sum(spec.mask)
        ll = ll - jnp.sum(jnp.log(jnp.diagonal(chol))) - 0.5 * m * math.log(2 * math.pi)
    return ll


def log_posterior(
    theta: Array,
    y: Array,
    spec: mm.MeasurementSpec,
    noise,
    prior_mean: Array | None = None,
    prior_cov: Array | None = None,
) -> Array:
    """Unnormalised log p(theta | y) = log p(y | theta) + log p(theta) (flat prior if no mean)."""
    lp = log_likelihood(theta, y, spec, noise)
    if prior_mean is not None:
        lp = lp + dist.MultivariateNormal(prior_mean, prior_cov).log_prob(theta)
    return lp


def position_model(
    y: Array,
    spec: mm.MeasurementSpec,
    noise,
    prior_mean: Array | None = None,
    prior_cov: Array | None = None,
) -> None:
    """NumPyro program: ``theta`` (2,) [m] ~ prior; factor ``loglik`` = log p(y | theta).

    Args:
        y: ``(M,)`` measurements; spec: their stack; noise: GaussianNoise or MixtureNoise.
        prior_mean, prior_cov: ``(2,)``, ``(2, 2)`` Gaussian prior [m, m^2]; both ``None`` gives
            the flat (improper) prior -- the posterior is then proper only when the data
            determine the position (at least two independent rows).
    """
    if prior_mean is None:
        theta = numpyro.sample(
            "theta",
            dist.ImproperUniform(dist.constraints.real_vector, (), event_shape=(2,)),
        )
    else:
        theta = numpyro.sample("theta", dist.MultivariateNormal(prior_mean, prior_cov))
    numpyro.factor("loglik", log_likelihood(theta, y, spec, noise))
