"""Gibbs sampler for Gaussian mixtures with the thesis's priors (Sec. 6.1.3; Algorithm 6).

One iteration (``gibbs_step``) draws, in order:

* labels ``s_n`` from (6.17) (log space, inverse CDF with one uniform per point);
* ``Sigma_k ~ IW(nu0 + N_k, Omega0 + Theta_k)`` (6.18a-b), with Theta_k = 0 when N_k = 0 (a draw
  from the prior);
* ``mu_k ~ N(m_k, Sigma_k / (tau + N_k))`` with ``m_k = (tau m0 + N_k ebar_k) / (tau + N_k)``
  (6.19a-c);
* ``pi ~ Dir(alpha0 + N)`` (6.20).

Inverse-Wishart draws use the Bartlett decomposition: for ``Omega = L L^T`` and the lower
triangular Bartlett factor A (``A_ii^2 ~ chi2(nu - i)``, ``A_ij ~ N(0, 1)`` below the diagonal),
``Sigma = (L A^-T)(L A^-T)^T ~ IW(nu, Omega)`` (scipy's ``invwishart(df=nu, scale=Omega)``).

The chain is a ``lax.scan`` over iterations, ``vmap``ped over chains (and, in the study, over data
sets).  The initial state is a draw from the priors (6.12)-(6.14), as Algorithm 6 says.  Label
switching is handled by :mod:`toapos.inference.relabel` before any summary.

``gibbs_step`` (with ``sample_labels`` / ``sample_params_given_labels``) is the plain reference
form of one sweep.  :func:`run_chain` runs the same conditionals through a fused sweep (see the
comment block above ``_run_fused``: standardised coordinates, quadratic features so that labels and
sufficient statistics come from one pass over the data, SplitMix64 uniforms, unrolled small-D
algebra), about 7x faster per sweep on CPU; tests check each ingredient against the reference and
the two chains' posteriors against each other.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import gammaln, logsumexp, multigammaln

from toapos.inference import em
from toapos.models.mixture import OUTLIER_CONCENTRATION, MixturePrior, _default_prior_jit
from toapos.models.noise import MixtureParams, component_log_probs, whiten

__all__ = [
    "GibbsSamples",
    "fit_gibbs",
    "gibbs_step",
    "log_prior",
    "point_estimate",
    "run_chain",
    "sample_inverse_wishart",
    "sample_labels",
    "sample_params_given_labels",
    "sample_gamma",
    "sample_prior",
]


class GibbsSamples(NamedTuple):
    """Draws of one or more chains.

    Attributes:
        params: :class:`MixtureParams` with leading axes ``(num_chains, num_samples)`` (kept
            draws, after burn-in).
        log_joint: ``(num_chains, num_warmup + num_samples)`` ``log p(e|psi_i) + log p(psi_i)``
            at the state entering iteration i (i = 0 is the prior draw).
        counts: ``(num_chains, num_samples, K)`` N_k of the labels behind each kept draw.
        outlier_weight: ``(num_chains, num_samples)`` w0 of the outlier background [N-36], or
            None without one.
    """

    params: MixtureParams
    log_joint: Array
    counts: Array
    outlier_weight: Array | None = None


NUM_GAMMA_PROPOSALS = 8
_UNIFORMS_PER_GAMMA = 2 * NUM_GAMMA_PROPOSALS + 1


def _uniforms(key: Array, n: int, dtype) -> Array:
    """``n`` uniforms in (0, 1): one PRNG call per Gibbs stage (each call costs compile time)."""
    return jax.random.uniform(key, (n,), dtype=dtype, minval=jnp.finfo(dtype).tiny, maxval=1.0)


def _normal(u: Array) -> Array:
    """Standard normals from an even number of uniforms (Box-Muller: cos and sin branches)."""
    flat = u.reshape(-1)
    h = flat.shape[0] // 2
    r = jnp.sqrt(-2.0 * jnp.log(flat[:h]))
    t = 2.0 * jnp.pi * flat[h:]
    return jnp.concatenate([r * jnp.cos(t), r * jnp.sin(t)]).reshape(u.shape)


def _gamma_from_uniforms(u: Array, shape: Array) -> Array:
    """Gamma(shape, 1) from ``(17, *shape.shape)`` uniforms; see :func:`sample_gamma`."""
    dtype = shape.dtype
    boost = shape < 1.0
    a = jnp.where(boost, shape + 1.0, shape)
    d = a - 1.0 / 3.0
    c = 1.0 / jnp.sqrt(9.0 * d)
    z = _normal(u[:NUM_GAMMA_PROPOSALS])
    log_u = jnp.log(u[NUM_GAMMA_PROPOSALS: 2 * NUM_GAMMA_PROPOSALS])
    v = (1.0 + c * z) ** 3
    v_safe = jnp.where(v > 0, v, jnp.ones((), dtype))
    accept = (v > 0) & (log_u < 0.5 * z * z + d - d * v_safe + d * jnp.log(v_safe))
    first = jnp.argmax(accept, axis=0)
    idx = jnp.where(jnp.any(accept, axis=0), first, NUM_GAMMA_PROPOSALS - 1)
    v_pick = jnp.take_along_axis(v_safe, idx[None], axis=0)[0]
    log_g = jnp.log(d) + jnp.log(v_pick)
    log_g = jnp.where(boost, log_g + jnp.log(u[-1]) / shape, log_g)
    return jnp.exp(log_g)


def sample_gamma(key: Array, shape: Array, dtype=None) -> Array:
    """Draw ``Gamma(shape, 1)`` variates, elementwise, without a rejection loop.

    Marsaglia & Tsang (2000): for ``a >= 1`` with ``d = a - 1/3``, ``c = 1/sqrt(9d)``, propose
    ``v = (1 + c z)^3`` with ``z ~ N(0, 1)`` and accept when ``log u < z^2/2 + d - d v + d log v``;
    ``a < 1`` uses ``G(a) = G(a + 1) u^(1/a)`` (computed in log space).  Instead of a
    ``while_loop`` (slow to compile, serialised under ``vmap``) each variate gets
    ``NUM_GAMMA_PROPOSALS = 8`` proposals at once and keeps the first accepted one; the acceptance
    rate is >= 0.95, so all 8 are rejected with probability < 4e-11, in which case the last
    proposal is returned (a documented, negligible approximation).

    Args:
        key: PRNG key.
        shape: array of shape parameters a > 0.
        dtype: float dtype (default that of ``shape``).

    Returns:
        Array of the same shape as ``shape``.
    """
    shape = jnp.asarray(shape)
    dtype = shape.dtype if dtype is None else dtype
    shape = shape.astype(dtype)
    u = _uniforms(key, _UNIFORMS_PER_GAMMA * shape.size, dtype)
    return _gamma_from_uniforms(u.reshape((_UNIFORMS_PER_GAMMA,) + shape.shape), shape)


def _gamma_and_normals(key: Array, shapes: Array, normal_shape: tuple, dtype):
    """Gamma(shapes) and standard normals of ``normal_shape`` from a single PRNG call."""
    m = shapes.shape[0]
    n_norm = math.prod(normal_shape)
    u = _uniforms(key, _UNIFORMS_PER_GAMMA * m + n_norm + n_norm % 2, dtype)
    g = _gamma_from_uniforms(u[: _UNIFORMS_PER_GAMMA * m].reshape(-1, m), shapes)
    return g, _normal(u[_UNIFORMS_PER_GAMMA * m:])[:n_norm].reshape(normal_shape)


def _dirichlet_from_gamma(g: Array) -> Array:
    """Normalise Gamma(alpha_k) draws to a Dirichlet(alpha) draw; never exactly 0."""
    w = g / jnp.sum(g)
    w = jnp.maximum(w, jnp.finfo(g.dtype).tiny)
    return w / jnp.sum(w)


def _iw_from_bartlett(chi2: Array, normals: Array, scale: Array) -> Array:
    """``Sigma = (L A^-T)(L A^-T)^T`` from Bartlett ingredients (see module docstring).

    Args:
        chi2: ``(D,)`` draws ``chi2(nu - i)``, i = 0..D-1.
        normals: ``(D, D)`` standard normals (only the strict lower triangle is used).
        scale: ``(D, D)`` inverse-Wishart scale Omega.
    """
    d = scale.shape[-1]
    a = jnp.tril(normals, -1) + jnp.diag(jnp.sqrt(chi2))
    # rows of whiten(A, I) are A^-1 e_i, i.e. the matrix A^-T
    a_inv_t = whiten(a[None], jnp.eye(d, dtype=scale.dtype)[:, None, :])[:, 0, :]
    m = jnp.linalg.cholesky(scale) @ a_inv_t
    return m @ m.T


def sample_inverse_wishart(key: Array, df: Array, scale: Array) -> Array:
    """Draw ``Sigma ~ IW(df, scale)`` (density ``|S|^-(df+D+1)/2 exp(-tr(scale S^-1)/2)``).

    Args:
        key: PRNG key.
        df: ``()`` degrees of freedom (> D - 1).
        scale: ``(D, D)`` positive-definite scale matrix.

    Returns:
        ``(D, D)`` covariance draw.
    """
    d = scale.shape[-1]
    shapes = 0.5 * (df - jnp.arange(d, dtype=scale.dtype))
    n_norm = d * d + (d * d) % 2
    u = _uniforms(key, _UNIFORMS_PER_GAMMA * d + n_norm, scale.dtype)
    chi2 = 2.0 * _gamma_from_uniforms(u[: _UNIFORMS_PER_GAMMA * d].reshape(-1, d), shapes)
    normals = _normal(u[_UNIFORMS_PER_GAMMA * d:])[: d * d].reshape(d, d)
    return _iw_from_bartlett(chi2, normals, scale)


def sample_prior(key: Array, prior: MixturePrior) -> MixtureParams:
    """Draw psi from (6.12)-(6.14): Sigma ~ IW, mu | Sigma ~ N(m0, Sigma/tau), pi ~ Dir."""
    k, d = prior.m0.shape
    dtype = prior.m0.dtype
    shapes = jnp.concatenate([(0.5 * (prior.nu0[:, None] - jnp.arange(d, dtype=dtype))).ravel(),
                              prior.alpha0])
    g, normals = _gamma_and_normals(key, shapes, (k, d + 1, d), dtype)
    covs = jax.vmap(_iw_from_bartlett)(2.0 * g[: k * d].reshape(k, d), normals[:, :d],
                                       prior.omega0)
    chol = jnp.linalg.cholesky(covs)
    means = prior.m0 + jnp.einsum("kij,kj->ki", chol, normals[:, d]) / jnp.sqrt(prior.tau)[:, None]
    return MixtureParams(_dirichlet_from_gamma(g[k * d:]), means, covs)


def log_prior(params: MixtureParams, prior: MixturePrior) -> Array:
    """log p(psi) (6.15): Dir(pi) x prod_k N(mu_k | m0, Sigma_k/tau) IW(Sigma_k | nu0, Omega0)."""
    k, d = prior.m0.shape
    a = prior.alpha0
    log_dir = gammaln(jnp.sum(a)) - jnp.sum(gammaln(a)) + jnp.sum((a - 1) * jnp.log(params.weights))
    chol = _chol_small(params.covariances)  # unrolled for small D (fast under vmap)
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)  # (K,)
    inv = _tri_inv_small(chol)  # L^-1
    z = jnp.einsum("kij,kj->ki", inv, params.means - prior.m0)
    log_norm = (-0.5 * d * jnp.log(2 * jnp.pi) - 0.5 * (log_det - d * jnp.log(prior.tau))
                - 0.5 * prior.tau * jnp.sum(z * z, axis=-1))
    tr = jnp.sum(_mm(jnp.swapaxes(inv, -1, -2), inv) * prior.omega0, axis=(-1, -2))  # tr(O S^-1)
    nu = prior.nu0
    log_det_omega = jnp.linalg.slogdet(prior.omega0)[1]
    log_iw = (0.5 * nu * log_det_omega - 0.5 * nu * d * jnp.log(2.0)
              - multigammaln(0.5 * nu, d) - 0.5 * (nu + d + 1) * log_det - 0.5 * tr)
    return log_dir + jnp.sum(log_norm + log_iw)


def sample_labels(key: Array, params: MixtureParams, x: Array) -> tuple[Array, Array]:
    """Draw ``s_n`` from (6.17) for all n; also return log p(x | params).

    Returns:
        ``(labels (N,) int, log_likelihood ())``.
    """
    log_joint = component_log_probs(params, x)  # (N, K)
    log_norm = logsumexp(log_joint, axis=1, keepdims=True)
    # inverse CDF with one uniform per point (cheaper than K Gumbels per point)
    cdf = jnp.cumsum(jnp.exp(log_joint - log_norm), axis=1)[:, :-1]  # (N, K-1)
    u = jax.random.uniform(key, (x.shape[0], 1), dtype=x.dtype)
    labels = jnp.sum(u > cdf, axis=1)
    return labels, jnp.sum(log_norm)


def sample_params_given_labels(key: Array, x: Array, labels: Array, prior: MixturePrior):
    """Draw (Sigma, mu, pi) given the labels from (6.18)-(6.20).

    Args:
        key: PRNG key.
        x: ``(N, D)`` data.
        labels: ``(N,)`` component labels.
        prior: hyperparameters.

    Returns:
        ``(params, counts (K,))``.
    """
    k, d = prior.m0.shape
    onehot = jax.nn.one_hot(labels, k, dtype=x.dtype)  # (N, K)
    nk = jnp.sum(onehot, axis=0)
    ebar = (onehot.T @ x) / jnp.maximum(nk, 1.0)[:, None]  # 0 for empty components
    diff = x[None, :, :] - ebar[:, None, :]  # (K, N, D)
    scatter = jnp.einsum("nk,kni,knj->kij", onehot, diff, diff)
    dm = prior.m0 - ebar
    shrink = nk * prior.tau / (nk + prior.tau)
    theta = shrink[:, None, None] * dm[:, :, None] * dm[:, None, :] + scatter  # (6.18b)
    # one batch of uniforms for the Bartlett chi-squares, the Dirichlet and the normals
    nu = prior.nu0 + nk
    shapes = jnp.concatenate([(0.5 * (nu[:, None] - jnp.arange(d, dtype=x.dtype))).ravel(),
                              prior.alpha0 + nk])
    g, normals = _gamma_and_normals(key, shapes, (k, d + 1, d), x.dtype)
    chi2 = 2.0 * g[: k * d].reshape(k, d)
    scale = prior.omega0 + theta
    scale = 0.5 * (scale + jnp.swapaxes(scale, -1, -2))
    covs = jax.vmap(_iw_from_bartlett)(chi2, normals[:, :d], scale)  # (6.18a)
    post_mean = (prior.tau[:, None] * prior.m0 + nk[:, None] * ebar) / (prior.tau + nk)[:, None]
    chol = jnp.linalg.cholesky(covs)
    z = normals[:, d]
    means = post_mean + jnp.einsum("kij,kj->ki", chol, z) / jnp.sqrt(prior.tau + nk)[:, None]
    weights = _dirichlet_from_gamma(g[k * d:])  # Dir(alpha0 + N) (6.20), never exactly 0
    return MixtureParams(weights, means, covs), nk


def gibbs_step(key: Array, params: MixtureParams, x: Array, prior: MixturePrior):
    """One sweep of Algorithm 6: labels (6.17), then Sigma (6.18), mu (6.19), pi (6.20).

    Returns:
        ``(new_params, counts (K,), log_likelihood_at_params ())``; add :func:`log_prior` for
        the log joint (done after the loop, vectorised over draws).
    """
    k_s, k_p = jax.random.split(key)
    labels, ll = sample_labels(k_s, params, x)
    new, nk = sample_params_given_labels(k_p, x, labels, prior)
    return new, nk, ll


# ----------------------------------------------------------------------------------------------
# The fused sweep behind run_chain (same conditionals (6.17)-(6.20), fewer passes over the data)
# ----------------------------------------------------------------------------------------------
#
# * Standardised coordinates: the chain runs on z = (x - c) / s (c, s: per-dimension data mean and
#   standard deviation) with the prior mapped accordingly (m0' = (m0 - c)/s, Omega0' = Omega0 /
#   (s s^T), tau, nu0, alpha0 unchanged).  The NIW-Gaussian mixture is equivariant under this
#   affine map, so the draws mapped back (mu = c + s mu', Sigma = (s s^T) * Sigma') have exactly the
#   posterior of the untransformed chain; the map keeps the quadratic features below well scaled.
# * Features phi(z) = [1, z_i, z_i z_j (i <= j)] (F = 1 + D + D(D+1)/2): log pi_k + log N(z|mu_k,
#   Sigma_k) = W_k . phi(z), with W_k from (pi_k, mu_k, Sigma_k^-1, log|Sigma_k|).  One pass gives
#   the log-odds, the labels (6.17) (one uniform per point, inverse CDF) and the sufficient
#   statistics sum_n [s_n = k] phi(z_n) = (N_k, sum z, sum z z^T) needed by (6.18)-(6.19); no
#   (N, K) one-hot or (K, N, D) residuals are materialised.  K = 2 uses one exp per point (the
#   log-odds d = l_1 - l_0): s_n = 1 iff u_n (1 + e^-|d|) < (1 if d > 0 else e^-|d|).
# * log p(z | psi) = sum_n [m_n + log t_n] with t_n in [1, K] is accumulated as the log of block
#   products of t_n (blocks short enough not to overflow): one log per block instead of per point.
# * Inverse-Wishart by Bartlett with small-D algebra unrolled: Sigma = M M^T, M = L A^-T
#   (L = chol(Omega_post)); M is also the square root used for mu ~ N(m, Sigma/(tau + N_k)), and the
#   precision for the next label step is (L^-T A)(L^-T A)^T, log|Sigma| = 2 log|L| - sum log chi2.
# * Uniforms: with 64-bit types enabled, a counter-based SplitMix64 stream (Steele, Lea & Flood
#   2014; passes BigCrush) u = mix64(seed + i * gamma) seeded per chain from the JAX key, i = sweep
#   * M + j; ~10x cheaper on CPU than a ``jax.random`` call per sweep.  Without x64 a
#   ``jax.random.uniform`` call per sweep (``fold_in(key, sweep)``) is used instead.

_GOLDEN = 0x9E3779B97F4A7C15
_MIX1 = 0xBF58476D1CE4E5B9
_MIX2 = 0x94D049BB133111EB


def _x64() -> bool:
    return jnp.zeros((), jnp.uint64).dtype == jnp.dtype("uint64")


def _splitmix64(seed: Array, counter: Array) -> Array:
    """SplitMix64 output ``mix64(seed + counter * gamma)`` (uint64, elementwise)."""
    u64 = jnp.uint64
    z = seed + counter * u64(_GOLDEN)
    z = (z ^ (z >> u64(30))) * u64(_MIX1)
    z = (z ^ (z >> u64(27))) * u64(_MIX2)
    return z ^ (z >> u64(31))


def _bits_to_uniform(bits: Array, dtype) -> Array:
    """Uniforms strictly inside (0, 1) from uint64 bits: (2m + 1) / 2^(p+1) for p-bit m."""
    if jnp.dtype(dtype) == jnp.dtype("float64"):
        one = lax.bitcast_convert_type((bits >> jnp.uint64(12)) | jnp.uint64(0x3FF0000000000000),
                                       jnp.float64)
        return (one - 1.0) + 2.0**-53  # exact: (2m + 1) 2^-53, m < 2^52
    m = (bits >> jnp.uint64(41)).astype(jnp.int32).astype(dtype)  # 23 bits
    return (m + 0.5) * (2.0**-23)


class _Stream(NamedTuple):
    """Per-chain source of uniforms: SplitMix64 ``seed`` (x64) or a JAX ``key`` (fallback)."""

    seed: Array | None
    key: Array | None


def _make_stream(key: Array) -> _Stream:
    if _x64():
        return _Stream(jax.random.bits(key, (), jnp.uint64), None)
    return _Stream(None, key)


def _stream_uniforms(stream: _Stream, sweep: Array, n: int, dtype) -> Array:
    """``n`` uniforms in (0, 1) for sweep number ``sweep`` (disjoint counters per sweep)."""
    if stream.seed is not None:
        ctr = sweep.astype(jnp.uint64) * jnp.uint64(n) + jnp.arange(n, dtype=jnp.uint64)
        return _bits_to_uniform(_splitmix64(stream.seed, ctr), dtype)
    return _uniforms(jax.random.fold_in(stream.key, sweep), n, dtype)


def _pairs(d: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(d) for j in range(i, d)]


def _features(z: Array) -> Array:
    """``(F, N)`` rows 1, z_i, z_i z_j (i <= j) of ``z (N, D)``."""
    d = z.shape[1]
    rows = [jnp.ones_like(z[:, 0])] + [z[:, i] for i in range(d)]
    rows += [z[:, i] * z[:, j] for i, j in _pairs(d)]
    return jnp.stack(rows)


def _mm(a: Array, b: Array) -> Array:
    """Batched small matrix product ``a @ b`` as broadcast-multiply-sum (fuses on CPU)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _chol_small(a: Array) -> Array:
    """Lower Cholesky factor of ``(..., D, D)`` SPD matrices, unrolled (D small and static)."""
    d = a.shape[-1]
    if d > 8:
        return jnp.linalg.cholesky(a)
    ll = [[None] * d for _ in range(d)]
    zero = jnp.zeros_like(a[..., 0, 0])
    for j in range(d):
        ll[j][j] = jnp.sqrt(a[..., j, j] - sum((ll[j][k] ** 2 for k in range(j)), start=zero))
        for i in range(j + 1, d):
            s = a[..., i, j] - sum((ll[i][k] * ll[j][k] for k in range(j)), start=zero)
            ll[i][j] = s / ll[j][j]
    return jnp.stack([jnp.stack([ll[i][j] if j <= i else zero for j in range(d)], -1)
                      for i in range(d)], -2)


def _tri_inv_small(lo: Array) -> Array:
    """Inverse of lower-triangular ``(..., D, D)`` matrices, unrolled (D small and static)."""
    d = lo.shape[-1]
    if d > 8:
        eye = jnp.broadcast_to(jnp.eye(d, dtype=lo.dtype), lo.shape)
        return solve_triangular(lo, eye, lower=True)
    x = [[None] * d for _ in range(d)]
    zero = jnp.zeros_like(lo[..., 0, 0])
    for i in range(d):
        x[i][i] = 1.0 / lo[..., i, i]
        for j in range(i):
            acc = sum((lo[..., i, k] * x[k][j] for k in range(j, i)), start=zero)
            x[i][j] = -acc * x[i][i]
    return jnp.stack([jnp.stack([x[i][j] if j <= i else zero for j in range(d)], -1)
                      for i in range(d)], -2)


def _coefficients(log_w: Array, means: Array, prec: Array, log_det: Array) -> Array:
    """``W (K, F)`` with ``W_k . phi(z) = log pi_k + log N(z | mu_k, Sigma_k)``."""
    d = means.shape[-1]
    b = jnp.einsum("kij,kj->ki", prec, means)
    a = log_w - 0.5 * d * math.log(2 * math.pi) - 0.5 * log_det - 0.5 * jnp.sum(b * means, -1)
    q = [(-0.5 if i == j else -1.0) * prec[:, i, j] for i, j in _pairs(d)]
    return jnp.concatenate([a[:, None], b, jnp.stack(q, -1)], axis=1)


def _coefficients_from_params(params: MixtureParams) -> Array:
    chol = _chol_small(params.covariances)
    inv = _tri_inv_small(chol)
    prec = _mm(jnp.swapaxes(inv, -1, -2), inv)
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)
    return _coefficients(jnp.log(params.weights), params.means, prec, log_det)


def _sum_log(t: Array, bound: float) -> Array:
    """``sum log t`` over the last axis for ``t`` in [1, bound], via block products."""
    n = t.shape[-1]
    per = max(1, int(math.log2(float(jnp.finfo(t.dtype).max)) // math.log2(max(bound, 2.0))) - 1)
    per = min(per, n)
    pad = (-n) % per
    if pad:
        t = jnp.concatenate([t, jnp.ones(t.shape[:-1] + (pad,), t.dtype)], axis=-1)
    blocks = t.reshape(t.shape[:-1] + (-1, per))
    return jnp.sum(jnp.log(jnp.prod(blocks, axis=-1)), axis=-1)


def _label_pass(coef: Array, phi: Array, total: Array, u: Array):
    """Labels (6.17) and their statistics in one pass.

    Args:
        coef: ``(K, F)`` coefficients (:func:`_coefficients`).
        phi: ``(F, N)`` features; total: ``(F,)`` their sums over n.
        u: ``(N,)`` uniforms.

    Returns:
        ``(stats (K, F) = sum_n [s_n = k] phi_n, log p(z | psi) ())``.
    """
    k = coef.shape[0]
    if k == 1:
        return total[None], jnp.dot(coef[0], total)
    if k == 2:
        w = coef[1] - coef[0]
        d = sum(w[f] * phi[f] for f in range(phi.shape[0]))
        e = jnp.exp(-jnp.abs(d))
        s = (u * (1.0 + e) < jnp.where(d > 0, 1.0, e)).astype(phi.dtype)
        s1 = jnp.dot(phi, s)
        ll = jnp.dot(coef[0], total) + jnp.sum(jnp.maximum(d, 0.0)) + _sum_log(1.0 + e, 2.0)
        return jnp.stack([total - s1, s1]), ll
    logit = coef @ phi  # (K, N)
    m = jnp.max(logit, axis=0)
    e = jnp.exp(logit - m)
    cum = jnp.cumsum(e, axis=0)
    labels = jnp.sum(u * cum[-1] > cum[:-1], axis=0)
    onehot = (labels[None] == jnp.arange(k)[:, None]).astype(phi.dtype)
    return onehot @ phi.T, jnp.sum(m) + _sum_log(cum[-1], float(k))


def _num_param_uniforms(k: int, d: int) -> tuple[int, int]:
    n_gamma = k * (d + 1)
    n_norm = k * d * (d - 1) // 2 + k * d
    return n_gamma, n_norm + n_norm % 2


def _posterior_hyper(stats: Array, prior: MixturePrior):
    """Hyperparameters of (6.18)-(6.20) from ``stats (K, F)``.

    Returns:
        ``(nk (K,), nu (K,), scale (K, D, D), post_mean (K, D), kappa (K,))`` with
        ``Sigma_k ~ IW(nu_k, scale_k)``, ``mu_k ~ N(post_mean_k, Sigma_k / kappa_k)``,
        ``pi ~ Dir(alpha0 + nk)``.
    """
    k, d = prior.m0.shape
    nk = stats[:, 0]
    s1 = stats[:, 1: 1 + d]
    s2 = jnp.zeros((k, d, d), stats.dtype)
    for f, (i, j) in enumerate(_pairs(d)):
        s2 = s2.at[:, i, j].set(stats[:, 1 + d + f]).at[:, j, i].set(stats[:, 1 + d + f])
    ebar = s1 / jnp.maximum(nk, 1.0)[:, None]  # 0 for empty components
    scatter = s2 - nk[:, None, None] * ebar[:, :, None] * ebar[:, None, :]
    dm = prior.m0 - ebar
    shrink = nk * prior.tau / (nk + prior.tau)
    scale = prior.omega0 + shrink[:, None, None] * dm[:, :, None] * dm[:, None, :] + scatter
    kappa = prior.tau + nk
    post_mean = (prior.tau[:, None] * prior.m0 + nk[:, None] * ebar) / kappa[:, None]
    return nk, prior.nu0 + nk, scale, post_mean, kappa


def _param_pass(stats: Array, u: Array, prior: MixturePrior):
    """Draw (Sigma, mu, pi) | labels (6.18)-(6.20) from the statistics; also the next coefficients.

    Returns:
        ``(coef (K, F), params, nk (K,))``.
    """
    k, d = prior.m0.shape
    dtype = stats.dtype
    nk, nu, scale, post_mean, kappa = _posterior_hyper(stats, prior)
    shapes = jnp.concatenate([(0.5 * (nu[:, None] - jnp.arange(d, dtype=dtype))).ravel(),
                              prior.alpha0 + nk])
    n_gamma, n_norm = _num_param_uniforms(k, d)
    g = _gamma_from_uniforms(u[: _UNIFORMS_PER_GAMMA * n_gamma].reshape(-1, n_gamma), shapes)
    z = _normal(u[_UNIFORMS_PER_GAMMA * n_gamma:])
    chi2 = 2.0 * g[: k * d].reshape(k, d)
    z_mean = z[: k * d].reshape(k, d)
    z_off = z[k * d: k * d + k * d * (d - 1) // 2]
    rows = []
    pos = 0
    for i in range(d):  # Bartlett factor A, lower triangular
        row = []
        for j in range(d):
            if j < i:
                row.append(z_off[pos * k: (pos + 1) * k])
                pos += 1
            elif j == i:
                row.append(jnp.sqrt(chi2[:, i]))
            else:
                row.append(jnp.zeros((k,), dtype))
        rows.append(jnp.stack(row, -1))
    a = jnp.stack(rows, -2)  # (K, D, D)
    chol = _chol_small(scale)
    chol_inv = _tri_inv_small(chol)
    a_inv = _tri_inv_small(a)
    m = _mm(chol, jnp.swapaxes(a_inv, -1, -2))  # Sigma = M M^T ~ IW(nu, scale)   (6.18a)
    covs = _mm(m, jnp.swapaxes(m, -1, -2))
    r = _mm(jnp.swapaxes(chol_inv, -1, -2), a)  # Sigma^-1 = R R^T
    prec = _mm(r, jnp.swapaxes(r, -1, -2))
    log_det = (2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)
               - jnp.sum(jnp.log(chi2), -1))
    means = post_mean + jnp.einsum("kij,kj->ki", m, z_mean) / jnp.sqrt(kappa)[:, None]  # (6.19)
    weights = _dirichlet_from_gamma(g[k * d:])  # (6.20)
    coef = _coefficients(jnp.log(weights), means, prec, log_det)
    return coef, MixtureParams(weights, means, covs), nk


def _standardise(x: Array, background=None):
    """Per-dimension centre and scale of ``x (N, D)`` (scale 1 for a constant column).

    With an outlier ``background`` those of the rows that are not gross outliers
    (:func:`toapos.inference.em.gross_outliers`): a counter wrap at 3e5 m must not set the scale
    of metre-sized errors (any affine map gives the same posterior; this one keeps the quadratic
    features well scaled).
    """
    if background is None:
        c = jnp.mean(x, axis=0)
        s = jnp.std(x, axis=0)
    else:
        w = jnp.where(em.gross_outliers(x), 0.0, 1.0).astype(x.dtype)
        c = (w @ x) / jnp.sum(w)
        s = jnp.sqrt((w @ (x - c) ** 2) / jnp.sum(w))
    return c, jnp.where(s > 0, s, jnp.ones_like(s))


def _prior_to_z(prior: MixturePrior, c: Array, s: Array) -> MixturePrior:
    ss = s[:, None] * s[None, :]
    return prior._replace(m0=(prior.m0 - c) / s, omega0=prior.omega0 / ss)


def _params_to_z(params: MixtureParams, c: Array, s: Array) -> MixtureParams:
    ss = s[:, None] * s[None, :]
    return MixtureParams(params.weights, (params.means - c) / s, params.covariances / ss)


def _params_from_z(params: MixtureParams, c: Array, s: Array) -> MixtureParams:
    ss = s[:, None] * s[None, :]
    return MixtureParams(params.weights, c + s * params.means, params.covariances * ss)


# ----------------------------------------------------------------------------------------------
# The uniform outlier background in the chain [N-36]
# ----------------------------------------------------------------------------------------------
#
# Density w0 U(box) + (1 - w0) sum_k pi_k N(mu_k, Sigma_k) (the convention of models/noise.py).
# In the sampler the background is one more label, the last: its row of feature coefficients is
# the constant log w0 + log U(z) (z standardised, U the uniform on the standardised box), and the
# Gaussian rows carry log(1 - w0).  The prior of the NumPyro program (models/mixture.py),
# Dir(OUTLIER_CONCENTRATION = 1, alpha0) on (w0, (1 - w0) pi), leaves pi ~ Dir(alpha0)
# independent of w0 ~ Beta(1, sum alpha0), so given the labels (6.18)-(6.20) are unchanged for
# the Gaussian rows and w0 | labels ~ Beta(1 + N_0, sum alpha0 + N - N_0).  The IMH move on psi
# keeps w0 fixed (Metropolis-within-Gibbs).  A background of weight 0 stays at 0: the chain is
# then the one without a background (up to rounding).  Its uniforms come from a stream of their
# own, so the Gaussian part consumes the same uniforms with and without a background.

_OUTLIER_UNIFORMS = 2 * _UNIFORMS_PER_GAMMA


class _Outliers(NamedTuple):
    """The background in the sampler's coordinates: ``log_u`` () log U(z) inside the box,
    ``alpha_sum`` () sum alpha0 (the prior count of the Gaussian labels)."""

    log_u: Array
    alpha_sum: Array


def _outliers_z(background, s: Array, prior: MixturePrior) -> _Outliers:
    """The background's constants in the standardised coordinates z = (x - c) / s."""
    d = s.shape[0]
    width = jnp.broadcast_to(jnp.asarray(background.high - background.low, s.dtype), (d,))
    return _Outliers(-jnp.sum(jnp.log(width / s)), jnp.sum(prior.alpha0))


def _outlier_stream(stream: _Stream) -> _Stream:
    """A stream of uniforms disjoint from ``stream`` (the background's draws)."""
    if stream.seed is not None:
        return _Stream(stream.seed ^ jnp.uint64(0xD1B54A32D192ED03), None)
    return _Stream(None, jax.random.fold_in(stream.key, 0x6A09E667))


def _with_outlier_row(coef: Array, w0: Array, out: _Outliers) -> Array:
    """``(K + 1, F)``: the Gaussian rows scaled by 1 - w0, the background's constant row last."""
    row = jnp.zeros_like(coef[:1]).at[0, 0].set(jnp.log(w0) + out.log_u)
    return jnp.concatenate([coef.at[:, 0].add(jnp.log1p(-w0)), row])


def _draw_outlier_weight(u: Array, n0: Array, n: int, w0: Array, out: _Outliers) -> Array:
    """w0 | labels ~ Beta(OUTLIER_CONCENTRATION + N_0, sum alpha0 + N - N_0); 0 stays 0."""
    shapes = jnp.stack([OUTLIER_CONCENTRATION + n0, out.alpha_sum + n - n0])
    g = _gamma_from_uniforms(u.reshape(-1, 2), shapes)
    return jnp.where(w0 > 0, g[0] / (g[0] + g[1]), jnp.zeros_like(w0))


def log_outlier_prior(w0: Array, prior: MixturePrior) -> Array:
    """log Beta(w0 | OUTLIER_CONCENTRATION, sum alpha0), the outlier share's prior."""
    a, b = OUTLIER_CONCENTRATION, jnp.sum(prior.alpha0)
    return (gammaln(a + b) - gammaln(a) - gammaln(b) + (a - 1.0) * jnp.log(w0)
            + (b - 1.0) * jnp.log1p(-w0))


def _run_fused(stream: _Stream, x: Array, prior: MixturePrior, params0: MixtureParams,
               num_sweeps: int, background=None):
    """``num_sweeps`` fused sweeps from ``params0`` (data units in and out).

    ``background``: None, or a :class:`~toapos.models.noise.UniformBackground` (data units; its
    weight the start of w0) sampled along (see the comment block above).

    Returns:
        ``(draws (T, ...), counts (T, K), log_likelihood_at_entering_state (T,), w0 (T,))``
        (``w0`` None without a background).
    """
    n, d = x.shape
    k = prior.m0.shape[0]
    c, s = _standardise(x, background)
    z = (x - c) / s
    prior_z = _prior_to_z(prior, c, s)
    phi = _features(z)
    total = jnp.sum(phi, axis=1)
    n_gamma, n_norm = _num_param_uniforms(k, d)
    n_u = n + _UNIFORMS_PER_GAMMA * n_gamma + n_norm
    coef0 = _coefficients_from_params(_params_to_z(params0, c, s))

    log_jac = n * jnp.sum(jnp.log(s))  # p(x | psi) = p(z | psi') / prod s
    if background is None:
        def sweep(coef, t):
            u = _stream_uniforms(stream, t, n_u, x.dtype)
            stats, ll = _label_pass(coef, phi, total, u[:n])
            coef_next, params, nk = _param_pass(stats, u[n:], prior_z)
            return coef_next, (params, nk, ll)

        _, (draws, counts, ll) = lax.scan(sweep, coef0, jnp.arange(num_sweeps))
        return _params_from_z(draws, c, s), counts, ll - log_jac, None

    out = _outliers_z(background, s, prior)
    stream_bg = _outlier_stream(stream)

    def sweep_bg(state, t):
        coef, w0 = state
        u = _stream_uniforms(stream, t, n_u, x.dtype)
        stats, ll = _label_pass(_with_outlier_row(coef, w0, out), phi, total, u[:n])
        coef_next, params, nk = _param_pass(stats[:k], u[n:], prior_z)
        w0_next = _draw_outlier_weight(_stream_uniforms(stream_bg, t, _OUTLIER_UNIFORMS, x.dtype),
                                       stats[k, 0], n, w0, out)
        return (coef_next, w0_next), (params, nk, ll, w0_next)

    w0_start = jnp.asarray(background.weight, x.dtype)
    _, (draws, counts, ll, w0) = lax.scan(sweep_bg, (coef0, w0_start), jnp.arange(num_sweeps))
    return _params_from_z(draws, c, s), counts, ll - log_jac, w0


# ----------------------------------------------------------------------------------------------
# Metropolis-within-Gibbs: an independence move on psi with the labels summed out [N-37]
# ----------------------------------------------------------------------------------------------
#
# When components overlap, Algorithm 6 moves slowly: the labels given psi and psi given the labels
# pin each other down, and the chain crawls along the weakly identified direction (two components
# trading mass) with a step set by the fraction of missing information.  Each iteration below
# first proposes a whole new psi from a fixed multivariate-t proposal q, fitted to label-aligned
# warm-up draws in an unconstrained parametrisation u(psi), and accepts it with the
# Metropolis-Hastings probability for the labels-marginalised posterior p(psi | e) (6.4) x (6.15);
# then it runs the Gibbs sweep (6.17)-(6.20) from the accepted state.  Both moves leave p(psi | e)
# invariant (the sweep's labels are auxiliary: s | psi, then psi | s), so their composition does.
# The log-likelihoods of the current and the proposed psi come from one pass over the quadratic
# features (2K rows), and the labels of the sweep reuse the accepted half of it.
#
# u(psi) = [log pi_k - log pi_K (k < K), mu (K D), per component the log-diagonal and the strict
# lower triangle of chol Sigma_k]; the density of u is p(psi | e) |d psi / d u| with
# log|d psi / d u| = sum_k log pi_k + sum_k [D log 2 + sum_i (D - i + 2) log L_ii] (i = 1..D;
# the additive-logistic Jacobian and that of Sigma = L L^T with L_ii = exp(l_i)).
#
# The default kernel "joint" [N-51]: with an outlier background, w0 itself is one more (last)
# coordinate of u, moved with psi (target p(psi, w0 | e): the background row in the likelihood,
# log Beta(w0 | 1, sum alpha0), zero outside (0, 1)); and q is symmetrised over the K!
# relabellings sigma, q_sym(u) = (1/K!) sum_sigma q(sigma u) (sigma(u) = A_sigma u, |det| = 1):
# a chain whose labels have switched then has the same weight p/q_sym as before the switch,
# instead of a huge one that rejects every proposal until a sweep switches the labels back.


class Proposal(NamedTuple):
    """Mixture of multivariate t's: the independence proposal in the unconstrained coordinates u.

    Attributes:
        log_weights: ``(J,)`` log mixing weights.
        loc: ``(J, P)`` locations.
        chol: ``(J, P, P)`` lower Cholesky factors of the scale matrices.
        df: ``()`` degrees of freedom (shared).
    """

    log_weights: Array
    loc: Array
    chol: Array
    df: Array


def num_unconstrained(num_components: int, dim: int) -> int:
    """P = (K - 1) + K D + K D (D + 1) / 2, the dimension of u(psi)."""
    k, d = num_components, dim
    return (k - 1) + k * d + k * d * (d + 1) // 2


def to_unconstrained(params: MixtureParams) -> Array:
    """Map one mixture ``(K,), (K, D), (K, D, D)`` to ``u (P,)`` (module comment above)."""
    k, d = params.means.shape
    log_w = jnp.log(params.weights)
    chol = _chol_small(params.covariances)
    rows, cols = jnp.tril_indices(d, -1)
    return jnp.concatenate([log_w[:-1] - log_w[-1], params.means.reshape(-1),
                            jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)).reshape(-1),
                            chol[:, rows, cols].reshape(-1)])


def from_unconstrained(u: Array, num_components: int, dim: int):
    """Inverse of :func:`to_unconstrained`.

    Returns:
        ``(params, chol (K, D, D), log_jacobian ())`` with ``log |d psi / d u|`` (see above).
    """
    k, d = num_components, dim
    a = jnp.concatenate([u[: k - 1], jnp.zeros((1,), u.dtype)])
    log_w = a - logsumexp(a)
    pos = k - 1
    means = u[pos: pos + k * d].reshape(k, d)
    pos += k * d
    log_diag = u[pos: pos + k * d].reshape(k, d)
    pos += k * d
    off = u[pos:].reshape(k, d * (d - 1) // 2)
    rows, cols = jnp.tril_indices(d, -1)
    chol = jnp.zeros((k, d, d), u.dtype).at[:, rows, cols].set(off)
    chol = chol + jax.vmap(jnp.diag)(jnp.exp(log_diag))
    covs = _mm(chol, jnp.swapaxes(chol, -1, -2))
    power = jnp.arange(d + 1, 1, -1, dtype=u.dtype)  # D - i + 2 for i = 1..D
    log_jac = jnp.sum(log_w) + k * d * math.log(2.0) + jnp.sum(log_diag * power)
    return MixtureParams(jnp.exp(log_w), means, covs), chol, log_jac


def _proposal_log_prob(q: Proposal, u: Array) -> Array:
    """log q(u) of the t mixture up to a constant shared by all u (it cancels in the MH ratio)."""
    p = u.shape[-1]
    z = jax.vmap(lambda l, m: solve_triangular(l, u - m, lower=True))(q.chol, q.loc)  # (J, P)
    log_det = jnp.sum(jnp.log(jnp.diagonal(q.chol, axis1=-2, axis2=-1)), -1)
    return logsumexp(q.log_weights - log_det
                     - 0.5 * (q.df + p) * jnp.log1p(jnp.sum(z * z, -1) / q.df))


def _permutations(k: int):
    from toapos.inference.relabel import permutations

    return permutations(k)


def permute_unconstrained(u: Array, perm: Array, num_components: int, dim: int) -> Array:
    """u(psi) of the relabelled mixture (new component k = old ``perm[k]``); a trailing
    coordinate beyond P (w0) is kept.  The map is linear with |det| = 1."""
    k, d = num_components, dim
    a = jnp.concatenate([u[: k - 1], jnp.zeros((1,), u.dtype)])[perm]
    parts = [a[:-1] - a[-1]]
    pos = k - 1
    for width in (d, d, d * (d - 1) // 2):
        parts.append(u[pos: pos + k * width].reshape(k, width)[perm].reshape(-1))
        pos += k * width
    return jnp.concatenate(parts + [u[pos:]])


def _permutation_maps(num_components: int, dim: int, p_dim: int) -> np.ndarray:
    """``(K!, p_dim, p_dim)`` matrices A_sigma with sigma(u) = A_sigma u
    (:func:`permute_unconstrained` as a matrix, built in NumPy: a static constant)."""
    k, d = num_components, dim
    out = []
    for pm in _permutations(k):
        a = np.zeros((p_dim, p_dim))
        # alr: a'_i = a_pm[i] - a_pm[K-1], with a_{K-1} = 0 not a coordinate
        for i in range(k - 1):
            if pm[i] < k - 1:
                a[i, pm[i]] += 1.0
            if pm[k - 1] < k - 1:
                a[i, pm[k - 1]] -= 1.0
        pos = k - 1
        for width in (d, d, d * (d - 1) // 2):
            for i in range(k):
                for w in range(width):
                    a[pos + i * width + w, pos + pm[i] * width + w] = 1.0
            pos += k * width
        for r in range(pos, p_dim):
            a[r, r] = 1.0
        out.append(a)
    return np.stack(out)


def _proposal_log_prob_sym(q: Proposal, q_inv: Array, maps: Array, u: Array) -> Array:
    """log of the label-symmetrised proposal (1/K!) sum_sigma q(sigma u), up to a constant
    [N-51]: a state's weight p/q no longer depends on its labelling (with the identity alone
    in ``maps``, log q(u) itself).

    Args:
        q: the proposal; q_inv: ``(J, P, P)`` inverses of its Cholesky factors.
        maps: ``(K!, P, P)`` from :func:`_permutation_maps`; u: ``(P,)``.
    """
    p = u.shape[-1]
    su = maps @ u  # (K!, P)
    z = jnp.einsum("jab,sjb->sja", q_inv, su[:, None, :] - q.loc[None])  # (K!, J, P)
    log_det = jnp.sum(jnp.log(jnp.diagonal(q.chol, axis1=-2, axis2=-1)), -1)
    lq = q.log_weights - log_det - 0.5 * (q.df + p) * jnp.log1p(jnp.sum(z * z, -1) / q.df)
    return logsumexp(lq)


def _proposal_draw(q: Proposal, u: Array, p_dim: int) -> Array:
    """One draw of q from ``p_dim + p_dim % 2 + 17 + 1`` uniforms (normals, chi2, component)."""
    n_norm = p_dim + p_dim % 2
    g = _gamma_from_uniforms(u[n_norm: n_norm + _UNIFORMS_PER_GAMMA].reshape(-1, 1),
                             0.5 * q.df[None])[0]
    eps = _normal(u[:n_norm])[:p_dim]
    cdf = jnp.cumsum(jnp.exp(q.log_weights - logsumexp(q.log_weights)))
    j = jnp.minimum(jnp.sum(u[-1] > cdf), cdf.shape[0] - 1)
    return q.loc[j] + (q.chol[j] @ eps) * jnp.sqrt(q.df / (2.0 * g))


def fit_proposal(key: Array, draws: MixtureParams, x: Array, *, num_components: int = 3,
                 df: float = 7.0, inflation: float = 1.2, background=None,
                 outlier_weight: Array | None = None) -> Proposal:
    """Fit the independence proposal to label-aligned draws (leading axis ``M``, data units).

    The draws are mapped to u(psi) in the sampler's standardised coordinates and whitened by
    their mean and covariance; a ``num_components``-component Gaussian mixture is fitted there by
    EM (:func:`toapos.inference.em.fit_em`, 2 restarts, covariance floor 1e-3 of the whitened
    unit variance); each component becomes a t with ``df`` degrees of freedom and its scale
    inflated by ``inflation^2`` (tails wider than the target's keep the independence sampler's
    weights bounded).

    Args:
        key: PRNG key of the EM starts.
        draws: aligned draws, weights ``(M, K)``, means ``(M, K, D)``, covariances ``(M, K, D, D)``.
        x: ``(N, D)`` the data (its standardisation).
        num_components: J.
        df: degrees of freedom of the t's.
        inflation: scale factor of the proposal's standard deviations.
        background: the chain's outlier background or None (its standardisation).
        outlier_weight: ``(M,)`` draws of w0 in (0, 1) to propose along (their logit is one
            more coordinate of u, last) [N-51], or None (w0 not moved).
    """
    c, s = _standardise(em._as_2d(x), background)
    u = jax.vmap(lambda p: to_unconstrained(_params_to_z(p, c, s)))(draws)
    if outlier_weight is not None:
        u = jnp.concatenate([u, outlier_weight.astype(u.dtype)[:, None]], axis=1)
    p = u.shape[1]
    mean = jnp.mean(u, axis=0)
    cov = jnp.cov(u, rowvar=False).reshape(p, p)
    cov = cov + 1e-9 * jnp.trace(cov) / p * jnp.eye(p, dtype=u.dtype)
    root = jnp.linalg.cholesky(cov)
    if num_components == 1:  # EM's one-component fit in closed form (nothing to compile)
        m = u.shape[0]
        chol = jnp.sqrt((m - 1.0) / m + 1e-3) * inflation * root
        return Proposal(jnp.zeros((1,), u.dtype), mean[None], chol[None],
                        jnp.asarray(df, u.dtype))
    w = solve_triangular(root, (u - mean).T, lower=True).T
    best, _ = em.fit_em(key, w, num_components, num_restarts=2, init="kmeans++",
                        reg_covar=1e-3)
    chol = jnp.linalg.cholesky(best.params.covariances) * inflation
    return Proposal(jnp.log(best.params.weights), mean + best.params.means @ root.T,
                    jnp.einsum("ij,kjl->kil", root, chol), jnp.asarray(df, u.dtype))


def _pad_proposal(q: Proposal, num_components: int) -> Proposal:
    """``q`` with components of weight 0 appended up to ``num_components`` (the same density
    and draws; one compiled MH program serves the stages' single t and the final mixture)."""
    extra = num_components - q.loc.shape[0]
    if extra <= 0:
        return q
    return Proposal(jnp.concatenate([q.log_weights, jnp.full((extra,), -jnp.inf,
                                                              q.log_weights.dtype)]),
                    jnp.concatenate([q.loc, jnp.repeat(q.loc[:1], extra, 0)]),
                    jnp.concatenate([q.chol, jnp.repeat(q.chol[:1], extra, 0)]), q.df)


def _log_lik_rows(logit: Array):
    """Per row group of K: ``(max (N,), exp(logit - max) (K, N), log p (scalar))``."""
    k = logit.shape[0]
    m = jnp.max(logit, axis=0)
    e = jnp.exp(logit - m)
    cum = jnp.cumsum(e, axis=0)
    return m, cum, jnp.sum(m) + _sum_log(cum[-1], float(k))


def _target_terms(prior: MixturePrior, proposal: Proposal, params: MixtureParams, chol: Array,
                  log_jac: Array, u: Array):
    """Feature coefficients of psi(u) and ``log p(psi) + log|d psi / d u| - log q(u)``.

    With the log-likelihood ``W . phi`` summed over the data (:func:`_log_lik_rows`) this is the
    log of the independence sampler's weight p(u | e) / q(u), up to a constant.
    """
    inv = _tri_inv_small(chol)
    coef = _coefficients(jnp.log(params.weights), params.means,
                         _mm(jnp.swapaxes(inv, -1, -2), inv),
                         2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1))
    return coef, log_prior(params, prior) + log_jac - _proposal_log_prob(proposal, u)


def _run_mwg(stream: _Stream, x: Array, prior: MixturePrior, params0: MixtureParams,
             proposal: Proposal, num_sweeps: int, num_moves: int = 1, background=None,
             move_w0: bool = False, rw_chol: Array | None = None, num_rw: int = 0,
             symmetric: bool = False, sweep: bool = True, first_sweep: Array | int = 0,
             moves_on: Array | bool = True):
    """``num_sweeps`` iterations of [``num_moves`` independence MH moves, ``num_rw`` random-walk
    MH moves, Gibbs sweep], the MH moves on psi (and w0 when ``move_w0``) with the labels summed
    out [N-37, N-51].

    ``background``: None or a :class:`~toapos.models.noise.UniformBackground` (data units, its
    weight the start of w0): w0 is drawn after the sweep's labels; in the MH moves it is fixed
    (``move_w0=False``, the kernel "imh") or moved with psi (``move_w0=True``: u has one more
    coordinate, logit w0, and the target the factor Beta(w0 | 1, sum alpha0) w0 (1 - w0)).
    ``rw_chol``: ``(P, P)`` Cholesky factor of the random-walk step's covariance in u (used
    when ``num_rw > 0``).  ``symmetric``: the independence proposal is q symmetrised over the
    K! labellings (a draw of q, relabelled by a uniform random permutation) [N-51].
    ``sweep=False`` leaves the Gibbs sweep out (the MH moves alone, for the tests: they must
    leave p(psi, w0 | e) invariant by themselves); the draws are then the post-move states.
    ``first_sweep``: number of the first iteration in the stream (dynamic): a run of T sweeps
    from ``first_sweep = 0`` continued by one of T' sweeps from ``first_sweep = T`` (started
    from the last state) is the run of T + T' sweeps, so one compiled block length serves any
    multiple of it.  ``moves_on``: False (or a traced False) skips the MH moves: the sweeps of
    Algorithm 6 alone (the warm-up's first phase in the same compiled program).

    Returns:
        ``(draws (T, ...), counts (T, K), log_likelihood_at_entering_state (T,), accepted (T, 2),
        w0 (T,) or None)``, draws in data units; the log-likelihood is that of the state after
        the MH moves, ``accepted`` the shares of accepted independence and random-walk moves.
    """
    n, d = x.shape
    k = prior.m0.shape[0]
    p_psi = num_unconstrained(k, d)
    move_w0 = bool(move_w0) and background is not None
    p_dim = p_psi + int(move_w0)
    c, s = _standardise(x, background)
    z = (x - c) / s
    prior_z = _prior_to_z(prior, c, s)
    phi = _features(z)
    n_gamma, n_norm = _num_param_uniforms(k, d)
    n_gibbs = _UNIFORMS_PER_GAMMA * n_gamma + n_norm
    n_norm_mh = p_dim + p_dim % 2
    n_mh = n_norm_mh + _UNIFORMS_PER_GAMMA + 3
    perms = jnp.asarray(_permutations(k))
    # sigma(u) = A_sigma u for every relabelling (only the identity without symmetrisation)
    maps = jnp.asarray(_permutation_maps(k, d, p_dim) if symmetric else np.eye(p_dim)[None],
                       x.dtype)
    eye = jnp.eye(p_dim, dtype=x.dtype)
    q_inv = jax.vmap(lambda lo: solve_triangular(lo, eye, lower=True))(proposal.chol)
    n_rw = n_norm_mh + 1
    n_u = n + n_gibbs + num_moves * n_mh + num_rw * n_rw
    params0_z = _params_to_z(params0, c, s)
    out = None if background is None else _outliers_z(background, s, prior)
    stream_bg = _outlier_stream(stream)
    rows = k if background is None else k + 1

    def step(state, t):
        params, w0 = state
        u = _stream_uniforms(stream, t, n_u, x.dtype)
        u_lab, u_gibbs = u[:n], u[n: n + n_gibbs]

        def terms(xu, w0_fixed):
            """``(cum, ll, log target - ll, log q)`` at u = ``xu`` (w0 from u or fixed)."""
            p, chol, log_jac = from_unconstrained(xu[:p_psi], k, d)
            inv = _tri_inv_small(chol)
            coef = _coefficients(jnp.log(p.weights), p.means, _mm(jnp.swapaxes(inv, -1, -2), inv),
                                 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1))
            rest = log_prior(p, prior_z) + log_jac
            lq = _proposal_log_prob_sym(proposal, q_inv, maps, xu)
            w = w0_fixed
            if move_w0:  # w0 itself is the last coordinate; outside (0, 1) the target is 0
                w = xu[p_psi]
                inside = (w > 0.0) & (w < 1.0)
                w = jnp.where(inside, w, 0.5)
                rest = rest + log_outlier_prior(w, prior)
            if out is not None:
                coef = _with_outlier_row(coef, w, out)
            _, cum, ll = _log_lik_rows(coef @ phi)
            if move_w0:
                ll = jnp.where(inside, ll, -jnp.inf)
            return cum, ll, rest, lq, w

        xu = to_unconstrained(params)
        if move_w0:
            xu = jnp.concatenate([xu, w0[None]])
        cum, ll, lp, lq, w0 = terms(xu, w0)
        zero = jnp.zeros((), x.dtype)

        def moves(state):
            """The MH moves from ``(cum, xu, ll, lp, lq, w0)``; also the numbers accepted."""
            cum, xu, ll, lp, lq, w0 = state
            accepted = zero
            pos = n + n_gibbs
            for _ in range(num_moves):  # independence moves: weight p / q
                u_mh = u[pos: pos + n_mh]
                pos += n_mh
                y = _proposal_draw(proposal, u_mh[:-2], p_dim)
                if symmetric:
                    pick = jnp.minimum((u_mh[-2] * perms.shape[0]).astype(jnp.int32),
                                       perms.shape[0] - 1)
                    y = permute_unconstrained(y, perms[pick], k, d)
                cum_y, ll_y, lp_y, lq_y, w0_y = terms(y, w0)
                acc = jnp.log(u_mh[-1]) < ll_y + lp_y - lq_y - (ll + lp - lq)
                cum = jnp.where(acc, cum_y, cum)
                xu = jnp.where(acc, y, xu)
                ll, lp, lq, w0 = (jnp.where(acc, a, b) for a, b in
                                  ((ll_y, ll), (lp_y, lp), (lq_y, lq), (w0_y, w0)))
                accepted = accepted + acc
            accepted_rw = zero
            for _ in range(num_rw):  # random-walk moves: symmetric, ratio of targets
                u_rw = u[pos: pos + n_rw]
                pos += n_rw
                y = xu + rw_chol @ _normal(u_rw[:-1])[:p_dim]
                cum_y, ll_y, lp_y, lq_y, w0_y = terms(y, w0)
                acc = jnp.log(u_rw[-1]) < ll_y + lp_y - (ll + lp)
                cum = jnp.where(acc, cum_y, cum)
                xu = jnp.where(acc, y, xu)
                ll, lp, lq, w0 = (jnp.where(acc, a, b) for a, b in
                                  ((ll_y, ll), (lp_y, lp), (lq_y, lq), (w0_y, w0)))
                accepted_rw = accepted_rw + acc
            return cum, xu, ll, w0, accepted, accepted_rw

        def no_moves(state):
            cum, xu, ll, _, _, w0 = state
            return cum, xu, ll, w0, zero, zero

        state = (cum, xu, ll, lp, lq, w0)
        if isinstance(moves_on, bool):
            cum, xu, ll, w0, accepted, accepted_rw = (moves if moves_on else no_moves)(state)
        else:  # Algorithm 6 alone when off (a real branch: the predicate is shared by the chains)
            cum, xu, ll, w0, accepted, accepted_rw = lax.cond(moves_on, moves, no_moves, state)
        if not sweep:
            params_next = from_unconstrained(xu[:p_psi], k, d)[0]
            share = jnp.stack([accepted / max(num_moves, 1), accepted_rw / max(num_rw, 1)])
            return (params_next, w0), (params_next, jnp.zeros((k,), x.dtype), ll, share, w0)
        labels = jnp.sum(u_lab * cum[-1] > cum[:-1], axis=0)  # (6.17) at the accepted psi
        onehot = (labels[None] == jnp.arange(rows)[:, None]).astype(phi.dtype)
        stats = onehot @ phi.T
        _, params_next, nk = _param_pass(stats[:k], u_gibbs, prior_z)
        if out is not None:
            w0 = _draw_outlier_weight(_stream_uniforms(stream_bg, t, _OUTLIER_UNIFORMS, x.dtype),
                                      stats[k, 0], n, w0, out)
        share = jnp.stack([accepted / max(num_moves, 1), accepted_rw / max(num_rw, 1)])
        return (params_next, w0), (params_next, nk, ll, share, w0)

    w0_start = jnp.zeros((), x.dtype) if background is None else \
        jnp.asarray(background.weight, x.dtype)
    sweeps = jnp.arange(num_sweeps) + jnp.asarray(first_sweep, jnp.int32)
    _, (draws, counts, ll, acc, w0) = lax.scan(step, (params0_z, w0_start), sweeps)
    log_jac = n * jnp.sum(jnp.log(s))
    return (_params_from_z(draws, c, s), counts, ll - log_jac, acc,
            None if background is None else w0)


def run_chain(key: Array, x: Array, prior: MixturePrior, *, num_warmup: int, num_samples: int,
              init: MixtureParams | None = None, background=None):
    """Run one chain of ``num_warmup + num_samples`` sweeps (``lax.scan``); keep the last ones.

    Args:
        key: PRNG key.
        x: ``(N,)`` or ``(N, D)`` data.
        prior: hyperparameters (6.12)-(6.14).
        num_warmup: burn-in sweeps discarded (static).
        num_samples: kept sweeps (static).
        init: start; default a draw from the prior (Algorithm 6).
        background: optional :class:`~toapos.models.noise.UniformBackground` (data units; its
            weight starts w0, 0 keeps it at 0) [N-36].

    Returns:
        ``(params (num_samples, ...), log_joint (num_warmup + num_samples,), counts)``, and with
        a background a fourth entry, the kept ``w0 (num_samples,)``; the log joint then includes
        the background and log Beta(w0 | 1, sum alpha0).
    """
    x = em._as_2d(x)
    k_init, k_run = jax.random.split(key)
    params0 = sample_prior(k_init, prior) if init is None else init
    draws, counts, ll, w0 = _run_fused(_make_stream(k_run), x, prior, params0,
                                       num_warmup + num_samples, background)
    # log joint of the state entering each sweep (psi_0 = the start), vectorised after the loop
    entering = jax.tree.map(lambda a0, d: jnp.concatenate([a0[None], d[:-1]]), params0, draws)
    log_joint = ll + jax.vmap(lambda p: log_prior(p, prior))(entering)
    kept = jax.tree.map(lambda a: a[num_warmup:], draws)
    if background is None:
        return kept, log_joint, counts[num_warmup:]
    w0_in = jnp.concatenate([jnp.asarray(background.weight, x.dtype)[None], w0[:-1]])
    log_joint = log_joint + jnp.where(w0_in > 0, log_outlier_prior(w0_in, prior), 0.0)
    return kept, log_joint, counts[num_warmup:], w0[num_warmup:]


def fit_gibbs(key: Array, x: Array, prior: MixturePrior, *, num_chains: int = 4,
              num_warmup: int = 200, num_samples: int = 1000, init: str = "prior",
              background=None) -> GibbsSamples:
    """Run ``num_chains`` chains in parallel (``vmap``); raw (not yet relabelled) draws.

    Args:
        key: PRNG key.
        x: ``(N,)`` or ``(N, D)`` data.
        prior: hyperparameters.
        num_chains, num_warmup, num_samples: static sizes.
        init: ``"prior"`` (a prior draw per chain, Algorithm 6) or ``"kmeans++"`` (an independent
            k-means++ start per chain, :func:`toapos.inference.em.init_kmeans_plus_plus`; shortens
            the burn-in, since with the vague default prior an empty component drawn from the
            prior can take tens of sweeps to find the data; with a background it ignores gross
            outliers, :func:`toapos.inference.em.init_weights`).
        background: optional :class:`~toapos.models.noise.UniformBackground` (data units; its
            weight starts w0 in every chain) [N-36]; ``outlier_weight`` of the result.
    """
    x = em._as_2d(x)
    keys = jax.random.split(key, num_chains)
    k = prior.m0.shape[0]
    if init not in ("prior", "kmeans++"):
        raise ValueError(f"gibbs init must be 'prior' or 'kmeans++', got {init!r}")

    def chain(kc):
        k_i, k_r = jax.random.split(kc)
        start = None if init == "prior" else em.init_kmeans_plus_plus(
            k_i, x, k, em.init_weights(x, None, background))
        return run_chain(k_r, x, prior, num_warmup=num_warmup, num_samples=num_samples,
                         init=start, background=background)

    out = jax.vmap(chain)(keys)
    return GibbsSamples(*out) if background is not None else GibbsSamples(*out, None)


def point_estimate(samples: MixtureParams, scale: Array, how: str = "mean",
                   reference: MixtureParams | None = None):
    """Reduce ``(num_chains, num_samples, ...)`` draws to one estimate after label alignment.

    ``how="mean"``: posterior mean of the label-aligned draws [A-16]; ``"last"``: the final draw
    of the first chain.  The alignment reference is the last draw of chain 0 (or ``reference``);
    the alignment is that of :func:`toapos.inference.relabel.relabel_chains`.

    Returns:
        ``(estimate, aligned_samples)``.
    """
    from toapos.inference.relabel import relabel_chains

    if how not in ("mean", "last"):
        raise ValueError(f"point_estimate must be 'mean' or 'last', got {how!r}")
    aligned, _ = relabel_chains(samples, scale, reference)
    if how == "mean":
        est = jax.tree.map(lambda a: jnp.mean(a, axis=(0, 1)), aligned)
    else:
        est = jax.tree.map(lambda a: a[0, -1], aligned)
    return est, aligned


_fit_gibbs_jit = jax.jit(
    fit_gibbs, static_argnames=("num_chains", "num_warmup", "num_samples", "init")
)


KERNELS = ("joint", "imh", "alg6")
DEFAULT_KERNEL = "joint"
# settings of fit_gibbs_imh per kernel: "imh" as measured in docs/benchmarks-log.md before
# N-51 (one adaptation stage, J = 3, w0 fixed in the moves), "joint" the default [N-37, N-51]
_MH_KERNELS = {
    "imh": {"num_moves": 1, "move_w0": False, "num_rw": 0, "symmetric": False,
            "warmup_stages": 1, "proposal_components": 3, "draws_per_parameter": 50},
    "joint": {"num_moves": 1, "move_w0": True, "num_rw": 0, "symmetric": True,
              "warmup_stages": 4, "proposal_components": 10, "draws_per_parameter": 20,
              "thin": 8},
}
DEFAULT_NUM_CHAINS = 8
DEFAULT_NUM_WARMUP = 500
DEFAULT_NUM_SAMPLES = 1000
# the default kernel's sizes [N-66]: twice the chains (a proposal fitted to twice the draws),
# half the kept draws per chain (the same 8000 in all), each the last of 8 iterations
JOINT_NUM_CHAINS = 16
JOINT_NUM_SAMPLES = 500


def default_sizes(kernel: str | None = None) -> tuple[int, int]:
    """``(num_chains, num_samples)`` a Gibbs fit of ``kernel`` (default: the default kernel)
    uses when they are not given: 16 x 500 kept draws (thinned by 8) for ``"joint"``
    [N-66], 8 x 1000 for ``"imh"`` and ``"alg6"``."""
    kernel = DEFAULT_KERNEL if kernel is None else kernel
    if kernel == "joint":
        return JOINT_NUM_CHAINS, JOINT_NUM_SAMPLES
    return DEFAULT_NUM_CHAINS, DEFAULT_NUM_SAMPLES


PROPOSAL_COMPONENTS = 3
PROPOSAL_DRAWS_PER_PARAMETER = 50
MAX_SYMMETRISED = 24  # K! up to which the proposal is label-symmetrised (K <= 4)


def _relabel(draws: MixtureParams, scale: Array, reference: MixtureParams | None = None):
    """:func:`toapos.inference.relabel.relabel_chains`, compiled when K <= 6 (pure JAX there)."""
    from toapos.inference.relabel import MAX_ENUMERATE, relabel_chains

    if draws.weights.shape[-1] <= MAX_ENUMERATE:
        return _relabel_jit(draws, scale, reference)
    return relabel_chains(draws, scale, reference)


def _relabel_impl(draws, scale, reference):
    from toapos.inference.relabel import relabel_chains

    return relabel_chains(draws, scale, reference)


_relabel_jit = jax.jit(_relabel_impl)

# the host fit's set-up and summaries as compiled programs (eagerly, each primitive would
# compile on its own for every new data shape: ~170 small programs per fit)
_log_outlier_prior_jit = jax.jit(log_outlier_prior)


@jax.jit
def _log_prior_draws(draws: MixtureParams, prior: MixturePrior) -> Array:
    """``(C, S)`` log prior (6.12)-(6.15) of every draw."""
    return jax.vmap(jax.vmap(lambda p: log_prior(p, prior)))(draws)


@jax.jit
def _flatten_chains(draws: MixtureParams) -> MixtureParams:
    return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), draws)


_fit_proposal_jit = jax.jit(fit_proposal, static_argnames=("num_components",))


def _mwg_chains_impl(keys, x, prior, starts, proposal, background, w0_starts, rw_chol=None,
                     first_sweep=0, moves_on=True, *, num_sweeps, num_moves, move_w0=False,
                     num_rw=0, symmetric=False, sweep=True):
    """:func:`_run_mwg` for every chain (``vmap``); ``rw_chol``: ``(C, P, P)`` per chain;
    ``first_sweep``, ``moves_on`` (traced, shared by the chains): see :func:`_run_mwg`."""
    def one(kc, p0, w0, rw):
        bg = None if background is None else background._replace(weight=w0)
        return _run_mwg(_make_stream(kc), x, prior, p0, proposal, num_sweeps, num_moves, bg,
                        move_w0=move_w0, rw_chol=rw, num_rw=num_rw, symmetric=symmetric,
                        sweep=sweep, first_sweep=first_sweep, moves_on=moves_on)

    if rw_chol is None:
        rw_chol = jnp.zeros((keys.shape[0], 1, 1), x.dtype)
    return jax.vmap(one)(keys, starts, w0_starts, rw_chol)


_mwg_chains = jax.jit(_mwg_chains_impl,
                      static_argnames=("num_sweeps", "num_moves", "move_w0", "num_rw",
                                       "symmetric", "sweep"))

RW_TARGET_ACCEPTANCE = 0.234


def _rw_chol_impl(draws: MixtureParams, x: Array, background, w0, factor: Array) -> Array:
    """``(C, P, P)`` Cholesky factors of the random-walk steps, one per chain: ``factor_c``^2 x
    (2.38^2 / P) x the covariance of u over chain c's label-aligned draws ``(C, S, ...)`` (data
    units), w0 appended as the last coordinate when ``w0 (C, S)`` is given [N-51]."""
    c, s = _standardise(em._as_2d(x), background)
    u = jax.vmap(jax.vmap(lambda p: to_unconstrained(_params_to_z(p, c, s))))(draws)
    if w0 is not None:
        u = jnp.concatenate([u, w0.astype(u.dtype)[..., None]], axis=-1)
    p = u.shape[-1]

    def one(uc, f):
        cov = jnp.cov(uc, rowvar=False).reshape(p, p)
        cov = cov + 1e-9 * jnp.trace(cov) / p * jnp.eye(p, dtype=u.dtype)
        return jnp.linalg.cholesky(cov) * (f * 2.38 / math.sqrt(p))

    return jax.vmap(one)(u, factor)


_rw_chol_jit = jax.jit(_rw_chol_impl)


def _warmup_schedule(num_warmup: int, warmup_stages: int) -> tuple[int, int, int]:
    """``(w1, stages, length)``: Algorithm-6 sweeps, adaptation stages and their length, with
    ``w1 + stages * length = num_warmup`` (w1 at least 10; fewer stages when they would be
    shorter than 10 iterations)."""
    w1 = max(num_warmup // 5, 10)
    w2 = max(num_warmup - w1, 0)
    stages = warmup_stages if w2 >= 10 * warmup_stages else (1 if w2 > 0 else 0)
    length = w2 // stages if stages else 0
    w1 = num_warmup - stages * length if num_warmup > w1 else w1
    return w1, stages, length


MAX_BLOCKS = 64  # most calls of the one compiled block of MH-within-Gibbs iterations per run


def _block_length(w1: int, stages: int, length: int, num_samples: int) -> int:
    """Sweeps per call of the one compiled MH-within-Gibbs program that runs the Algorithm-6
    sweeps, the stages and the sampling (the gcd of their lengths), or 0 when that takes more
    than ``MAX_BLOCKS`` calls (then each phase compiles its own program)."""
    phases = [w1, num_samples] + ([length] if stages else [])
    block = math.gcd(*phases)
    return block if (w1 + stages * length + num_samples) // block <= MAX_BLOCKS else 0


def _starts_impl(key, x, prior, background, *, num_chains, init):
    """Per chain a start (k-means++ or a prior draw, as :func:`fit_gibbs`) and a stream key."""
    k = prior.m0.shape[0]

    def one(kc):
        k_i, k_r = jax.random.split(kc)
        start = sample_prior(k_i, prior) if init == "prior" else em.init_kmeans_plus_plus(
            k_i, x, k, em.init_weights(x, None, background))
        return start, k_r

    return jax.vmap(one)(jax.random.split(key, num_chains))


_starts_jit = jax.jit(_starts_impl, static_argnames=("num_chains", "init"))


def _idle_proposal(num_components: int, p_dim: int, dtype) -> Proposal:
    """A standard t of ``num_components`` (padded) components: the shape of the moves' proposal
    while they are off (Algorithm 6 alone)."""
    return _pad_proposal(Proposal(jnp.zeros((1,), dtype), jnp.zeros((1, p_dim), dtype),
                                  jnp.eye(p_dim, dtype=dtype)[None], jnp.asarray(7.0, dtype)),
                         num_components)


def _even_draws(draws, size: int):
    """``size`` draws per chain of ``(C, S, ...)`` arrays, taken evenly with the last one kept:
    draw ``ceil((i + 1) S / size) - 1`` for i < size (each repeated ``size / S`` times when
    S < size).  On the host: gathers compiled per S would cost more than they save."""
    if draws is None:
        return None
    s = jax.tree.leaves(draws)[0].shape[1]
    if s == size:
        return draws
    idx = -(-(np.arange(1, size + 1) * s) // size) - 1
    return jax.tree.map(lambda a: np.asarray(a)[:, idx], draws)


def _concat_draws(parts: list):
    """Join ``(C, S_i, ...)`` draws (or None) along the draw axis, on the host."""
    if parts[0] is None:
        return None
    return jax.tree.map(lambda *a: np.concatenate([np.asarray(b) for b in a], axis=1), *parts)


def _refit_impl(key, aligned, x, background, w0, factor, *, num_components, pad_to, with_rw):
    """The moves' settings from label-aligned draws ``(C, S, ...)`` (``w0 (C, S)`` when moved):
    ``(proposal, rw_chol, start)``: the t mixture (J = ``num_components``, padded to
    ``pad_to`` components, :func:`_pad_proposal`), the random-walk factors (None without
    ``with_rw``) and the chains' last draws as starts."""
    flat = _flatten_chains(aligned)
    proposal = fit_proposal(key, flat, x, num_components=num_components, background=background,
                            outlier_weight=None if w0 is None else jnp.reshape(w0, (-1,)))
    rw = _rw_chol_impl(aligned, x, background, w0, factor) if with_rw else None
    return _pad_proposal(proposal, pad_to), rw, jax.tree.map(lambda a: a[:, -1], aligned)


_refit_jit = jax.jit(_refit_impl, static_argnames=("num_components", "pad_to", "with_rw"))


def _run_blocks(keys, x, prior, start, proposal, background, w0, rw, *, num_sweeps: int,
                block: int, sizes: dict, moves_on: bool = True):
    """``num_sweeps`` MH-within-Gibbs iterations per chain as ``num_sweeps / block`` calls of
    the program compiled for ``block`` sweeps, each continuing the stream and the state of the
    last (the draws of a single call of ``num_sweeps``); outputs of :func:`_run_mwg` per chain,
    on the host.  ``moves_on=False``: Algorithm 6 alone (the same program)."""
    parts = []
    on = jnp.asarray(moves_on)
    state = jax.tree.map(jnp.asarray, (start, w0, rw))  # one kind of input: one cache entry
    for first in range(0, num_sweeps, block):
        out = _mwg_chains(keys, x, prior, state[0], proposal, background, state[1], state[2],
                          first, on, num_sweeps=block, **sizes)
        out = jax.tree.map(np.asarray, out)
        parts.append(out)
        state = (jax.tree.map(lambda a: jnp.asarray(a[:, -1]), out[0]),
                 None if out[4] is None else jnp.asarray(out[4][:, -1]), state[2])
    return tuple(_concat_draws([p[i] for p in parts]) for i in range(5))


def fit_gibbs_imh(key: Array, x: Array, prior: MixturePrior, *, num_chains: int = 8,
                  num_warmup: int = 500, num_samples: int = 1000, num_moves: int = 1,
                  init: str = "kmeans++", background=None, move_w0: bool = False,
                  num_rw: int = 0, symmetric: bool = False, warmup_stages: int = 1,
                  proposal_components: int = PROPOSAL_COMPONENTS,
                  draws_per_parameter: int = PROPOSAL_DRAWS_PER_PARAMETER, thin: int = 1):
    """Gibbs with Metropolis-Hastings moves on psi (labels summed out) [N-37, N-51].

    Warm-up: ``w1 = max(num_warmup // 5, 10)`` plain Algorithm-6 sweeps per chain (from
    k-means++ or prior starts; plus the remainder of the stages' split); their second half,
    label-aligned across chains, fits the first t-mixture proposal (:func:`fit_proposal`) and
    the random-walk steps; then ``warmup_stages`` equal stages, together ``num_warmup - w1``
    iterations, of [``num_moves`` independence MH moves, ``num_rw`` random-walk MH moves,
    Gibbs sweep] (see the comment block above :class:`Proposal`); after each stage its aligned
    draws refit both (the last fit: the draws of all stages but the first, when there are
    several), and the random-walk scale moves towards ``RW_TARGET_ACCEPTANCE``.  Sampling keeps
    ``num_samples`` iterations with them fixed.  Each chain starts every stage in the common
    labelling (a permutation of the state is an exact move: the posterior is symmetric).

    Compiled once per data shape and sizes [N-51]: every fit aligns and uses the same number
    of draws per chain (the largest set's, the smaller sets' draws taken evenly and repeated,
    :func:`_even_draws`), the proposal always has ``proposal_components`` components (unused
    ones of weight 0), and the Algorithm-6 sweeps (the MH moves off), the stages and the
    sampling run as calls of one program of a common block length (:func:`_block_length`,
    :func:`_run_blocks`; with more than ``MAX_BLOCKS`` calls each phase compiles its own).

    Args:
        key: PRNG key.
        x: ``(N, D)`` data.
        prior: hyperparameters (6.12)-(6.14).
        num_chains, num_warmup, num_samples, num_moves, num_rw, warmup_stages: sizes
            (Python ints).
        init: ``"kmeans++"`` or ``"prior"`` (see :func:`fit_gibbs`).
        background: optional :class:`~toapos.models.noise.UniformBackground` (data units, its
            weight the start of w0) [N-36]; w0 is drawn in the sweeps and, in the MH moves,
            fixed (``move_w0=False``, kernel "imh" [N-37]) or moved with psi (``move_w0=True``,
            kernel "joint" [N-51]; a background of weight 0 is never moved: it stays 0).
        symmetric: propose from q symmetrised over the K! labellings (K! <= 24) [N-51].
        proposal_components, draws_per_parameter: J of the t mixture and the draws per
            parameter and component it needs (else J = 1).
        thin: sampling runs ``num_samples * thin`` iterations and keeps every ``thin``-th
            (the last of each group) [N-66]; the acceptance is that of all of them.

    Returns:
        ``(draws, acceptance, w0)``: raw draws (``(num_chains, num_samples, ...)``, one labelling
        across chains up to switches inside the run), the ``(2,)`` acceptance rates of the
        independence and the random-walk moves during sampling (0 for a move not made) and the
        ``(num_chains, num_samples)`` draws of w0 (None without a background).
    """
    x = em._as_2d(x)
    k_1, k_2, k_3, k_q = jax.random.split(key, 4)
    w1, stages, length = _warmup_schedule(num_warmup, warmup_stages)
    thin = int(thin)
    if thin < 1:
        raise ValueError(f"thin must be >= 1, got {thin}")
    block = _block_length(w1, stages, length, num_samples * thin)
    scale = _standardise(x, background)[1]
    move_w0 = bool(move_w0) and background is not None and float(background.weight) > 0
    k, d = prior.m0.shape
    symmetric = bool(symmetric) and math.factorial(k) <= MAX_SYMMETRISED
    sizes = {"num_moves": num_moves, "move_w0": move_w0, "num_rw": num_rw,
             "symmetric": symmetric}
    p_dim = num_unconstrained(k, d) + int(move_w0)
    half = w1 // 2
    if block:  # Algorithm 6 through the MH program with the moves off: one compile for all
        starts, stream_keys = _starts_jit(k_1, x, prior, background, num_chains=num_chains,
                                          init=init)
        w0_start = None if background is None else \
            np.full((num_chains,), float(background.weight), x.dtype)
        rw_idle = None if num_rw == 0 else np.broadcast_to(np.eye(p_dim, dtype=x.dtype),
                                                           (num_chains, p_dim, p_dim))
        out = _run_blocks(stream_keys, x, prior, starts,
                          _idle_proposal(proposal_components, p_dim, x.dtype), background,
                          w0_start, rw_idle, num_sweeps=w1, block=block, sizes=sizes,
                          moves_on=False)
        raw = GibbsSamples(jax.tree.map(lambda a: a[:, w1 - half:], out[0]), None, None,
                           None if out[4] is None else out[4][:, w1 - half:])
    else:
        raw = _fit_gibbs_jit(k_1, x, prior, num_chains=num_chains, num_warmup=w1 - half,
                             num_samples=half, init=init, background=background)
    block_stage, block_sample = (block, block) if block else (length, num_samples * thin)
    # draws per chain of every fit: the Algorithm-6 half, the stages', the pooled stages'
    pooled = length * (stages - 1) if stages > 1 else (length if stages else half)
    per_fit = max([half, pooled] + ([length] if stages > 1 else []))
    factor = jnp.ones((num_chains,), x.dtype)
    keys_q = jax.random.split(k_q, stages + 1)
    keys_w = jax.random.split(k_2, max(stages, 1))

    def fitted(i, draws, w0_draws, distinct, factor):
        """Moves' settings from ``distinct`` draws per chain (J = 1 when they are too few)."""
        draws, w0_draws = _even_draws(draws, per_fit), _even_draws(w0_draws, per_fit)
        aligned, _ = _relabel(draws, scale)
        j = proposal_components
        if num_chains * distinct < draws_per_parameter * p_dim * j:
            j = 1
        proposal, rw, start = _refit_jit(keys_q[i], aligned, x, background,
                                         w0_draws if move_w0 else None, factor,
                                         num_components=j, pad_to=proposal_components,
                                         with_rw=num_rw > 0)
        return proposal, rw, start, None if w0_draws is None else w0_draws[:, -1]

    history = []
    draws, w0_draws, distinct = raw.params, raw.outlier_weight, half
    for i in range(stages):  # adaptation: refit q and the random-walk steps after every stage
        proposal, rw, start, w0 = fitted(i, draws, w0_draws, distinct, factor)
        draws, _, _, acc, w0_draws = _run_blocks(
            jax.random.split(keys_w[i], num_chains), x, prior, start, proposal, background, w0,
            rw, num_sweeps=length, block=block_stage, sizes=sizes)
        history.append((draws, w0_draws))
        distinct = length
        if num_rw:
            factor = _adapt_factor(factor, np.mean(acc[..., 1], axis=1))
    if stages > 1:  # the final q from the draws of all stages but the first
        draws = _concat_draws([h[0] for h in history[1:]])
        w0_draws = _concat_draws([h[1] for h in history[1:]])
        distinct = pooled
    proposal, rw, start, w0 = fitted(stages, draws, w0_draws, distinct, factor)
    draws, _, _, acc, w0_draws = _run_blocks(
        jax.random.split(k_3, num_chains), x, prior, start, proposal, background, w0, rw,
        num_sweeps=num_samples * thin, block=block_sample, sizes=sizes)
    if thin > 1:  # keep the last iteration of every group of thin (on the host)
        draws = jax.tree.map(lambda a: a[:, thin - 1::thin], draws)
        w0_draws = None if w0_draws is None else w0_draws[:, thin - 1::thin]
    return draws, np.mean(acc, axis=(0, 1)), w0_draws


@jax.jit
def _adapt_factor(factor: Array, acceptance: Array) -> Array:
    """Scale the random-walk steps towards RW_TARGET_ACCEPTANCE (one stage's acceptance)."""
    return factor * jnp.exp(jnp.clip(3.0 * (acceptance - RW_TARGET_ACCEPTANCE), -1.5, 1.5))


def fit_mixture_gibbs(x, num_components: int, *, seed: int = 0, prior=None, num_warmup=None,
                      num_samples=None, num_chains=None, point_estimate: str = "mean",
                      init=None, kernel: str | None = None, outliers="uniform"):
    """Gibbs behind :func:`toapos.fit_mixture` (validated ``(N, D)`` float data).

    Kernels: ``"joint"`` (default, :func:`fit_gibbs_imh`: Algorithm-6 sweeps plus an
    independence MH move on (psi, w0) with the labels summed out, from a t-mixture proposal
    symmetrised over the labellings and refitted over 4 warm-up stages [N-51]; mixes on
    overlapping components), ``"imh"`` (the earlier move: w0 fixed in it, plain proposal, one
    stage [N-37]) or ``"alg6"`` (Algorithm 6 alone, the thesis's reference, :func:`fit_gibbs`).
    ``info`` gives the move's ``acceptance`` (and ``acceptance_independence``,
    ``acceptance_random_walk``).  Defaults (:func:`default_sizes`): ``"joint"`` 16 chains of
    ``DEFAULT_NUM_WARMUP = 500`` warm-up and 500 kept draws, each the last of 8 iterations
    (``info["thin"]``), its final proposal a mixture of 10 t's [N-66]; ``"imh"`` and ``"alg6"``
    ``DEFAULT_NUM_CHAINS = 8`` chains of 500 (alg6: 100) warm-up and ``DEFAULT_NUM_SAMPLES =
    1000`` kept iterations (chains are batched: per chain-sweep the fused sweep is cheaper with
    more chains); start ``init="kmeans++"`` (``"prior"`` is Algorithm 6's).  Draws are
    label-aligned (:mod:`toapos.inference.relabel`); R-hat and ESS
    (ArviZ's) of the aligned parameters and of the label-invariant summaries
    (:mod:`toapos.inference.convergence`) go into ``info``, ``converged`` requires all R-hats
    below 1.01.

    ``outliers="uniform"`` (default): the outlier background of
    :func:`toapos.inference.em.default_background` with w0 sampled (prior Beta(1, sum alpha0),
    as the NumPyro program; ``samples["outlier_weight"]``; the point estimate's background
    carries the posterior mean of w0) [N-36]; the default prior is then that of the rows that are
    not gross outliers.  ``None``: the plain mixture.
    """
    import time

    from toapos.inference.convergence import convergence_report, invariant_draws
    from toapos.inference.fit_result import MixtureFit
    from toapos.models.noise import UniformBackground

    how = point_estimate
    if how not in ("mean", "last"):
        raise ValueError(f"point_estimate must be 'mean' or 'last', got {how!r}")
    kernel = DEFAULT_KERNEL if kernel is None else kernel
    if kernel not in KERNELS:
        raise ValueError(f"gibbs kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    t0 = time.perf_counter()
    xj = jnp.asarray(x)
    k = int(num_components)
    if prior is not None and prior.m0.shape != (k, xj.shape[1]):
        raise ValueError(f"prior is for {prior.m0.shape[0]} components of dimension "
                         f"{prior.m0.shape[1]}, data need ({k}, {xj.shape[1]})")
    chains_default, samples_default = default_sizes(kernel)
    num_chains = chains_default if num_chains is None else int(num_chains)
    default_warmup = DEFAULT_NUM_WARMUP if kernel in _MH_KERNELS else 100
    num_warmup = default_warmup if num_warmup is None else int(num_warmup)
    num_samples = samples_default if num_samples is None else int(num_samples)
    if num_samples < 2 or num_chains < 1 or num_warmup < 0:
        raise ValueError("gibbs needs num_samples >= 2, num_chains >= 1, num_warmup >= 0")
    init = "kmeans++" if init is None else init
    if init not in ("prior", "kmeans++"):
        raise ValueError(f"gibbs init must be 'prior' or 'kmeans++', got {init!r}")
    background, num_gross = em.prepare_background(x, k, outliers)
    prior = _default_prior_jit(xj, k, weights=em._init_weights_jit(xj, None, background)) \
        if prior is None else prior
    prior = MixturePrior(*(jnp.asarray(a, xj.dtype) for a in prior))
    # the "rbg" key only seeds the starts and the per-chain SplitMix64 streams
    key = jax.random.key(seed, impl="rbg")
    info = {"thin": 1}
    if kernel in _MH_KERNELS and k > 1:
        info["thin"] = _MH_KERNELS[kernel].get("thin", 1)
        raw, acc, w0 = fit_gibbs_imh(key, xj, prior, num_chains=num_chains,
                                     num_warmup=num_warmup, num_samples=num_samples, init=init,
                                     background=background, **_MH_KERNELS[kernel])
        info["acceptance"] = float(acc[0] if _MH_KERNELS[kernel]["num_moves"] else acc[1])
        info["acceptance_independence"], info["acceptance_random_walk"] = map(float, acc)
        log_joint = None
    else:
        out = _fit_gibbs_jit(key, xj, prior, num_chains=num_chains, num_warmup=num_warmup,
                             num_samples=num_samples, init=init, background=background)
        raw, log_joint, w0 = out.params, np.asarray(out.log_joint), out.outlier_weight
    scale = _standardise(em._as_2d(xj), background)[1]
    aligned, _ = _relabel(raw, scale)
    est = (jax.tree.map(lambda a: np.mean(np.asarray(a), axis=(0, 1)), aligned) if how == "mean"
           else jax.tree.map(lambda a: np.asarray(a)[0, -1], aligned))
    samples = {name: np.asarray(getattr(aligned, name)) for name in MixtureParams._fields}
    bg_est = bg_draws = None
    if background is not None:
        w0 = np.asarray(w0)
        samples["outlier_weight"] = w0
        bg_est = background._replace(weight=jnp.asarray(w0.mean() if how == "mean"
                                                        else w0[0, -1], xj.dtype))
        bg_draws = UniformBackground(w0, *(np.broadcast_to(np.asarray(a), w0.shape + np.shape(a))
                                           for a in (background.low, background.high)))
    ll = float(em._log_likelihood_jit(est, xj, None, bg_est))
    inv = invariant_draws(aligned, np.asarray(x), background=bg_draws)
    report = convergence_report(samples, inv)
    if log_joint is None:  # the kept draws' log joint, for the objective trace
        lp = np.asarray(_log_prior_draws(aligned, prior))
        if background is not None:
            lp = lp + np.asarray(_log_outlier_prior_jit(jnp.asarray(w0), prior))
        log_joint = inv["log_likelihood"] + lp
    seconds = time.perf_counter() - t0
    info.update({
        "kernel": kernel, "num_chains": num_chains, "num_warmup": num_warmup,
        "num_samples": num_samples, "point_estimate": how, "max_r_hat": report["r_hat_max"],
        **report, "init": init,
        "prior": {f: np.asarray(getattr(prior, f)).tolist() for f in MixturePrior._fields},
        "log_joint": log_joint, "invariant": inv, "outliers": outliers,
        "num_gross_outliers": num_gross,
    })
    fit = MixtureFit(
        method="gibbs",
        weights=np.asarray(est.weights),
        means=np.asarray(est.means),
        covariances=np.asarray(est.covariances),
        log_likelihood=ll,
        num_iterations=num_samples,
        converged=report["converged"],
        objective_trace=log_joint.mean(axis=0),
        seconds=seconds,
        samples=samples,
        data=np.asarray(x),
        info=info,
        background=None if bg_est is None else UniformBackground(
            float(bg_est.weight), *(np.asarray(a, float) if np.ndim(a) else float(a)
                                    for a in (background.low, background.high))),
    )
    return em.check_background_share(fit)
