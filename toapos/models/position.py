"""A device position given measurements and any error density, as a NumPyro program.

The measurement model of thesis Ch. 2 with the cost functions of (3.2) in Bayesian form: theta ~
prior (flat, or Gaussian N(m, P)), and the measurement vector y of one epoch has the likelihood

* :class:`~toapos.models.noise.GaussianNoise`: log N(y; h(theta), R) (any covariance R, e.g.
  the correlated TDOA covariance [A-8]);
* :class:`~toapos.models.noise.MixtureNoise`: sum_m log p_m(y_m - h_m(theta)) with an
  independent 1-D Gaussian mixture per row (robust, NLOS-aware), optionally with a uniform
  outlier background per row.

:func:`negative_log_likelihood` is also the objective of the snapshot estimators
(:mod:`toapos.inference.snapshot`).

The same ``h`` (:func:`toapos.models.measurements.predict`, AOA residuals wrapped) serves the
estimators, this model and the filters.  The likelihood enters through ``numpyro.factor`` (the
residual of an angle is wrapped, so it is not a plain ``obs`` site).

>>> from numpyro.infer import MCMC, NUTS                                   # doctest: +SKIP
>>> MCMC(NUTS(position_model), num_warmup=500, num_samples=1000).run(key, y, spec, noise)
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.scipy.stats as jst
from jax import Array

from toapos.models import measurements as mm
from toapos.models.noise import GaussianNoise, mixture_log_prob_1d

__all__ = ["log_likelihood", "log_posterior", "negative_log_likelihood", "position_model"]


def negative_log_likelihood(theta: Array, y: Array, spec: mm.MeasurementSpec, noise) -> Array:
    """J(theta): 1/2 e^T R^-1 e (Gaussian, up to a constant) or -sum log p_m(e_m) (mixture).

    The cost functions (3.2c) and (3.2a) [A-4]; e = y - h(theta) with wrapped angle residuals.

    Args:
        theta: ``(2,)`` position [m]; y: ``(M,)`` measurements; spec: the stack;
        noise: :class:`~toapos.models.noise.GaussianNoise` or
            :class:`~toapos.models.noise.MixtureNoise`.
    """
    e = mm.residual(y, theta, spec)
    if isinstance(noise, GaussianNoise):
        chol = jnp.linalg.cholesky(noise.cov)
        z = jsl.solve_triangular(chol, e, lower=True)
        return 0.5 * jnp.sum(z * z)
    lp = mixture_log_prob_1d(noise.params, e, noise.background)
    return -jnp.sum(jnp.where(spec.mask, lp, 0.0))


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
        lp = lp + jst.multivariate_normal.logpdf(theta, prior_mean, prior_cov)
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
    import numpyro  # here, not at the top: the estimators import this module without NumPyro
    import numpyro.distributions as dist

    if prior_mean is None:
        theta = numpyro.sample(
            "theta",
            dist.ImproperUniform(dist.constraints.real_vector, (), event_shape=(2,)),
        )
    else:
        theta = numpyro.sample("theta", dist.MultivariateNormal(prior_mean, prior_cov))
    numpyro.factor("loglik", log_likelihood(theta, y, spec, noise))
