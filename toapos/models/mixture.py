"""Gaussian-mixture parameters and the thesis's priors (thesis Sec. 6.1; eqs. 6.1-6.15; [N-24]).

The prior container and density here are shared by every Bayesian fitter (Gibbs, quasi-Bayes,
NUTS); the mixture parameters themselves (:class:`MixtureParams`, re-exported here) and their
density live in :mod:`toapos.models.noise`, so one parameter pytree means the same thing
everywhere.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.scipy.special as jss
import numpyro
import numpyro.distributions as dist
from jax import Array

from toapos.models.distributions import GaussianMixture, MixtureWithBackground
from toapos.models.noise import MixtureParams, UniformBackground

__all__ = [
    "OUTLIER_CONCENTRATION",
    "MixtureParams",
    "MixturePrior",
    "default_prior",
    "log_prior",
    "mixture_model",
]

# Dirichlet concentration of the outlier label beside alpha0 (a flat share, like alpha0 = 1)
OUTLIER_CONCENTRATION = 1.0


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
    weights: Array | None = None,
) -> MixturePrior:
    """Build the documented default prior from the data ([N-24], not from the thesis).

    m0 = sample mean, tau = 0.01, nu0 = D + 2, Omega0 = (nu0 - D - 1) * sample covariance (so the
    prior mean of Sigma is the sample covariance), alpha0 = 1; equal for all components, as in the
    thesis's experiments.

    Args:
        data: ``(num_samples,)`` or ``(num_samples, dim)`` observations.
        num_components: K.
        alpha0, tau, nu0: overrides of the scalar defaults (nu0 defaults to D + 2).
        weights: ``(num_samples,)`` frequency weights of the rows (None = ones): the sample
            mean and covariance are those of the row-expanded data.

    Returns:
        A :class:`MixturePrior` with leading axis ``num_components``.
    """
    x = jnp.asarray(data)
    if x.ndim == 1:
        x = x[:, None]
    n, d = x.shape
    nu = float(d + 2) if nu0 is None else float(nu0)
    if weights is None:
        mean = jnp.mean(x, axis=0)
        centred = x - mean
        cov = centred.T @ centred / max(n - 1, 1)
    else:
        w = jnp.asarray(weights, x.dtype)
        total = jnp.sum(w)
        mean = (w @ x) / total
        centred = x - mean
        cov = (w[:, None] * centred).T @ centred / jnp.maximum(total - 1.0, 1.0)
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


_default_prior_jit = jax.jit(default_prior,
                             static_argnames=("num_components", "alpha0", "tau", "nu0"))
"""Jitted :func:`default_prior` for the host fitters (run eagerly, each primitive would
compile on its own for every new data shape)."""


def _as_2d(data: Array) -> Array:
    x = jnp.asarray(data)
    return x[:, None] if x.ndim == 1 else x


def log_prior(params: MixtureParams, prior: MixturePrior) -> Array:
    """Return log p(psi) of the thesis's prior (6.15), as a density in (pi, mu, Sigma).

    log Dir(pi | alpha0) + sum_k [log N(mu^(k) | m0^(k), Sigma^(k)/tau^(k))
    + log IW(Sigma^(k) | nu0^(k), Omega0^(k))]  (6.12)-(6.14), with
    IW(S | nu, Omega) = |Omega|^{nu/2} / (2^{nu D/2} Gamma_D(nu/2)) |S|^{-(nu+D+1)/2}
    exp(-tr(Omega S^-1)/2) (scipy's ``invwishart(df=nu, scale=Omega)``; for D = 1 the
    inverse-gamma(nu/2, scale Omega/2)).  Cholesky solves throughout.

    Args:
        params: weights ``(K,)``, means ``(K, D)``, covariances ``(K, D, D)``.
        prior: :class:`MixturePrior` with leading axis K.

    Returns:
        Scalar log density.
    """
    w, mu, cov = params
    d = mu.shape[-1]
    chol = jnp.linalg.cholesky(cov)  # (K, D, D)
    chol_omega = jnp.linalg.cholesky(prior.omega0)
    logdet_cov = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    logdet_omega = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol_omega, axis1=-2, axis2=-1)), axis=-1)
    # tr(Omega Sigma^-1) = |L_Sigma^-1 L_Omega|_F^2
    a = jsl.solve_triangular(chol, chol_omega, lower=True)
    trace = jnp.sum(a**2, axis=(-2, -1))
    nu = prior.nu0
    log_iw = (
        0.5 * nu * logdet_omega
        - 0.5 * nu * d * math.log(2.0)
        - jss.multigammaln(0.5 * nu, d)
        - 0.5 * (nu + d + 1.0) * logdet_cov
        - 0.5 * trace
    )
    # mu ~ N(m0, Sigma / tau): Cholesky factor L / sqrt(tau)
    z = jsl.solve_triangular(chol, (mu - prior.m0)[..., None], lower=True)[..., 0]
    log_normal = (
        -0.5 * d * math.log(2.0 * math.pi)
        - 0.5 * logdet_cov
        + 0.5 * d * jnp.log(prior.tau)
        - 0.5 * prior.tau * jnp.sum(z**2, axis=-1)
    )
    log_dir = dist.Dirichlet(prior.alpha0).log_prob(w)
    return log_dir + jnp.sum(log_iw + log_normal)


def mixture_model(
    data: Array | None,
    num_components: int,
    prior: MixturePrior | None = None,
    *,
    num_observations: int | None = None,
    outliers: UniformBackground | None = None,
) -> None:
    """NumPyro program of the K-component Gaussian mixture with the thesis's prior (6.12)-(6.16).

    Sites (the labels s_n are marginalised, so NUTS sees only continuous parameters):

    - ``chol_cov`` ``(K, D, D)``: Cholesky factor L^(k) of Sigma^(k), distributed as the image of
      IW(nu0, Omega0) (6.12) under Sigma -> chol(Sigma): NumPyro's ``InverseWishartCholesky``,
      whose density includes the Jacobian |dSigma/dL| = 2^D prod_i L_ii^(D - i + 1).  Its
      unconstrained form (log-diagonal + free lower triangle) is what NUTS moves in; sampling L
      rather than Sigma also saves a Cholesky per likelihood evaluation.  For D = 1 this is the
      inverse-gamma(nu0/2, Omega0/2) prior on sigma^2 (Normal-inverse-gamma with the mean).
    - ``covariances`` (deterministic): Sigma^(k) = L^(k) L^(k)T.
    - ``means`` ``(K, D)``: mu^(k) | Sigma^(k) ~ N(m0^(k), Sigma^(k)/tau^(k)) (6.13).
    - ``weights`` ``(K,)``: pi ~ Dir(alpha0) (6.14).
    - ``obs`` ``(N, D)``: prod_n sum_k pi^(k) N(e_n | mu^(k), Sigma^(k)) (6.4), the
      :class:`toapos.models.distributions.GaussianMixture` distribution (the density of
      :func:`toapos.models.noise.mixture_log_prob`).

    With ``outliers`` a uniform outlier component (a box for D > 1) joins as one more label [N-36]:

    - ``outlier_weight`` ``()``: w0 ~ Beta(1, sum alpha0), the outlier label's share under
      Dir(OUTLIER_CONCENTRATION = 1, alpha0) over (w0, (1 - w0) pi) (the aggregation property
      leaves pi ~ Dir(alpha0) independent of w0, so the Gaussian part's prior is unchanged);
    - ``obs``: w0 U(e_n; a, b) + (1 - w0) sum_k pi^(k) N(e_n | mu^(k), Sigma^(k))
      (:class:`toapos.models.distributions.MixtureWithBackground`), with [a, b] fixed by
      ``outliers``.

    The program is exchangeable in the component labels; identifiability is restored after
    sampling by relabelling (see :mod:`toapos.inference.nuts`).

    Args:
        data: ``(N,)`` or ``(N, D)`` observations, or ``None`` to sample from the prior
            predictive (then ``num_observations`` and a ``prior`` are required).
        num_components: K (static).
        prior: hyperparameters; ``None`` -> :func:`default_prior` of ``data`` ([N-24]
            defaults, not from the thesis).
        num_observations: N when ``data`` is ``None``.
        outliers: ``None`` (no background) or a :class:`~toapos.models.noise.UniformBackground`
            whose ``low``/``high`` fix the outlier range [data units] (its ``weight`` is not
            used: w0 is sampled).

    Example:
        >>> from numpyro.infer import MCMC, NUTS
        >>> mcmc = MCMC(NUTS(mixture_model), num_warmup=100, num_samples=100)  # doctest: +SKIP
        >>> mcmc.run(key, data, 2)  # doctest: +SKIP
    """
    if data is None:
        if prior is None or num_observations is None:
            raise ValueError("prior predictive sampling needs a prior and num_observations")
        x = None
        n = num_observations
    else:
        x = _as_2d(data)
        n = x.shape[0]
        if prior is None:
            prior = default_prior(x, num_components)
    with numpyro.plate("components", num_components):
        chol = numpyro.sample(
            "chol_cov", dist.InverseWishartCholesky(prior.nu0, scale_matrix=prior.omega0)
        )
        numpyro.deterministic("covariances", chol @ jnp.swapaxes(chol, -1, -2))
        mu = numpyro.sample(
            "means",
            dist.MultivariateNormal(
                prior.m0, scale_tril=chol / jnp.sqrt(prior.tau)[:, None, None]
            ),
        )
    w = numpyro.sample("weights", dist.Dirichlet(prior.alpha0))
    obs = GaussianMixture(w, mu, chol)
    if outliers is not None:
        w0 = numpyro.sample("outlier_weight",
                            dist.Beta(OUTLIER_CONCENTRATION, jnp.sum(prior.alpha0)))
        obs = MixtureWithBackground(obs, UniformBackground(w0, outliers.low, outliers.high))
    with numpyro.plate("data", n):
        numpyro.sample("obs", obs, obs=x)
