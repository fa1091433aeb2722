"""Error densities: the one home of the Gaussian-mixture density (eqs. 6.1-6.4, 2.10).

One parameter pytree (:class:`MixtureParams`) describes every error model, optionally with a
uniform outlier background (:class:`UniformBackground`); the functions here evaluate it in pure
JAX (log space, Cholesky factors, ``logsumexp``); :mod:`toapos.models.distributions` wraps it
as a NumPyro distribution whose ``sample_with_intermediates`` returns the component labels (for
the LOS/NLOS model: 0 = LOS, 1 = NLOS), kept apart so that what only evaluates the density does
not import NumPyro (a third of a second per command).  The same density serves the simulators,
the mixture fitters, the position likelihoods and the trackers:

* any dimension: :func:`component_log_probs`, :func:`mixture_log_prob`;
* the fast one-dimensional path (scalar variances, no Cholesky) used inside Newton steps, EM
  passes and filter updates: :func:`component_log_probs_1d`, :func:`mixture_log_prob_1d`, and
  :func:`mixture_log_prob_derivatives_1d` (log p, its first and second derivative in closed
  form: the robust-ML Newton step);
* exact algebra of independent 1-D mixtures: :func:`mixture_sum_1d` (a TOF round trip
  e_dl + e_ul), :func:`mixture_difference_1d` (a TDOA e_j - e_ref), :func:`mixture_moments_1d`;
* the measurement-noise containers of positioning and tracking: :class:`GaussianNoise` (any
  covariance) and :class:`MixtureNoise` (an independent 1-D mixture per row).

Outlier background: the density is ``w0 U(x; a, b) + (1 - w0) sum_k pi_k N(x; mu_k, Sigma_k)``
with the Gaussian weights ``pi`` summing to one, so a model without a background is the
``w0 = 0`` case and a consumer that ignores the background still has a proper density.

Example:
    >>> import jax, jax.numpy as jnp
    >>> p = los_nlos_params(sigma_los=5.0, nlos_prob=0.2, nlos_mean=60.0, nlos_std=40.0)
    >>> mixture_log_prob(p, jnp.zeros((3, 1))).shape
    (3,)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.scipy.special as jss
import numpy as np
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "GaussianNoise",
    "MixtureNoise",
    "MixtureParams",
    "UniformBackground",
    "background_log_prob",
    "background_log_prob_box",
    "check_params",
    "component_log_probs",
    "component_log_probs_1d",
    "gaussian_params",
    "los_nlos_params",
    "mixture_cdf",
    "mixture_difference_1d",
    "mixture_log_prob",
    "mixture_log_prob_1d",
    "mixture_log_prob_derivatives_1d",
    "mixture_moments_1d",
    "mixture_params",
    "mixture_sum_1d",
    "whiten",
]

_LOG_2PI = math.log(2.0 * math.pi)


class MixtureParams(NamedTuple):
    """Parameters psi = (pi, mu, Sigma) of a K-component, D-dimensional Gaussian mixture (6.3).

    Attributes:
        weights: ``(num_components,)`` mixing weights pi^(k), on the simplex.
        means: ``(num_components, dim)`` component means mu^(k) [data units, e.g. m].
        covariances: ``(num_components, dim, dim)`` full covariances Sigma^(k) [units^2].

    Leading batch axes are allowed wherever a function says so (e.g. one mixture per
    measurement row in :class:`MixtureNoise`).
    """

    weights: Array
    means: Array
    covariances: Array


class UniformBackground(NamedTuple):
    """A uniform outlier component ``w0 U(a, b)`` beside the Gaussian mixture (mclust's "noise").

    Attributes:
        weight: ``()`` w0 in [0, 1), the outlier share (0 = no background).
        low: ``()`` a [data units].
        high: ``()`` b > a [data units]; the density is 1 / (b - a) inside [a, b], 0 outside.
    """

    weight: Array
    low: Array
    high: Array


class GaussianNoise(NamedTuple):
    """Gaussian measurement errors with covariance ``cov`` ``(M, M)`` [row units^2].

    Padding rows must have unit diagonal and zero off-diagonal (the covariance builders of
    :mod:`toapos.models.measurements` do this).
    """

    cov: Array


class MixtureNoise(NamedTuple):
    """Independent 1-D Gaussian-mixture errors, one mixture per row (robust positioning).

    Attributes:
        params: :class:`MixtureParams` with a leading row axis: weights ``(M, K)``, means
            ``(M, K, 1)``, covariances ``(M, K, 1, 1)`` [row units].  A Gaussian row is a
            one-component mixture; mixtures with fewer components pad with zero weights.
        background: optional :class:`UniformBackground` with ``(M,)`` leaves (one outlier
            component per row), or None.
    """

    params: MixtureParams
    background: UniformBackground | None = None


def _is_concrete(*arrays) -> bool:
    """True when none of the arrays is a JAX tracer (so values can be checked in Python)."""
    return not any(isinstance(a, jax.core.Tracer) for a in arrays)


def check_params(params: MixtureParams, *, atol: float = 1e-6) -> None:
    """Raise ``ValueError`` unless ``params`` is a valid mixture (shapes, simplex, PD covariances).

    Skipped silently for traced values (inside ``jit``/``vmap``), where Python checks are
    impossible; every public constructor calls it on concrete input.

    Args:
        params: weights ``(K,)``, means ``(K, D)``, covariances ``(K, D, D)``.
        atol: tolerance of the sum-to-one check of the weights.
    """
    w, mu, cov = params
    if not _is_concrete(w, mu, cov):
        return
    w, mu, cov = np.asarray(w), np.asarray(mu), np.asarray(cov)
    if w.ndim != 1 or mu.ndim != 2 or cov.ndim != 3:
        raise ValueError(
            "mixture parameters need weights (K,), means (K, D), covariances (K, D, D); got "
            f"{w.shape}, {mu.shape}, {cov.shape}"
        )
    k, d = mu.shape
    if w.shape[0] != k or cov.shape != (k, d, d):
        raise ValueError(
            f"inconsistent mixture shapes: weights {w.shape}, means {mu.shape}, "
            f"covariances {cov.shape} (expected ({k},), ({k}, {d}), ({k}, {d}, {d}))"
        )
    if k == 0 or d == 0:
        raise ValueError("a mixture needs at least one component of dimension at least one")
    for name, a in (("weights", w), ("means", mu), ("covariances", cov)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"mixture {name} contain non-finite values: {a.tolist()}")
    if np.any(w < 0) or abs(float(w.sum()) - 1.0) > atol:
        raise ValueError(f"mixture weights must be non-negative and sum to 1, got {w.tolist()}")
    if not np.allclose(cov, np.swapaxes(cov, -1, -2), rtol=1e-8, atol=1e-12):
        raise ValueError("mixture covariances must be symmetric")
    eig = np.linalg.eigvalsh(cov)
    bad = np.flatnonzero(eig.min(axis=-1) <= 0)
    if bad.size:
        raise ValueError(
            f"covariance of component {int(bad[0])} is not positive definite "
            f"(smallest eigenvalue {float(eig[bad[0]].min()):.3g})"
        )


def mixture_params(weights: ArrayLike, means: ArrayLike, covariances: ArrayLike) -> MixtureParams:
    """Build checked :class:`MixtureParams`, accepting the 1-D shorthand shapes.

    Args:
        weights: ``(K,)`` mixing weights on the simplex.
        means: ``(K, D)``, or ``(K,)`` for D = 1 [data units].
        covariances: ``(K, D, D)``, or ``(K,)`` variances for D = 1 [units^2].

    Returns:
        ``MixtureParams`` with the full shapes ``(K,)``, ``(K, D)``, ``(K, D, D)``.

    Raises:
        ValueError: on inconsistent shapes, weights off the simplex or non-PD covariances.
    """
    w = jnp.asarray(weights)
    mu = jnp.asarray(means, dtype=jnp.result_type(w, float))
    cov = jnp.asarray(covariances, dtype=mu.dtype)
    w = w.astype(mu.dtype)
    if mu.ndim == 1:
        mu = mu[:, None]
    if cov.ndim == 1:
        cov = cov[:, None, None]
    params = MixtureParams(w, mu, cov)
    check_params(params)
    return params


def gaussian_params(mean: ArrayLike, cov: ArrayLike) -> MixtureParams:
    """Return the one-component mixture N(mean, cov) (eq. 6.1 as the K = 1 case of 6.3).

    Args:
        mean: ``(D,)`` mean, or a scalar for D = 1 [data units].
        cov: ``(D, D)`` covariance, or a scalar variance for D = 1 [units^2].

    Returns:
        ``MixtureParams`` with weights ``(1,)``, means ``(1, D)``, covariances ``(1, D, D)``.
    """
    m = jnp.atleast_1d(jnp.asarray(mean, dtype=jnp.result_type(mean, float)))
    c = jnp.asarray(cov, dtype=m.dtype)
    if c.ndim == 0:
        c = c[None, None]
    return mixture_params(jnp.ones((1,), m.dtype), m[None, :], c[None, :, :])


def los_nlos_params(
    sigma_los: float, nlos_prob: float, nlos_mean: float, nlos_std: float
) -> MixtureParams:
    """Return the two-component LOS/NLOS TOA error model of Sec. 1.2 [N-27].

    p(e) = (1 - eps) N(e; 0, sigma_los^2) + eps N(e; nlos_mean, nlos_std^2): component 0 is LOS
    (zero mean), component 1 is NLOS (the thesis's H(e), here Gaussian, with a positive bias and
    a larger variance in physical use; only validity is enforced).

    Args:
        sigma_los: LOS standard deviation [m], > 0.
        nlos_prob: NLOS probability eps, in [0, 1].
        nlos_mean: NLOS bias [m].
        nlos_std: NLOS standard deviation [m], > 0.

    Returns:
        ``MixtureParams`` with K = 2, D = 1.
    """
    if not 0.0 <= nlos_prob <= 1.0:
        raise ValueError(f"nlos_prob must lie in [0, 1], got {nlos_prob}")
    if not (sigma_los > 0 and nlos_std > 0):
        raise ValueError(
            f"standard deviations must be positive, got sigma_los={sigma_los}, nlos_std={nlos_std}"
        )
    return mixture_params(
        jnp.array([1.0 - nlos_prob, nlos_prob]),
        jnp.array([0.0, nlos_mean]),
        jnp.array([sigma_los**2, nlos_std**2]),
    )


def whiten(chol: Array, diff: Array) -> Array:
    """Solve ``L z = diff`` for lower-triangular ``chol (K, D, D)`` and ``diff (..., K, D)``.

    Forward substitution unrolled over the (static, small) dimension: plain elementwise
    arithmetic that XLA fuses, much faster on CPU than a batched triangular-solve call for the
    D <= 8 of error models; larger D solve for L^-1 once per component and multiply.

    Returns:
        ``(..., K, D)`` whitened differences ``L^-1 diff``.
    """
    d = chol.shape[-1]
    if d > 8:
        # K small (D, D) triangular solves for L^-1, then one batched product: XLA's CPU
        # triangular solve against an (D, N) right-hand side is ~50x slower than this
        eye = jnp.broadcast_to(jnp.eye(d, dtype=chol.dtype), chol.shape)
        inv = jsl.solve_triangular(chol, eye, lower=True)  # (K, D, D)
        return jnp.einsum("kij,...kj->...ki", inv, diff)
    z = []
    for i in range(d):
        acc = diff[..., i]
        for j in range(i):
            acc = acc - chol[:, i, j] * z[j]
        z.append(acc / chol[:, i, i])
    return jnp.stack(z, axis=-1)


def _log_probs_chol(log_w: Array, mu: Array, chol: Array, x: Array) -> Array:
    """Per-component log pi + log N(x | mu, L L^T) from Cholesky factors (see below)."""
    d = mu.shape[-1]
    if x.ndim == 0 or x.shape[-1] != d:
        raise ValueError(
            f"points must have shape (..., {d}) for a {d}-dimensional mixture, got {x.shape}"
        )
    z = whiten(chol, x[..., None, :] - mu)  # (..., K, D)
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)  # (K,)
    return log_w - 0.5 * d * _LOG_2PI - half_logdet - 0.5 * jnp.sum(z * z, axis=-1)


def component_log_probs(params: MixtureParams, x: ArrayLike) -> Array:
    """Return log pi^(k) + log N(x | mu^(k), Sigma^(k)) per component (the terms of 6.3).

    With the Cholesky factor Sigma = L L^T: log N = -D/2 log 2pi - sum log diag L
    - |L^-1 (x - mu)|^2 / 2, the triangular solve unrolled for small D (:func:`whiten`).

    Args:
        params: ``MixtureParams`` (weights ``(K,)``, means ``(K, D)``, covariances ``(K, D, D)``).
        x: ``(..., D)`` points [data units].

    Returns:
        ``(..., K)`` joint log densities log p(x, s = k).
    """
    w, mu, cov = params
    return _log_probs_chol(jnp.log(w), mu, jnp.linalg.cholesky(cov), jnp.asarray(x))


def component_log_probs_1d(log_weights: Array, means: Array, variances: Array, x: Array, *,
                           unrolled: bool = False):
    """The fast 1-D path of :func:`component_log_probs`: scalar variances, no Cholesky.

    log pi_k - 1/2 log(2 pi v_k) - (x - mu_k)^2 / (2 v_k), broadcasting ``x[..., None]``
    against the component axis.

    Args:
        log_weights, means, variances: ``(..., K)`` [log, data units, units^2].
        x: ``(...)`` scalar points (not ``(..., 1)``).
        unrolled: return a list of K arrays shaped like ``x`` instead of one ``(..., K)``
            array (needs ``(K,)`` parameters; the per-component constants are computed once,
            and elementwise kernels over the points -- the fused EM pass -- fuse best this way).

    Returns:
        ``(..., K)``, or with ``unrolled`` a list of K arrays ``(...)``.
    """
    if unrolled:
        const = log_weights - 0.5 * (_LOG_2PI + jnp.log(variances))
        half_prec = 0.5 / variances
        return [const[j] - half_prec[j] * (x - means[j]) ** 2
                for j in range(log_weights.shape[-1])]  # static K
    d = x[..., None] - means
    return log_weights - 0.5 * (_LOG_2PI + jnp.log(variances)) - 0.5 * d * d / variances


def mixture_log_prob_1d(params: MixtureParams, x: Array,
                        background: UniformBackground | None = None) -> Array:
    """log p(x) of 1-D mixtures (6.3) with batch axes, optionally with an outlier background.

    Args:
        params: weights ``(..., K)``, means ``(..., K, 1)``, covariances ``(..., K, 1, 1)``
            (e.g. one mixture per measurement row); zero weights are ignored.
        x: ``(...)`` scalar points.
        background: :class:`UniformBackground` with ``(...)`` leaves, or None.

    Returns:
        ``(...)`` log densities.
    """
    lp = jss.logsumexp(component_log_probs_1d(
        jnp.log(params.weights), params.means[..., 0], params.covariances[..., 0, 0], x), axis=-1)
    if background is None:
        return lp
    return _with_background(lp, x, background)


def mixture_log_prob_derivatives_1d(params: MixtureParams, x: Array,
                                    background: UniformBackground | None = None):
    """log p(x), d/dx log p(x) and d^2/dx^2 log p(x) of 1-D mixtures, in closed form.

    With responsibilities r_k = pi_k N(x; mu_k, v_k) / sum_j pi_j N(x; mu_j, v_j) and
    b_k = -(x - mu_k) / v_k: p'/p = rho sum_k r_k b_k and p''/p = rho sum_k r_k (b_k^2 - 1/v_k),
    where rho = (1 - w0) p_gauss / p is the Gaussian share (1 without a background; the uniform
    background is flat inside [a, b], so it adds no slope); d2 = p''/p - (p'/p)^2.

    Args:
        params, x, background: as :func:`mixture_log_prob_1d`.

    Returns:
        ``(log_prob, d1, d2)``, each ``(...)`` [log, 1/units, 1/units^2].
    """
    v = params.covariances[..., 0, 0]
    mu = params.means[..., 0]
    a = component_log_probs_1d(jnp.log(params.weights), mu, v, x)
    lpg = jss.logsumexp(a, axis=-1)
    r = jnp.exp(a - lpg[..., None])
    b = (mu - x[..., None]) / v
    m1 = jnp.sum(r * b, axis=-1)
    m2 = jnp.sum(r * (b * b - 1.0 / v), axis=-1)
    if background is None:
        return lpg, m1, m2 - m1 * m1
    lp = _with_background(lpg, x, background)
    rho = jnp.exp(jnp.log1p(-background.weight) + lpg - lp)
    d1 = rho * m1
    return lp, d1, rho * m2 - d1 * d1


def background_log_prob(background: UniformBackground, x: Array) -> Array:
    """log(w0 / (b - a)) inside [a, b] and -inf outside (``-inf`` everywhere when w0 = 0)."""
    inside = (x >= background.low) & (x <= background.high)
    width = jnp.maximum(background.high - background.low, jnp.finfo(jnp.result_type(x)).tiny)
    return jnp.where(inside, jnp.log(background.weight) - jnp.log(width), -jnp.inf)


def background_log_prob_box(background: UniformBackground, x: Array) -> Array:
    """log(w0 / volume) inside the box [a, b] and -inf outside, for ``x (..., D)``.

    ``low``/``high`` are ``(D,)`` (one range per dimension) or scalars (the same range in
    every dimension); D = 1 is :func:`background_log_prob` of ``x[..., 0]``.
    """
    low, high = jnp.asarray(background.low), jnp.asarray(background.high)
    d = jnp.shape(x)[-1]
    inside = jnp.all((x >= low) & (x <= high), axis=-1)
    width = jnp.maximum(high - low, jnp.finfo(jnp.result_type(x)).tiny)
    log_volume = jnp.sum(jnp.broadcast_to(jnp.log(width), (d,)))
    return jnp.where(inside, jnp.log(background.weight) - log_volume, -jnp.inf)


def _with_background(lp: Array, x: Array, background: UniformBackground,
                     lb: Array | None = None) -> Array:
    """logaddexp(log(1 - w0) + lp, log w0 - log(b - a)), with a value-preserving -inf guard.

    ``lb``: the background's log density if already known (the box of D > 1).
    """
    lb = background_log_prob(background, x) if lb is None else lb
    lg = jnp.log1p(-background.weight) + lp
    top = jnp.maximum(lg, lb)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    return top + jnp.log(jnp.exp(lg - top) + jnp.exp(lb - top))


def mixture_sum_1d(a: MixtureParams, b: MixtureParams) -> MixtureParams:
    """Density of e_a + e_b for independent 1-D mixtures: exact, K_a K_b components.

    Weights w_a w_b, means mu_a + mu_b, variances v_a + v_b (component i * K_b + j pairs
    component i of ``a`` with component j of ``b``).  Used for the TOF round trip e_dl + e_ul.
    """
    return _pairwise(a, b, 1.0)


def mixture_difference_1d(a: MixtureParams, b: MixtureParams) -> MixtureParams:
    """Density of e_a - e_b for independent 1-D mixtures: exact, K_a K_b components.

    Weights w_a w_b, means mu_a - mu_b, variances v_a + v_b.  Used for a TDOA e_j - e_ref.
    """
    return _pairwise(a, b, -1.0)


def _pairwise(a: MixtureParams, b: MixtureParams, sign: float) -> MixtureParams:
    # Indexing and arithmetic only: NumPy inputs give NumPy outputs (the error-model tables of
    # toapos.analysis.error_models build their TOF/TDOA densities with it).
    w = (a.weights[:, None] * b.weights[None, :]).reshape(-1)
    mu = (a.means[:, None, 0] + sign * b.means[None, :, 0]).reshape(-1, 1)
    var = (a.covariances[:, None, 0, 0] + b.covariances[None, :, 0, 0]).reshape(-1, 1, 1)
    return MixtureParams(w, mu, var)


def mixture_moments_1d(params: MixtureParams) -> tuple[Array, Array]:
    """Mean and variance of 1-D mixtures ``(...)`` (batch axes lead, components last)."""
    w = params.weights
    mu = params.means[..., 0]
    var = params.covariances[..., 0, 0]
    mean = jnp.sum(w * mu, axis=-1)
    return mean, jnp.sum(w * (var + mu * mu), axis=-1) - mean * mean


def mixture_log_prob(params: MixtureParams, x: ArrayLike,
                     background: UniformBackground | None = None) -> Array:
    """Return log p(x) = log sum_k pi^(k) N(x | mu^(k), Sigma^(k)) (eq. 6.3), in log space.

    Zero weights give -inf terms that ``logsumexp`` ignores.  With a ``background`` the density
    is ``w0 U(a, b) + (1 - w0) sum_k pi_k N`` (module docstring; a box for D > 1,
    :func:`background_log_prob_box`).

    Args:
        params: ``MixtureParams`` with K components of dimension D.
        x: ``(..., D)`` points [data units].
        background: optional :class:`UniformBackground` (scalar weight; scalar or ``(D,)``
            ``low``/``high``).

    Returns:
        ``(...)`` log densities [log units^-D].
    """
    lp = jss.logsumexp(component_log_probs(params, x), axis=-1)
    if background is None:
        return lp
    x = jnp.asarray(x)
    if params.means.shape[-1] != 1:
        return _with_background(lp, x, background, background_log_prob_box(background, x))
    return _with_background(lp, x[..., 0], background)


def mixture_cdf(params: MixtureParams, x: ArrayLike,
                background: UniformBackground | None = None) -> Array:
    """Return the CDF F(x) = sum_k pi^(k) Phi((x - mu^(k)) / sigma^(k)) of a 1-D mixture.

    With a ``background`` the CDF of ``w0 U(a, b) + (1 - w0) sum_k pi_k N``:
    ``w0 clip((x - a) / (b - a), 0, 1) + (1 - w0) F(x)``.

    Args:
        params: ``MixtureParams`` with D = 1.
        x: ``(...)`` scalar points [data units] (not ``(..., 1)``).
        background: optional :class:`UniformBackground` (scalar leaves).

    Returns:
        ``(...)`` probabilities in [0, 1].
    """
    w, mu, cov = params
    if mu.shape[-1] != 1:
        raise ValueError(f"mixture_cdf needs a one-dimensional mixture, got dim {mu.shape[-1]}")
    x = jnp.asarray(x)
    sd = jnp.sqrt(cov[:, 0, 0])
    u = (x[..., None] - mu[:, 0]) / sd
    cdf = jnp.sum(w * jss.ndtr(u), axis=-1)
    if background is None:
        return cdf
    width = jnp.maximum(background.high - background.low, jnp.finfo(cdf.dtype).tiny)
    uniform = jnp.clip((x - background.low) / width, 0.0, 1.0)
    return background.weight * uniform + (1.0 - background.weight) * cdf


_DISTRIBUTIONS = ("GaussianMixture", "MixtureWithBackground", "mixture_distribution")


def __getattr__(name):
    # the NumPyro distributions live in toapos.models.distributions (imported on use: NumPyro
    # is a third of a second to import, and evaluating a density does not need it)
    if name in _DISTRIBUTIONS:
        from toapos.models import distributions

        return getattr(distributions, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
