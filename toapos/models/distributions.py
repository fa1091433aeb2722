"""NumPyro distributions of the error densities of :mod:`toapos.models.noise` (eqs. 6.1-6.3).

:class:`GaussianMixture` (a Gaussian mixture, event ``(D,)``) and :class:`MixtureWithBackground`
(the mixture with the uniform outlier background) for the generative NumPyro programs
(:mod:`toapos.models.mixture`), the samplers and the posterior predictive draws:
``sample_with_intermediates`` returns the component labels (for
:func:`~toapos.models.noise.los_nlos_params`: 0 = LOS, 1 = NLOS; -1 = a background draw).
Their log densities are the ones of :mod:`toapos.models.noise` (the one home of that
arithmetic); they live apart so that what only evaluates a density does not import NumPyro.

Example:
    >>> import jax
    >>> from toapos.models.noise import los_nlos_params
    >>> p = los_nlos_params(sigma_los=5.0, nlos_prob=0.2, nlos_mean=60.0, nlos_std=40.0)
    >>> e, (s,) = mixture_distribution(p).sample_with_intermediates(jax.random.PRNGKey(0), (4,))
    >>> e.shape, s.shape
    ((4, 1), (4,))
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.special as jss
import numpyro.distributions as dist
from jax import Array
from jax.typing import ArrayLike

from toapos.models.noise import (
    MixtureParams,
    UniformBackground,
    _log_probs_chol,
    _with_background,
    background_log_prob_box,
    check_params,
    mixture_cdf,
)

__all__ = ["GaussianMixture", "MixtureWithBackground", "mixture_distribution"]


class GaussianMixture(dist.Distribution):
    """NumPyro distribution of a Gaussian mixture (6.3), event shape ``(D,)``, labels available.

    A pytree (passes through ``jit``/``vmap``).  ``log_prob`` is the guarded ``logsumexp`` of
    :func:`component_log_probs` (zero weights contribute -inf terms and no gradient NaNs);
    ``sample_with_intermediates(key, shape)`` returns ``(e (*shape, D), [s (*shape,)])`` with the
    component labels s (for :func:`los_nlos_params`: 0 = LOS, 1 = NLOS).

    Args:
        weights: ``(K,)`` mixing weights.
        means: ``(K, D)`` component means.
        scale_tril: ``(K, D, D)`` lower Cholesky factors of the covariances.
    """

    arg_constraints = {
        "weights": dist.constraints.simplex,
        "means": dist.constraints.real_matrix,
        "scale_tril": dist.constraints.lower_cholesky,
    }
    support = dist.constraints.real_vector
    pytree_data_fields = ("weights", "means", "scale_tril")

    def __init__(self, weights, means, scale_tril, *, validate_args=None):
        self.weights, self.means, self.scale_tril = weights, means, scale_tril
        super().__init__(
            batch_shape=(), event_shape=jnp.shape(means)[-1:], validate_args=validate_args
        )

    @property
    def num_components(self) -> int:
        return jnp.shape(self.weights)[-1]

    @property
    def covariances(self) -> Array:
        return self.scale_tril @ jnp.swapaxes(self.scale_tril, -1, -2)

    @property
    def mean(self) -> Array:
        return self.weights @ self.means

    @property
    def variance(self) -> Array:
        var_k = jnp.sum(self.scale_tril**2, axis=-1)  # (K, D) diagonal of L L^T
        second = self.weights @ (var_k + self.means**2)
        return second - self.mean**2

    def component_log_probs(self, value: ArrayLike) -> Array:
        """``(..., K)`` joint log densities log p(value, s = k)."""
        return _log_probs_chol(
            jnp.log(self.weights), self.means, self.scale_tril, jnp.asarray(value)
        )

    def log_prob(self, value: ArrayLike) -> Array:
        lp = self.component_log_probs(value)
        # value-preserving guard: -inf terms (zero weights) pass no NaN gradients
        lp = jnp.where(jnp.isneginf(lp), -jnp.inf, lp)
        return jss.logsumexp(lp, axis=-1)

    def cdf(self, value: ArrayLike) -> Array:
        """CDF of a 1-D mixture at ``value (..., 1)``, returning ``(...)``."""
        value = jnp.asarray(value)
        return mixture_cdf(MixtureParams(self.weights, self.means, self.covariances), value[..., 0])

    def sample_with_intermediates(self, key, sample_shape=()):
        key_s, key_e = jax.random.split(key)
        shape = tuple(sample_shape)
        s = jax.random.categorical(key_s, jnp.log(self.weights), shape=shape)
        eps = jax.random.normal(key_e, shape + self.event_shape, dtype=self.means.dtype)
        e = self.means[s] + jnp.einsum("...de,...e->...d", self.scale_tril[s], eps)
        return e, [s]

    def sample(self, key, sample_shape=()):
        return self.sample_with_intermediates(key, sample_shape)[0]


class MixtureWithBackground(dist.Distribution):
    """NumPyro distribution of ``w0 U(box) + (1 - w0) GaussianMixture`` (event ``(D,)``).

    A pytree; ``log_prob`` is :func:`mixture_log_prob` with the background (a value-preserving
    guard against ``-inf``); ``sample_with_intermediates(key, shape)`` returns ``(e (*shape, D),
    [s (*shape,)])`` with ``s = -1`` for a background (outlier) draw.

    Args:
        mixture: the Gaussian part, a :class:`GaussianMixture`.
        background: :class:`UniformBackground` with a scalar weight and scalar (D = 1) or
            ``(D,)`` ``low``/``high``.
    """

    arg_constraints = {}
    support = dist.constraints.real_vector
    pytree_data_fields = ("mixture", "background")

    def __init__(self, mixture: GaussianMixture, background: UniformBackground, *,
                 validate_args=None):
        self.mixture, self.background = mixture, background
        super().__init__(batch_shape=(), event_shape=mixture.event_shape,
                         validate_args=validate_args)

    def log_prob(self, value: ArrayLike) -> Array:
        value = jnp.asarray(value)
        lp = self.mixture.log_prob(value)
        if value.shape[-1] == 1:
            return _with_background(lp, value[..., 0], self.background)
        return _with_background(lp, value, self.background,
                                background_log_prob_box(self.background, value))

    def sample_with_intermediates(self, key, sample_shape=()):
        key_m, key_o, key_u = jax.random.split(key, 3)
        shape = tuple(sample_shape)
        e, [s] = self.mixture.sample_with_intermediates(key_m, shape)
        out = jax.random.uniform(key_o, shape) < self.background.weight
        u = jax.random.uniform(key_u, shape + e.shape[-1:], dtype=e.dtype,
                               minval=self.background.low, maxval=self.background.high)
        return jnp.where(out[..., None], u, e), [jnp.where(out, -1, s)]

    def sample(self, key, sample_shape=()):
        return self.sample_with_intermediates(key, sample_shape)[0]


def mixture_distribution(params: MixtureParams) -> GaussianMixture:
    """Return the mixture (6.3) as a NumPyro distribution (:class:`GaussianMixture`).

    The result is a pytree (passes through ``jit``/``vmap``) with event shape ``(D,)``;
    ``sample_with_intermediates(key, shape)`` returns ``(samples (*shape, D), [labels
    (*shape,)])``: the component labels (LOS/NLOS indicators for :func:`los_nlos_params`).

    Args:
        params: ``MixtureParams`` (checked when concrete).

    Returns:
        :class:`GaussianMixture`.
    """
    check_params(params)
    w, mu, cov = params
    return GaussianMixture(w, mu, jnp.linalg.cholesky(cov))
