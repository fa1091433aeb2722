"""Gaussian-mixture parameters and the thesis's priors (SPEC.md 7.1, 7.3, 8.4; eqs. 6.1-6.15).

The containers here are shared by every fitter (EM, Gibbs, quasi-Bayes, NUTS) and by the error
densities that feed positioning, so that one parameter pytree means the same thing everywhere.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

__all__ = ["MixtureParams", "MixturePrior", "default_prior"]


class MixtureParams(NamedTuple):
    """Parameters psi = (pi, mu, Sigma) of a K-component, D-dimensional Gaussian mixture (6.3).

    Attributes:
        weights: ``(num_components,)`` mixing weights pi^(k), on the simplex.
        means: ``(num_components, dim)`` component means mu^(k) [data units, e.g. m].
        covariances: ``(num_components, dim, dim)`` full covariances Sigma^(k) [units^2].
    """

    weights: Array
    means: Array
    covariances: Array


class MixturePrior(NamedTuple):
    """Hyperparameters of the thesis's prior (6.12)-(6.15), shared by Gibbs, QB and NUTS.

    Sigma^(k) ~ IW(nu0^(k), Omega0^(k)) with density |S|^{-(nu+D+1)/2} exp(-tr(Omega S^-1)/2)
    (scipy's ``invwishart(df=nu, scale=Omega)``); mu^(k) | Sigma^(k) ~ N(m0^(k), Sigma^(k)/tau^(k));
    pi ~ Dir(alpha0).  In 1-D this is the Normal-inverse-gamma prior.

    Attributes:
        alpha0: ``(num_components,)`` Dirichlet concentrations.
        m0: ``(num_components, dim)`` prior means of mu.
        tau: ``(num_components,)`` prior precision scale tilde-tau (V0 = Sigma / tau).
        nu0: ``(num_components,)`` inverse-Wishart degrees of freedom (> dim - 1).
        omega0: ``(num_components, dim, dim)`` inverse-Wishart scale matrices (positive definite).
    """

    alpha0: Array
    m0: Array
    tau: Array
    nu0: Array
    omega0: Array


def default_prior(
    data: Array,
    num_components: int,
    *,
    alpha0: float = 1.0,
    tau: float = 0.01,
    nu0: float | None = None,
) -> MixturePrior:
    """Build the documented default prior from the data (SPEC.md 8.4 [NIT], not from the thesis).

    m0 = sample mean, tau = 0.01, nu0 = D + 2, Omega0 = (nu0 - D - 1) * sample covariance (so the
    prior mean of Sigma is the sample covariance), alpha0 = 1; equal for all components, as in the
    thesis's experiments.

    Args:
        data: ``(num_samples,)`` or ``(num_samples, dim)`` observations.
        num_components: K.
        alpha0, tau, nu0: overrides of the scalar defaults (nu0 defaults to D + 2).

    Returns:
        A :class:`MixturePrior` with leading axis ``num_components``.
    """
    x = jnp.asarray(data)
    if x.ndim == 1:
        x = x[:, None]
    n, d = x.shape
    nu = float(d + 2) if nu0 is None else float(nu0)
    mean = jnp.mean(x, axis=0)
    centred = x - mean
    cov = centred.T @ centred / max(n - 1, 1)
    # a data set of identical points has zero sample covariance: keep the prior proper
    scale = jnp.maximum(jnp.trace(cov) / d, jnp.finfo(x.dtype).tiny) * 1e-6
    cov = cov + scale * jnp.eye(d, dtype=x.dtype)
    k = num_components
    return MixturePrior(
        alpha0=jnp.full((k,), alpha0, dtype=x.dtype),
        m0=jnp.broadcast_to(mean, (k, d)),
        tau=jnp.full((k,), tau, dtype=x.dtype),
        nu0=jnp.full((k,), nu, dtype=x.dtype),
        omega0=jnp.broadcast_to((nu - d - 1.0) * cov, (k, d, d)),
    )
