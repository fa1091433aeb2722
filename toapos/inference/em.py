"""Expectation maximisation for Gaussian mixtures (thesis Sec. 6.1.2; Algorithm 5, eqs. 6.7-6.11).

The core is pure and jit/vmap-friendly:

* the component log densities ``log pi_k + log N(x_n | mu_k, Sigma_k)`` and the outlier
  background come from the one density module, :mod:`toapos.models.noise`;
* :func:`e_step` -- responsibilities zeta_nk (6.9) in log space and the log-likelihood (6.8);
* :func:`m_step` -- the closed-form updates (6.10a-d) with an explicit ``reg_covar``;
* :func:`em_update` / :func:`make_em_update_1d` -- one fused E+M iteration (general D / D = 1);
* :func:`run_em` -- Algorithm 5 as a ``lax.while_loop`` from given initial parameters;
  :func:`iterate_pool` -- the same loop for many problems through a work queue of slots
  [N-43];
* :func:`fit_em` -- restarts (k-means++-style and the thesis's random init [A-27]) vmapped, the
  background weight of each set to its maximum for the fitted Gaussians (0 where the
  likelihood's maximum over it lies there, [N-45]) and EM continued from there in the same
  loop (:func:`refit_phases`, [N-75]), the restart with the highest log-likelihood kept;
* :func:`exported_call` -- a program exported into the compilation cache directory, called
  by later processes without tracing it [N-76]; :func:`compile_program`, :func:`ship_program`,
  :func:`load_program`, :func:`loaded_call` -- a compiled program sent to other processes
  (the Dask workers) instead of being compiled there [N-80].

``run_em`` is also the driver of quasi-Bayes (Algorithm 7): :func:`iterate` takes any fused
``step(state) -> (next_state, objective_at_state, ok)`` over a pytree ``state``.

Kernel contract (what the grouped and batched fitters build on)
---------------------------------------------------------------
Every function below is pure and ``jit``/``vmap``-able; batch over groups by ``vmap`` over a
leading axis of ``x``, ``weights`` (and ``background``, ``params0``)::

    em_update(params, x, weights, reg_covar=0.0, background=None)
        -> (next_params, next_background, log_likelihood_at_params, ok)
    make_em_update_1d(x, weights, reg_covar=0.0)(params, background)      # D = 1, fused
        -> (next_params, next_background, log_likelihood_at_params, ok)
    quasi_bayes.qb_update(params, x, weights, pen, reg_covar=0.0, background=None)
        -> (next_params, next_background, l_QB_at_params, ok)
    run_em(x, params0, *, weights=None, background=None, max_iter, tol, reg_covar) -> EMResult
    fit_em(key, x, K, *, weights=None, background=None, num_restarts, init, ...)
        -> (best EMResult, all restarts)

* ``x``: ``(N, D)`` (or ``(N,)`` for D = 1) [data units]; ``weights``: ``(N,)`` non-negative
  frequency weights (None = all ones).  The weighted log-likelihood is
  ``sum_n w_n log p(x_n)`` and every sufficient statistic is weighted, so a row of weight 2 is
  the same as the row twice; the N of ``pi_k = N_k / N`` is ``sum_n w_n``.
* ``weights`` may be a boolean mask (True = weight 1): the same fit, with the faster 1-D
  log-likelihood of 0/1 weights (:func:`make_stats_1d`, [N-42]).
* Padding: rows with weight 0 change nothing (no statistic, no log-likelihood term, never an
  initial seed); their ``x`` must be finite (any value).  Groups of different sizes therefore
  share one compiled shape: pad every group to its bucket size with zero-weight rows.
* Components with weight exactly 0 stay at weight 0 with their parameters frozen (they take no
  responsibility), so a K_max-component state also serves every k <= K_max.
* ``background``: ``None`` or a :class:`~toapos.models.noise.UniformBackground` (scalar leaves
  for D = 1; ``low``/``high`` of shape ``(D,)``: a box, for D > 1).  Its range is fixed and its
  weight w0 is updated like a mixing weight, ``w0 = sum_n w_n zeta_n0 / sum_n w_n``; the Gaussian
  weights stay normalised to one.  With ``w0 = 0`` it stays 0 and the iteration is exactly the
  one without a background.

One-dimensional data use a fused specialisation (:func:`make_em_update_1d`): one blocked pass
over the data per iteration accumulating only the sufficient statistics ``sum r, sum r x,
sum r x^2`` per component, scalar variances, no Cholesky, no ``(N, K)`` responsibility matrix
kept, the log-likelihood of 0/1 weights as one log per 256 points [N-42]; data without weights
run their full blocks unmasked [N-73].  It computes the same iteration as ``e_step`` +
``m_step`` (tested to round-off).  The host fitters compile their programs with
:func:`em_jit` (512-bit vectors where the CPU has them, [N-74]).

Stopping rule (thesis Sec. 6.2.1): stop after iteration j when ``l_j - l_{j-1} < tol`` (the signed
increase, not its absolute value) with ``tol = exp(-6)`` as printed [A-28], or after ``max_iter``
(100) iterations; both configurable.  :func:`toapos.fit_mixture` (and the grouped and
model-order fits that equal it) uses ``max(tol, row_tol * N)`` with ``row_tol = 1e-6`` per row
(:func:`stopping_tol`, [N-57]): the thesis's threshold up to N = 2,479 rows, a per-row one beyond
(an absolute 2.5e-3 nats on 10^6 rows never fires).  Beyond :data:`LARGE_ROWS` rows its restarts
run on a random subsample and only the best continues on all rows (:func:`fit_mixture_em`,
[N-58]).

Regularisation: ``reg_covar`` is added to the diagonal of every covariance in the M-step.  It is an
absolute value in data units squared; :func:`default_reg_covar` gives the default used by
:func:`toapos.fit_mixture`: ``1e-6 * mean_d s_d^2`` with ``s_d`` the robust scale (1.4826 x the
median absolute deviation) of the data [N-25], so metres and kilometres behave alike and gross
outliers do not inflate the floor.  ``reg_covar = 0`` gives the textbook EM.
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from jax.scipy.special import logsumexp

from toapos.inference.fit_result import (
    MixtureFit,
    num_distinct_rows,
    num_parameters,
    warn_collapsed,
)
from toapos.models.noise import (
    MixtureParams,
    UniformBackground,
    background_log_prob,
    background_log_prob_box,
    component_log_probs,
    component_log_probs_1d,
)

__all__ = [
    "EMResult",
    "EM_COMPILER_OPTIONS",
    "GROSS_OUTLIER_SDS",
    "OUTLIER_MODELS",
    "LARGE_ROWS",
    "ROW_TOL",
    "SCREEN_ITER",
    "SUBSAMPLE_ROWS",
    "THESIS_TOL",
    "check_background_share",
    "centre_1d",
    "continue_em",
    "count_gross_outliers",
    "default_background",
    "default_reg_covar",
    "default_row_tol",
    "e_step",
    "em_step",
    "em_step_1d",
    "em_update",
    "em_jit",
    "em_update_1d",
    "fit_em",
    "fit_mixture_em",
    "gross_outliers",
    "host_reg_covar",
    "init_kmeans_plus_plus",
    "init_thesis_random",
    "iterate",
    "iterate_pool",
    "log_likelihood",
    "m_step",
    "make_em_step_1d",
    "make_em_update_1d",
    "make_stats_1d",
    "prepare_background",
    "robust_scale",
    "join_screened",
    "run_em",
    "maximise_background_weight",
    "refit_starts",
    "refit_settled",
    "resume",
    "run_restarts",
    "segment_length",
    "select_best",
    "settle_background",
    "stopping_tol",
    "subsample_rows",
    "trajectory",
    "weighted_median",
]

THESIS_TOL = math.exp(-6.0)
"""The thesis's stopping threshold exp(-6) ~ 2.48e-3 on the log-likelihood increase [A-28]."""

SCREEN_ITER = 10
"""Iterations after which only the best restart of a host fit continues [N-59]."""

ROW_TOL = 1e-6
"""Per-row part of the stopping threshold of :func:`fit_mixture_em`: ``max(tol, ROW_TOL * N)``
[N-57] (scikit-learn's rule at ``tol=1e-6``; the thesis's exp(-6) up to N = 2,479 rows)."""

LARGE_ROWS = 1 << 16
"""From this many rows (sum of the weights) :func:`fit_mixture_em` runs its restarts on a
subsample of :data:`SUBSAMPLE_ROWS` rows and continues only the best on all rows [N-58]."""

SUBSAMPLE_ROWS = 1 << 15
"""Rows of the random subsample the restarts of a large fit run on [N-58]."""


def default_row_tol(tol, row_tol) -> float:
    """The ``row_tol`` of a host fit: as given, else :data:`ROW_TOL` -- or 0 when ``tol`` is
    given, so an explicit ``tol`` alone is the threshold [N-57]."""
    if row_tol is not None:
        return float(row_tol)
    return ROW_TOL if tol is None else 0.0


def stopping_tol(tol, row_tol, total):
    """The stopping threshold ``max(tol, row_tol * total)`` on the objective increase [N-57].

    ``total`` is the number of rows (the sum of the weights); ``row_tol = 0`` is the thesis's
    absolute rule [A-28].  Works on floats and traced arrays."""
    return jnp.maximum(tol, row_tol * total)

GROSS_OUTLIER_SDS = 50.0
"""Rows farther than this many robust sd from the median are gross outliers [N-36]."""


class EMResult(NamedTuple):
    """Result of one EM (or QB) run; a pytree, so it batches under ``vmap``.

    Attributes:
        params: the final :class:`MixtureParams` (those after ``num_iterations`` M-steps).
        objective: ``()`` objective at ``params`` (log-likelihood (6.11) for EM, penalised
            log-likelihood (6.23) for QB; weighted, background included).
        num_iterations: ``()`` int, number of M-steps applied.
        converged: ``()`` bool, the stopping rule fired before ``max_iter``.
        ok: ``()`` bool, every objective was finite and every step feasible (QB: a + N_k > 0).
        objective_trace: ``(max_iter + 1,)`` objective at the initial parameters and after each
            iteration; NaN beyond ``num_iterations``.
        background: the final :class:`UniformBackground` (weight updated, range as given), or
            None for a fit without one.
    """

    params: MixtureParams
    objective: Array
    num_iterations: Array
    converged: Array
    ok: Array
    objective_trace: Array
    background: UniformBackground | None = None


def _as_2d(x: Array) -> Array:
    x = jnp.asarray(x)
    return x[:, None] if x.ndim == 1 else x


def _row_weights(x: Array, weights: Array | None) -> Array:
    """``(N,)`` weights: ones when None, else ``weights`` in the data's dtype."""
    if weights is None:
        return jnp.ones(x.shape[:1], x.dtype)
    return jnp.asarray(weights, x.dtype).reshape(x.shape[:1])


# ----------------------------------------------------------------------------------------------
# Robust scale, covariance floor and outlier background defaults (all weighted, all jittable)
# ----------------------------------------------------------------------------------------------


def weighted_median(x: Array, weights: Array | None = None) -> Array:
    """Weighted median per column: the smallest x with cumulative weight >= half the total.

    For unit weights and an even N this is the lower of the two middle values.  Zero-weight rows
    never count.

    Args:
        x: ``(N,)`` or ``(N, D)``.
        weights: ``(N,)`` non-negative weights (None = ones).

    Returns:
        ``()`` for 1-D ``x``, else ``(D,)``.
    """
    x = jnp.asarray(x)
    flat = x.ndim == 1
    x2 = _as_2d(x)
    w = _row_weights(x2, weights)
    order = jnp.argsort(x2, axis=0)  # (N, D)
    xs = jnp.take_along_axis(x2, order, axis=0)
    cw = jnp.cumsum(w[order], axis=0)
    idx = jnp.argmax(cw >= 0.5 * cw[-1], axis=0)  # first True
    med = jnp.take_along_axis(xs, idx[None, :], axis=0)[0]
    return med[0] if flat else med


def robust_scale(x: Array, weights: Array | None = None) -> Array:
    """Robust standard deviation per column: 1.4826 x the (weighted) median absolute deviation.

    1.4826 makes it the sd for Gaussian data.  When more than half the weight sits on one value
    (MAD = 0) it falls back to 1.2533 x the mean absolute deviation from the median (also the sd
    for Gaussian data), which is 0 only for constant data [N-25].

    Returns:
        ``(D,)`` [data units].
    """
    x2 = _as_2d(x)
    w = _row_weights(x2, weights)
    med = weighted_median(x2, w)
    dev = jnp.abs(x2 - med)
    mad = 1.4826 * weighted_median(dev, w)
    mean_abs = 1.2533 * jnp.sum(w[:, None] * dev, axis=0) / jnp.sum(w)
    return jnp.where(mad > 0, mad, mean_abs)


def default_reg_covar(data: Array, scale: float = 1e-6, weights: Array | None = None) -> Array:
    """Return the default covariance floor ``scale * mean_d s_d^2`` [data units^2] [N-25].

    ``s_d`` is :func:`robust_scale` (MAD-based), never the raw variance: a few gross outliers
    (a counter wrap at 3e5 m beside metre-sized errors) would otherwise make the floor larger
    than the inliers' variance.

    Args:
        data: ``(num_samples,)`` or ``(num_samples, dim)``.
        scale: relative size (default 1e-6).
        weights: ``(num_samples,)`` frequency weights (None = ones).
    """
    return scale * jnp.mean(robust_scale(data, weights) ** 2)


def gross_outliers(x: Array, weights: Array | None = None,
                   threshold: float = GROSS_OUTLIER_SDS) -> Array:
    """Flag rows farther than ``threshold`` robust sd from the median in any dimension [N-36].

    Zero-weight rows are never flagged.

    Returns:
        ``(N,)`` bool.
    """
    x2 = _as_2d(x)
    w = _row_weights(x2, weights)
    med = weighted_median(x2, w)
    s = robust_scale(x2, w)
    far = jnp.any(jnp.abs(x2 - med) > threshold * s, axis=1)
    return far & (w > 0)


BACKGROUND_PAD = 0.005
"""The background's range is the data range widened by this fraction on each side [N-36]."""

MIN_BACKGROUND_WEIGHT = 1e-3
"""Initial background weight when no row is a gross outlier [N-36]."""


def default_background(x: Array, weights: Array | None = None) -> UniformBackground:
    """The default outlier background of the data: range and initial weight [N-36].

    ``[a, b]``: the range of the rows with positive weight, widened by
    :data:`BACKGROUND_PAD` (0.5 %) of its width on each side (per dimension: a box for D > 1).
    Initial weight: the weighted share of :func:`gross_outliers`, at least
    :data:`MIN_BACKGROUND_WEIGHT` (0.1 %) and at most 0.5.

    Returns:
        :class:`UniformBackground` with scalar ``low``/``high`` for 1-D ``x`` (``(N,)`` or
        ``(N, 1)``), else ``(D,)``.
    """
    x2 = _as_2d(x)
    w = _row_weights(x2, weights)
    pos = (w > 0)[:, None]
    lo = jnp.min(jnp.where(pos, x2, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(pos, x2, -jnp.inf), axis=0)
    pad = BACKGROUND_PAD * (hi - lo)
    share = jnp.sum(jnp.where(gross_outliers(x2, w), w, 0.0)) / jnp.sum(w)
    w0 = jnp.clip(share, MIN_BACKGROUND_WEIGHT, 0.5).astype(x2.dtype)
    if x2.shape[1] == 1:
        return UniformBackground(w0, lo[0] - pad[0], hi[0] + pad[0])
    return UniformBackground(w0, lo - pad, hi + pad)


# ----------------------------------------------------------------------------------------------
# E-step, M-step, one iteration
# ----------------------------------------------------------------------------------------------


def _background_log_prob_rows(background: UniformBackground, x: Array) -> Array:
    """``(N,)`` log(w0 / volume) inside the background's range (a box for D > 1), -inf outside."""
    if x.shape[1] == 1:
        return background_log_prob(background, x[:, 0])
    return background_log_prob_box(background, x)


def _joint_log_probs(params: MixtureParams, x: Array, background) -> Array:
    """``(N, K)`` or ``(N, K + 1)`` joint log densities, the background (if any) last."""
    log_joint = component_log_probs(params, x)
    if background is None:
        return log_joint
    log_joint = log_joint + jnp.log1p(-background.weight)
    return jnp.concatenate([log_joint, _background_log_prob_rows(background, x)[:, None]], axis=1)


def _weighted_sum(w: Array, values: Array) -> Array:
    """``sum_n w_n values_n`` with zero-weight rows contributing exactly 0 (even if -inf/NaN)."""
    return jnp.sum(jnp.where(w > 0, w * values, 0.0))


def log_likelihood(params: MixtureParams, x: Array, weights: Array | None = None,
                   background: UniformBackground | None = None) -> Array:
    """Return the (weighted) data log-likelihood ``sum_n w_n log p(x_n)`` (6.4).

    ``p`` is the mixture, with the outlier background when given (module docstring).
    """
    x = _as_2d(x)
    log_p = logsumexp(_joint_log_probs(params, x, background), axis=-1)
    return _weighted_sum(_row_weights(x, weights), log_p)


def e_step(params: MixtureParams, x: Array, weights: Array | None = None,
           background: UniformBackground | None = None) -> tuple[Array, Array]:
    """E-step (6.9): log responsibilities and the (weighted) log-likelihood (6.8) at ``params``.

    Returns:
        ``(log_resp, ll)``: ``(N, K)`` log responsibilities (``(N, K + 1)`` with a background,
        its column last) and the scalar ``sum_n w_n log p(x_n)``.
    """
    log_joint = _joint_log_probs(params, x, background)
    log_norm = logsumexp(log_joint, axis=1, keepdims=True)
    return log_joint - log_norm, _weighted_sum(_row_weights(x, weights), log_norm[:, 0])


def _counts(resp: Array) -> Array:
    """N_k (6.10a) floored by 10 eps so an emptied component never divides 0 by 0 (as sklearn)."""
    return jnp.sum(resp, axis=0) + 10 * jnp.finfo(resp.dtype).eps


def _gaussian_weights(nk: Array, total: Array, outlier_count: Array | float) -> Array:
    """pi_k = N_k / (N - N_0): the Gaussian weights sum to one beside the background's N_0."""
    return nk / (total - outlier_count)


def m_step(x: Array, resp: Array, reg_covar: Array | float = 0.0,
           weights: Array | None = None, outlier_count: Array | float = 0.0) -> MixtureParams:
    """M-step (6.10a-d): weights, means and covariances from responsibilities.

    Args:
        x: ``(N, D)`` data.
        resp: ``(N, K)`` responsibilities zeta_nk of the Gaussian components.
        reg_covar: added to each covariance diagonal [units^2] (see module docstring).
        weights: ``(N,)`` frequency weights (None = ones).
        outlier_count: ``sum_n w_n zeta_n0``, the background's share (0 without one).
    """
    d = x.shape[1]
    w = _row_weights(x, weights)
    rw = resp * w[:, None]
    nk = _counts(rw)  # (K,)
    means = (rw.T @ x) / nk[:, None]  # (K, D)
    diff = x[None, :, :] - means[:, None, :]  # (K, N, D)
    covs = jnp.einsum("nk,kni,knj->kij", rw, diff, diff) / nk[:, None, None]
    covs = 0.5 * (covs + jnp.swapaxes(covs, -1, -2)) + reg_covar * jnp.eye(d, dtype=x.dtype)
    return MixtureParams(_gaussian_weights(nk, jnp.sum(w), outlier_count), means, covs)


def _freeze_dead(new: MixtureParams, old: MixtureParams) -> MixtureParams:
    """Keep components of weight exactly 0 at weight 0 with their old means and covariances."""
    alive = old.weights > 0
    return MixtureParams(
        jnp.where(alive, new.weights, 0.0),
        jnp.where(alive[:, None], new.means, old.means),
        jnp.where(alive[:, None, None], new.covariances, old.covariances),
    )


def _next_background(background, outlier_count, total):
    if background is None:
        return None
    return background._replace(weight=outlier_count / total)


def em_update(params: MixtureParams, x: Array, weights: Array | None = None,
              reg_covar: Array | float = 0.0, background: UniformBackground | None = None):
    """One weighted EM iteration (general D): E-step (6.9) + M-step (6.10), with a background.

    Args:
        params: current mixture (K components, dimension D).
        x: ``(N, D)`` data.
        weights: ``(N,)`` frequency weights (None = ones; zero rows are padding).
        reg_covar: covariance floor [units^2].
        background: current :class:`UniformBackground` or None.

    Returns:
        ``(next_params, next_background, log_likelihood_at_params, ok)``.
    """
    x = _as_2d(x)
    w = _row_weights(x, weights)
    k = params.weights.shape[0]
    log_resp, ll = e_step(params, x, w, background)
    resp = jnp.exp(log_resp)
    n0 = 0.0 if background is None else jnp.sum(w * resp[:, k])
    new = _freeze_dead(m_step(x, resp[:, :k], reg_covar, w, n0), params)
    ok = jnp.isfinite(ll) & (jnp.sum(w) - n0 > 0)
    return new, _next_background(background, n0, jnp.sum(w)), ll, ok


def em_step(params: MixtureParams, x: Array, reg_covar: Array | float = 0.0,
            weights: Array | None = None):
    """One EM iteration without a background: ``(next_params, log_likelihood_at_params, ok)``."""
    new, _, ll, ok = em_update(params, x, weights, reg_covar)
    return new, ll, ok


MAX_SEGMENT_1D = 256
"""Longest run of points whose mixture densities are multiplied before one log (1-D EM)."""


def segment_length(num_terms: int, dtype) -> int:
    """Points per segment product of the 1-D log-likelihood: a power of two L <= 256 with
    ``num_terms ** L`` finite in ``dtype`` (each point's factor lies in [1, num_terms])."""
    room = (jnp.finfo(dtype).maxexp - 2) / max(math.log2(num_terms), 1.0)
    return int(min(MAX_SEGMENT_1D, 1 << max(0, int(math.floor(math.log2(room))))))


CHUNK_1D = 8192
"""Points per block of the fused 1-D step in float64: a block's temporaries stay in cache."""

CHUNK_1D_FLOAT32 = 131072
"""Points per block in float32 (measured fastest on the 2-core benchmark machine, as 8,192 is
for float64)."""


def _chunk(chunk: int | None, dtype) -> int:
    if chunk is not None:
        return int(chunk)
    return CHUNK_1D if jnp.dtype(dtype).itemsize >= 8 else CHUNK_1D_FLOAT32


class Data1D(NamedTuple):
    """The precomputed arrays of the fused 1-D pass of one data set (:func:`prepare_1d`).

    A pytree: stack them with a leading axis to batch data sets (the work-queue EM,
    :func:`iterate_pool`, keeps one per group).

    Attributes:
        yb: ``(B, size)`` the data centred on ``shift`` in blocks (padded rows 0).
        wb: ``(B, size)`` the weights in blocks (padded rows 0); None for data without weights,
            whose full blocks need no mask [N-73].
        design: ``(B, size, 3)`` ``[w, w y, w y^2]``; None with ``wb``.
        shift: ``()`` the centre of the data (:func:`centre_1d`) [units] [N-44].
        total: ``()`` ``sum_n w_n``.
        tail: None, or for data without weights whose size is not a multiple of the block the
            last rows as one masked block ``(y, w, design)`` of ``(T,)``, ``(T,)``, ``(T, 3)``
            (T a multiple of 64; padded rows weight 0) [N-73].
    """

    yb: Array
    wb: Array | None
    design: Array | None
    shift: Array
    total: Array
    tail: tuple | None = None


def unit_weights(weights) -> bool:
    """Whether ``weights`` are 0/1 by construction: None or a boolean mask (static) [N-42]."""
    return weights is None or jnp.asarray(weights).dtype == bool


CENTRE_ROWS = 4096
"""Rows of the evenly spaced sample whose median centres the 1-D EM pass [N-44]."""


def centre_1d(x: Array, w: Array) -> Array:
    """The centre of the fused 1-D pass: the (lower) median of up to :data:`CENTRE_ROWS` evenly
    spaced rows of positive weight [N-44].

    Rows are taken by their rank among the rows of positive weight (every s-th, s =
    ceil(count / CENTRE_ROWS)), so zero-weight padding anywhere changes nothing; one O(N) pass
    and a sort of at most 4,096 values (a full weighted median costs a sort of all N rows).
    """
    pos = w > 0
    rank = jnp.cumsum(pos) - 1
    count = jnp.sum(pos)
    stride = jnp.maximum(1, -(-count // CENTRE_ROWS))
    take = pos & (rank % stride == 0)
    size = min(CENTRE_ROWS, x.shape[0])
    sample = jnp.full((size,), jnp.inf, x.dtype).at[
        jnp.where(take, rank // stride, size)].set(x, mode="drop")
    used = -(-count // stride)
    return jnp.sort(sample)[jnp.maximum(used - 1, 0) // 2]


def _masked_blocks(y: Array, w: Array, size: int) -> tuple[Array, Array, Array]:
    """``y`` and ``w`` zero-padded into blocks of ``size`` rows, and their ``[w, w y, w y^2]``."""
    n = y.shape[0]
    blocks = max(1, -(-n // size))
    pad = blocks * size - n
    yb = jnp.pad(y, (0, pad)).reshape(blocks, size)
    wb = jnp.pad(w, (0, pad)).reshape(blocks, size)
    return yb, wb, jnp.stack([wb, wb * yb, wb * yb * yb], axis=-1)  # padded rows all 0


def prepare_1d(x: Array, weights: Array | None = None, chunk: int | None = None) -> Data1D:
    """The arrays of :func:`make_stats_1d`, computed once per data set (pure, vmap-able).

    Without weights the full blocks of ``chunk`` rows carry no weights and no design (the pass
    needs neither, [N-73]); the remaining rows form one masked block (:attr:`Data1D.tail`).
    """
    x = jnp.asarray(x).reshape(-1)
    n = x.shape[0]
    chunk = _chunk(chunk, x.dtype)
    w = _row_weights(x, weights)
    total = jnp.sum(w)
    shift = centre_1d(x, w)  # a centre that gross outliers do not move [N-44]
    y = x - shift
    if weights is None:
        full = n // chunk
        yb = y[: full * chunk].reshape(full, chunk)
        tail = None
        if full * chunk < n:
            rest = n - full * chunk
            tail = _masked_blocks(y[full * chunk:], w[full * chunk:], -(-rest // 64) * 64)
            tail = tuple(a[0] for a in tail)
        return Data1D(yb, None, None, shift, total, tail)
    size = chunk if n > chunk else -(-n // 64) * 64  # one block: a multiple of 64 rows
    yb, wb, design = _masked_blocks(y, w, size)
    return Data1D(yb, wb, design, shift, total)


def _terms_1d(coef, bg, yv):
    """The K (+ background) log terms of a block: their largest ``top``, the responsibilities
    ``(K [+1], size)`` and the sum ``tot`` of the exponentials of the terms minus ``top``, in
    [1, K + 1] (one exp per term and point)."""
    logs = component_log_probs_1d(*coef, yv, unrolled=True)  # K arrays (size,), static K
    if bg is not None:
        log_w0, low, high = bg
        logs.append(jnp.where((yv >= low) & (yv <= high), log_w0, -jnp.inf))
    top = logs[0]
    for lj in logs[1:]:
        top = jnp.maximum(top, lj)
    ex = [jnp.exp(lj - top) for lj in logs]
    tot = ex[0]
    for e in ex[1:]:
        tot = tot + e
    inv = 1.0 / tot
    return top, jnp.stack([e * inv for e in ex]), tot


def _log_of_segment_products(tot, num_terms: int):
    """``sum log tot`` as one log per run of points of the product of their ``tot`` [N-42]."""
    run = min(segment_length(num_terms, tot.dtype), tot.shape[0] & -tot.shape[0])
    return jnp.sum(jnp.log(jnp.prod(tot.reshape(-1, run), axis=1)))


def _block_stats_1d(coef, bg, yv, wv, dv, unit: bool):
    """One masked block of the fused 1-D pass: ``(S (K [+1], 3), log-likelihood)``."""
    top, resp, tot = _terms_1d(coef, bg, yv)
    pos = wv > 0
    ll_top = jnp.sum(jnp.where(pos, wv * top, 0.0))
    if unit:  # padding rows (weight 0) are a factor 1 of the products
        return resp @ dv, ll_top + _log_of_segment_products(jnp.where(pos, tot, 1.0),
                                                            resp.shape[0])
    return resp @ dv, ll_top + jnp.sum(jnp.where(pos, wv * jnp.log(tot), 0.0))


def _block_stats_unit_1d(coef, bg, yv):
    """One full block of data without weights: no mask, the design ``[1, y, y^2]`` formed in
    the block instead of read from memory [N-73]; otherwise :func:`_block_stats_1d`."""
    top, resp, tot = _terms_1d(coef, bg, yv)
    design = jnp.stack([jnp.ones_like(yv), yv, yv * yv], axis=-1)  # (size, 3)
    return resp @ design, jnp.sum(top) + _log_of_segment_products(tot, resp.shape[0])


def stats_1d(data: Data1D, params: MixtureParams, background: UniformBackground | None = None,
             unit: bool = False):
    """The fused 1-D pass over ``data`` (:func:`prepare_1d`): ``(S, log_likelihood)``.

    ``S`` ``(K [+1], 3)`` holds ``[sum w r, sum w r y, sum w r y^2]`` per component (the
    background's row last) in the centred coordinate ``y = x - shift``; ``log_likelihood`` is
    ``sum_n w_n log p(x_n)`` at ``params`` (background included).  ``unit``: the weights are 0/1
    (static; :func:`unit_weights`), one log per run of points [N-42].
    """
    dtype = data.yb.dtype
    shift = data.shift
    log_w = jnp.log(params.weights)
    bg = None
    if background is not None:
        log_w = log_w + jnp.log1p(-background.weight)
        width = jnp.maximum(background.high - background.low, jnp.finfo(dtype).tiny)
        bg = (jnp.log(background.weight) - jnp.log(width), background.low - shift,
              background.high - shift)
    coef = (log_w, params.means[:, 0] - shift, params.covariances[:, 0, 0])
    rows = params.weights.shape[0] + (bg is not None)
    s, ll = jnp.zeros((rows, 3), dtype), jnp.zeros((), dtype)
    if data.wb is not None:
        sb, lls = lax.map(lambda a: _block_stats_1d(coef, bg, a[0], a[1], a[2], unit),
                          (data.yb, data.wb, data.design))
        s, ll = jnp.sum(sb, axis=0), jnp.sum(lls)
    elif data.yb.shape[0] > 0:  # no weights: unmasked full blocks [N-73]
        sb, lls = lax.map(lambda yv: _block_stats_unit_1d(coef, bg, yv), data.yb)
        s, ll = jnp.sum(sb, axis=0), jnp.sum(lls)
    if data.tail is not None:  # the rows after the full blocks, one masked block
        st, llt = _block_stats_1d(coef, bg, *data.tail, True)
        s, ll = s + st, ll + llt
    return s, ll


class Stats1D(NamedTuple):
    """The weighted one-pass statistics of 1-D data, built once by :func:`make_stats_1d`.

    Attributes:
        stats: ``stats(params, background) -> (S, log_likelihood)`` (:func:`stats_1d`).
        shift: ``()`` the centre of the data (:func:`centre_1d`) [units] [N-44].
        total: ``()`` ``sum_n w_n``.
    """

    stats: object
    shift: Array
    total: Array


def make_stats_1d(x: Array, weights: Array | None = None, chunk: int | None = None) -> Stats1D:
    """Build the fused one-pass E-step of 1-D data (weighted; background optional).

    Precomputes once (:func:`prepare_1d`): the data centred on a median (:func:`centre_1d`;
    ``y = x - c``, which keeps ``S2/S0 - mu^2`` free of cancellation for data far from the origin,
    and, unlike the mean, is not moved off the inliers by gross outliers [N-44]) and the
    weighted design ``[w, w y, w y^2]`` in blocks of ``chunk`` points (zero-padded: padded rows
    carry weight 0; default 8,192 points in float64, 131,072 in float32). Each call then makes
    one pass per block (``lax.map``, :func:`stats_1d`): per point the K component log densities
    (:func:`toapos.models.noise.component_log_probs_1d`, unrolled), the background's, their log-
    sum-exp ``top + log(tot)`` (``top`` the largest term, ``tot`` in [1, K + 1]), the
    responsibilities, and the weighted sufficient statistics as one small matrix product.

    Log-likelihood: with 0/1 weights (``weights`` None or a boolean mask) ``sum_n log tot_n`` is
    taken as one log per run of :func:`segment_length` points of the product of their ``tot``
    (at most 256 points, so the product stays finite in the dtype): one log per 256 points
    instead of one per point, which cost as much as all K exponentials [N-42].  Float weights
    take one log per point.
    """
    data = prepare_1d(x, weights, chunk)
    unit = unit_weights(weights)

    def stats(params: MixtureParams, background: UniformBackground | None = None):
        return stats_1d(data, params, background, unit)

    return Stats1D(stats, data.shift, data.total)


def update_1d(data: Data1D, reg_covar, params: MixtureParams,
              background: UniformBackground | None = None, unit: bool = False):
    """One fused 1-D EM iteration on prepared data (:func:`prepare_1d`); see
    :func:`make_em_update_1d`.  Returns ``(next_params, next_background, ll, ok)``."""
    eps = 10 * jnp.finfo(data.shift.dtype).eps
    k = params.weights.shape[0]
    stats, ll = stats_1d(data, params, background, unit)  # (K [+1], 3)
    n0 = 0.0 if background is None else stats[k, 0]
    s0 = stats[:k, 0] + eps
    new_mu = stats[:k, 1] / s0
    new_var = jnp.maximum(stats[:k, 2] / s0 - new_mu**2, 0.0) + reg_covar
    new = MixtureParams(_gaussian_weights(s0, data.total, n0),
                        (new_mu + data.shift)[:, None], new_var[:, None, None])
    ok = jnp.isfinite(ll) & (data.total - n0 > 0)
    return (_freeze_dead(new, params), _next_background(background, n0, data.total), ll, ok)


def make_em_update_1d(x: Array, weights: Array | None = None, reg_covar: Array | float = 0.0,
                      chunk: int | None = None):
    """Build the fused one-dimensional weighted EM iteration for data ``x``.

    One pass of :func:`make_stats_1d` per iteration, then ``pi = S0/(N - N_0)``,
    ``mu = S1/S0``, ``sigma^2 = S2/S0 - mu^2 + reg_covar`` (6.10) and ``w0 = N_0 / N``.

    Returns:
        ``update(params, background) -> (next_params, next_background, log_likelihood, ok)``
        (``background`` may be None).
    """
    data = prepare_1d(x, weights, chunk)
    unit = unit_weights(weights)

    def update(params: MixtureParams, background: UniformBackground | None = None):
        return update_1d(data, reg_covar, params, background, unit)

    return update


def em_update_1d(params: MixtureParams, x: Array, weights: Array | None = None,
                 reg_covar: Array | float = 0.0, background: UniformBackground | None = None):
    """One fused weighted EM iteration for ``D = 1`` (same iteration as :func:`em_update`).

    One pass over the data computes the log-likelihood and the weighted sufficient statistics
    ``sum w r``, ``sum w r x``, ``sum w r x^2`` per component, then ``pi = S0/(N - N_0)``,
    ``mu = S1/S0``, ``sigma^2 = S2/S0 - mu^2 + reg_covar``; scalar variances, no Cholesky, no
    ``(N, K)`` matrix kept.  Built by :func:`make_em_update_1d` (which :func:`run_em` uses to
    precompute once).

    Args:
        params: 1-D mixture (``means (K, 1)``, ``covariances (K, 1, 1)``).
        x: ``(N, 1)`` or ``(N,)`` data.
        weights: ``(N,)`` frequency weights (None = ones).
        reg_covar: covariance floor [units^2].
        background: :class:`UniformBackground` with scalar leaves, or None.

    Returns:
        ``(next_params, next_background, log_likelihood_at_params, ok)``.
    """
    return make_em_update_1d(x, weights, reg_covar)(params, background)


def make_em_step_1d(x: Array, reg_covar: Array | float = 0.0, chunk: int | None = None):
    """The fused 1-D step without weights or background: ``step(params) -> (next, ll, ok)``."""
    update = make_em_update_1d(x, None, reg_covar, chunk)

    def step(params):
        new, _, ll, ok = update(params, None)
        return new, ll, ok

    return step


def em_step_1d(params: MixtureParams, x: Array, reg_covar: Array | float = 0.0):
    """One fused EM iteration for ``D = 1`` without a background: ``(next, ll, ok)``."""
    return make_em_step_1d(x, reg_covar)(params)


# ----------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------


def iterate(step, state0, *, max_iter: int, tol: float) -> EMResult:
    """Run ``step`` until the objective increase is below ``tol`` or ``max_iter`` M-steps.

    This is the loop of Algorithms 5 and 7 as a ``lax.while_loop``.  ``step(state)`` returns
    ``(next_state, objective_at_state, ok)`` for any pytree ``state``: a :class:`MixtureParams`,
    or ``(MixtureParams, UniformBackground | None)`` (then the result carries the background).
    Iteration j evaluates the objective l_j at the current state, and stops with it when
    ``l_j - l_{j-1} < tol`` (j >= 1), when ``j == max_iter``, or when ``ok`` is false (then the
    previous state is returned and ``EMResult.ok`` is false).  The returned objective is exactly
    that of the returned state.

    Args:
        step: fused E+M step, see above.
        state0: initial state.
        max_iter: cap on the number of M-steps (static).
        tol: threshold on the signed increase (``-inf`` never stops early).
    """
    state = lax.while_loop(lambda st: ~st[-1], _loop_body(step, max_iter, tol),
                           _loop_start(state0, max_iter))
    return _loop_result(state)


def _loop_start(theta0, max_iter: int):
    """The loop state of :func:`iterate` before its first iteration."""
    dtype = jax.tree.leaves(theta0)[0].dtype
    return (theta0, theta0, jnp.array(-jnp.inf, dtype), jnp.array(0),
            jnp.full((max_iter + 1,), jnp.nan, dtype=dtype), jnp.array(False), jnp.array(True),
            jnp.array(False))


def _loop_body(step, max_iter: int, tol: float):
    """One iteration of :func:`iterate` on its state (the last entry: done)."""

    def body(state):
        theta, prev_theta, prev_obj, j, trace, _, _, _ = state
        nxt, obj, ok = step(theta)
        ok = ok & jnp.isfinite(obj)
        trace = trace.at[j].set(jnp.where(ok, obj, jnp.nan))
        conv = (j >= 1) & (obj - prev_obj < tol)
        done = conv | (j >= max_iter) | ~ok
        # on a failed step keep the previous (finite) state and objective
        out_theta = jax.tree.map(lambda a, b: jnp.where(ok, a, b), theta, prev_theta)
        out_obj = jnp.where(ok, obj, prev_obj)
        new_theta = jax.tree.map(lambda a, b: jnp.where(done, a, b), out_theta, nxt)
        keep = jnp.where(done, out_obj, obj)
        return (new_theta, theta, keep, jnp.where(done, j, j + 1), trace, conv & ok, ok, done)

    return body


def _loop_result(state) -> EMResult:
    """The :class:`EMResult` of a finished :func:`iterate` state (batch axes allowed)."""
    theta, _, obj, j, trace, conv, ok, _ = state
    j = jnp.where(ok, j, jnp.maximum(j - 1, 0))
    if isinstance(theta, MixtureParams):
        return EMResult(theta, obj, j, conv, ok, trace)
    params, background = theta
    return EMResult(params, obj, j, conv, ok, trace, background)


POOL_STAGES = 8
"""The work queue's slots shrink by this factor once its queue is empty (:func:`iterate_pool`)."""


def iterate_pool(step, data, theta0, problem_data, *, max_iter: int, tol: float,
                 pool: int | None = None, tail: int = 16, states0=None, limit=None,
                 count=None) -> EMResult:
    """:func:`iterate` for P problems through a work queue of ``pool`` slots [N-43].

    ``jax.vmap(iterate)`` runs every problem of a batch until the slowest one stops.  Here
    ``pool`` slots iterate side by side; when a slot's problem stops (the rule of
    :func:`iterate`: converged, ``max_iter`` or a failed step) its result is written out and
    the next problem of the queue (in index order) is loaded into the slot.  Once the queue is
    empty and at most ``pool / 8`` problems still run, those move into a batch of ``pool / 8``
    slots, then ``pool / 64`` ..., down to ``tail``, so the stragglers do not pay for idle
    slots.  Every problem runs exactly the iterations of :func:`iterate` from its start (the
    results equal ``jax.vmap(iterate)``'s; tested).

    Args:
        step: ``step(data_i, theta) -> (next_theta, objective_at_theta, ok)`` (pure), the
            fused E+M step of one problem on its data.
        data: pytree with a leading axis of G data sets (e.g. groups; :class:`Data1D` or
            ``(x, weights)``).
        theta0: pytree of starts with a leading axis P.
        problem_data: ``(P,)`` int, the data set of each problem.
        max_iter, tol: as :func:`iterate` (static max_iter); ``tol`` may also be ``(G,)``, one
            threshold per data set.
        pool: number of slots (static; default P, i.e. no queue: each problem has its slot and
            only the tail stages apply).
        tail: the smallest batch of stragglers (static).
        states0: instead of ``theta0`` (then None), the problems' loop states to run from
            (leading axis P), e.g. finished runs to continue (:func:`resume`'s states); a
            state that is already finished (:func:`_resume_state` where not active) is
            returned as it is, at the cost of one slot for one iteration.
        limit: the iteration cap of this run (traced; default ``max_iter``, which is at least
            ``limit`` and sizes the traces): one program runs the screening (``limit`` the
            screen's iterations) and the continuations (``max_iter``) through the same loop
            (:func:`toapos.inference.batched.fit_em_batch`, [N-59]).
        count: the number of problems queued (traced; default P): only the first ``count``
            run, the others are returned as ``states0``/``theta0`` have them (so a loop can
            run P problems once and then the first G < P of a new set, [N-59]).

    Returns:
        :class:`EMResult` with a leading axis P (problem order).
    """
    num = int(problem_data.shape[0])
    slots = num if pool is None else max(1, min(int(pool), num))
    take = lambda tree, i: jax.tree.map(lambda a: a[i], tree)  # noqa: E731
    if states0 is None:
        states0 = jax.vmap(lambda th: _loop_start(th, max_iter))(theta0)
    tols = jnp.broadcast_to(jnp.asarray(tol), (jax.tree.leaves(data)[0].shape[0],))
    cap = max_iter if limit is None else limit
    queued = num if count is None else jnp.minimum(count, num)
    # the queue moves states as a few (rows, columns) arrays, one per dtype, not as the ~16
    # leaves of a loop state: its selects, gathers and scatters compile once per array
    pack, unpack, done_of = _state_packing(states0)
    body = jax.vmap(lambda d, t, st: _loop_body(lambda th: step(d, th), cap, t)(st))
    packed0 = pack(states0)

    def select(mask, a, b):
        return tuple(jnp.where(mask[:, None], u, v) for u, v in zip(a, b, strict=True))

    def advance(carry):
        slot, state, nxt, out = carry
        running = ~done_of(state)
        group = problem_data[jnp.minimum(slot, num - 1)]
        state = select(running, pack(body(take(data, group), tols[group], unpack(state))),
                       state)
        fin = (slot < num) & done_of(state)  # also a state loaded finished (states0, [N-75])
        out = tuple(o.at[jnp.where(fin, slot, num)].set(n, mode="drop")
                    for o, n in zip(out, state, strict=True))
        pos = nxt + jnp.cumsum(fin) - 1
        refill = fin & (pos < queued)
        slot = jnp.where(fin, jnp.where(refill, pos, num), slot)
        state = select(refill, take(packed0, jnp.clip(pos, 0, num - 1)), state)
        return slot, state, jnp.minimum(nxt + jnp.sum(fin), queued), out

    slot = jnp.arange(slots)
    state = take(states0, slot)
    if count is not None:  # slots beyond the queue start empty: finished, writing nowhere
        slot = jnp.where(slot < queued, slot, num)
        state = state[:-1] + (state[-1] | (slot == num),)
    state = pack(state)
    out = packed0
    nxt = jnp.minimum(slots, queued)
    sizes = [slots]
    while sizes[-1] // POOL_STAGES >= max(1, tail):
        sizes.append(sizes[-1] // POOL_STAGES)
    for i, size in enumerate(sizes):
        if size < slot.shape[0]:  # the running slots (first by a stable sort) into ``size``
            keep = jnp.argsort(done_of(state), stable=True)[:size]
            slot, state = slot[keep], take(state, keep)
        until = sizes[i + 1] if i + 1 < len(sizes) else 0
        slot, state, nxt, out = lax.while_loop(
            lambda c, until=until: (c[2] < queued) | (jnp.sum(~done_of(c[1])) > until),
            advance, (slot, state, nxt, out))
    return _loop_result(unpack(out))


def _state_packing(states):
    """``(pack, unpack, done)`` for loop states with a leading axis (:func:`_loop_start`'s,
    batched): ``pack`` lays every leaf of a dtype side by side in one ``(n, columns)`` array
    (a tuple, one per dtype), ``unpack`` restores the tree (exactly: no arithmetic), ``done``
    is the packed states' last entry (the done flags)."""
    leaves, treedef = jax.tree.flatten(states)
    kinds = list(dict.fromkeys(jnp.dtype(a.dtype) for a in leaves))
    layout, width = [], dict.fromkeys(kinds, 0)
    for a in leaves:  # (which array, first column, trailing shape) of each leaf
        kind, size = kinds.index(jnp.dtype(a.dtype)), int(np.prod(a.shape[1:], dtype=int))
        layout.append((kind, width[kinds[kind]], a.shape[1:], size))
        width[kinds[kind]] += size
    done_kind, done_col = layout[-1][0], layout[-1][1]

    def pack(tree):
        parts = [[] for _ in kinds]
        for (kind, _, _, _), a in zip(layout, jax.tree.leaves(tree), strict=True):
            parts[kind].append(a.reshape(a.shape[0], -1))
        return tuple(p[0] if len(p) == 1 else jnp.concatenate(p, axis=1) for p in parts)

    def unpack(arrays):
        return jax.tree.unflatten(treedef, [
            arrays[kind][:, col:col + size].reshape((arrays[kind].shape[0],) + shape)
            for kind, col, shape, size in layout])

    return pack, unpack, lambda arrays: arrays[done_kind][:, done_col]


def trajectory(step, params0: MixtureParams, num_iter: int):
    """Apply ``step`` exactly ``num_iter`` times with ``lax.scan``; record every iterate.

    Returns:
        ``(params_history, objective_history)`` with leading axis ``num_iter + 1``: the parameters
        psi_0..psi_num_iter and the objective at each (for the thesis's Figs. 6.3-6.4).
    """

    def body(params, _):
        nxt, obj, _ = step(params)
        return nxt, (params, obj)

    last, (hist, objs) = lax.scan(body, params0, None, length=num_iter)
    _, last_obj, _ = step(last)
    hist = jax.tree.map(lambda h, a: jnp.concatenate([h, a[None]]), hist, last)
    return hist, jnp.concatenate([objs, last_obj[None]])


def _as_step(update):
    """Turn ``update(params, background) -> (p, b, obj, ok)`` into an :func:`iterate` step."""

    def step(theta):
        params, background = theta
        p, b, obj, ok = update(params, background)
        return (p, b), obj, ok

    return step


def run_em(
    x: Array,
    params0: MixtureParams,
    *,
    max_iter: int = 100,
    tol: float = THESIS_TOL,
    reg_covar: Array | float = 0.0,
    weights: Array | None = None,
    background: UniformBackground | None = None,
) -> EMResult:
    """Algorithm 5 from ``params0`` (pure; jit and vmap over data sets and restarts).

    Args:
        x: ``(N,)`` or ``(N, D)`` data [units].
        params0: initial mixture (K components, dimension D).
        max_iter: iteration cap (thesis: 100).
        tol: stopping threshold on the log-likelihood increase (thesis: exp(-6) [A-28]).
        reg_covar: diagonal covariance floor [units^2].
        weights: ``(N,)`` frequency weights (None = ones; see the module docstring).
        background: initial :class:`UniformBackground` (its weight is fitted, its range kept),
            or None.

    Returns:
        :class:`EMResult` (``background`` set when one was given).

    Example:
        >>> res = run_em(x, init_thesis_random(key, x, 2))       # doctest: +SKIP
    """
    return iterate(_em_step(_as_2d(x), weights, reg_covar), (params0, background),
                   max_iter=max_iter, tol=tol)


def _em_step(x: Array, weights: Array | None, reg_covar):
    """The EM iteration on ``(N, D)`` data as :func:`iterate`'s step: the fused 1-D pass
    [N-42] for D = 1, :func:`em_update` otherwise."""
    if x.shape[1] == 1:
        return _as_step(make_em_update_1d(x, weights, reg_covar))

    def update(p, b):
        return em_update(p, x, weights, reg_covar, b)

    return _as_step(update)


# ----------------------------------------------------------------------------------------------
# Initialisation
# ----------------------------------------------------------------------------------------------


def init_thesis_random(key: Array, x: Array, num_components: int,
                       weights: Array | None = None) -> MixtureParams:
    """The thesis's random start [A-27] (thesis Sec. 6.2.1).

    ``mu_0^(k) = u_k * max_n x_n`` per dimension with ``u_k ~ U(0, 1)^D``;
    ``Sigma_0^(k) = max_{n,d} |x_nd| * I``; ``pi_0`` uniform [A-27].  Maxima over the rows with
    positive weight.

    Args:
        key: PRNG key.
        x: ``(N, D)`` or ``(N,)`` data.
        num_components: K.
        weights: ``(N,)`` weights; rows with weight 0 are ignored (None = all rows).
    """
    x = _as_2d(x)
    d = x.shape[1]
    pos = (_row_weights(x, weights) > 0)[:, None]
    u = jax.random.uniform(key, (num_components, d), dtype=x.dtype)
    means = u * jnp.max(jnp.where(pos, x, -jnp.inf), axis=0)
    scale = jnp.max(jnp.where(pos, jnp.abs(x), 0.0))
    covs = jnp.broadcast_to(scale * jnp.eye(d, dtype=x.dtype), (num_components, d, d))
    weights0 = jnp.full((num_components,), 1.0 / num_components, dtype=x.dtype)
    return MixtureParams(weights0, means, covs)


def init_kmeans_plus_plus(key: Array, x: Array, num_components: int,
                          weights: Array | None = None) -> MixtureParams:
    """k-means++ seeding, hard assignment to the nearest seed, then one (weighted) M-step.

    Seeds: the first with probability proportional to the row weight, each next proportional to
    weight x squared distance to the nearest seed so far (zero-weight rows are never seeds).
    Each component's covariance is that of its points plus 1e-3 times the data covariance (so a
    one-point cluster does not start collapsed); weights are the cluster fractions (floored at
    one row's share, renormalised).
    """
    x = _as_2d(x)
    _, d = x.shape
    w = _row_weights(x, weights)
    log_w = jnp.log(w)
    keys = jax.random.split(key, num_components)
    first = x[jax.random.categorical(keys[0], log_w)]
    centres = jnp.zeros((num_components, d), x.dtype).at[0].set(first)
    d2 = jnp.sum((x - first) ** 2, axis=1)
    for k in range(1, num_components):  # static K
        logits = log_w + jnp.log(jnp.maximum(d2, 0.0))  # chosen points have d2 = 0 -> never again
        idx = jax.random.categorical(keys[k], jnp.where(jnp.any((d2 > 0) & (w > 0)), logits,
                                                        log_w))
        centres = centres.at[k].set(x[idx])
        d2 = jnp.minimum(d2, jnp.sum((x - x[idx]) ** 2, axis=1))
    dist = jnp.sum((x[:, None, :] - centres[None]) ** 2, axis=2)
    resp = jax.nn.one_hot(jnp.argmin(dist, axis=1), num_components, dtype=x.dtype)
    total = jnp.sum(w)
    mean = (w @ x) / total
    data_cov = ((w[:, None] * (x - mean)).T @ (x - mean)) / total
    params = m_step(x, resp, 0.0, w)
    covs = params.covariances + 1e-3 * data_cov
    floor = jnp.min(jnp.where(w > 0, w, jnp.inf)) / total
    weights0 = jnp.maximum(params.weights, floor)
    return MixtureParams(weights0 / jnp.sum(weights0), params.means, covs)


_INITS = {"kmeans++": init_kmeans_plus_plus, "random": init_thesis_random}


def _init_batch(key: Array, x: Array, num_components: int, num_restarts: int, init: str,
                weights: Array | None = None):
    """Initial parameters for every restart, leading axis ``num_restarts``.

    ``init`` is ``"kmeans++"``, ``"random"`` (thesis [A-27]) or ``"mixed"`` (even restarts
    k-means++, odd ones random; restart 0 is k-means++).  ``weights`` (zero = ignore the row)
    restrict where starts are drawn.
    """
    keys = jax.random.split(key, num_restarts)
    if init in _INITS:
        return jax.vmap(lambda k: _INITS[init](k, x, num_components, weights))(keys)
    if init != "mixed":
        raise ValueError(f"init must be 'kmeans++', 'random' or 'mixed', got {init!r}")
    kpp = jax.vmap(lambda k: init_kmeans_plus_plus(k, x, num_components, weights))(keys)
    rnd = jax.vmap(lambda k: init_thesis_random(k, x, num_components, weights))(keys)
    even = (jnp.arange(num_restarts) % 2) == 0

    def pick(a, b):
        return jnp.where(even.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, kpp, rnd)


def init_weights(x: Array, weights: Array | None, background) -> Array | None:
    """Weights of the starts: without a background all rows; with one, gross outliers excluded.

    Starts drawn on a counter wrap at 3e5 m would place Gaussian components there; the
    background is what models those rows [N-36].
    """
    if background is None:
        return weights
    w = _row_weights(_as_2d(x), weights)
    return jnp.where(gross_outliers(x, w), 0.0, w)


def select_best(results: EMResult) -> tuple[EMResult, Array]:
    """Pick the restart with the highest finite objective from a batched :class:`EMResult`.

    Returns:
        ``(best, index)``.
    """
    score = jnp.where(results.ok & jnp.isfinite(results.objective), results.objective, -jnp.inf)
    idx = jnp.argmax(score)
    return jax.tree.map(lambda a: a[idx], results), idx


def settle_background(res: EMResult, x: Array, weights: Array | None = None) -> EMResult:
    """Set the background weight to 0 where the likelihood's maximum over w0 lies there [N-45].

    For fixed Gaussian components ``g`` the log-likelihood
    ``l(w0) = sum_n w_n log((1 - w0) g(x_n) + w0 u(x_n))`` is concave in w0, with
    ``l'(0) = sum_n w_n u(x_n) / g(x_n) - sum_n w_n``.  When ``l'(0) <= 0`` its maximum over
    [0, 1) is at w0 = 0: the result gets w0 = 0 and the objective ``l(0)`` (at least the old
    one); the Gaussian parameters stay.  EM itself only lets w0 decay slowly there (the
    likelihood is flat in w0 near 0), so on data without outliers its stopping rule fires with
    w0 still near its start.  A result without a background, or with ``l'(0) > 0``, is
    returned unchanged.  Pure; vmap over restarts and groups.

    Args:
        res: one :class:`EMResult` (no batch axis).
        x: ``(N,)`` or ``(N, D)`` its data; weights: ``(N,)`` (None = ones; 0 = padding).
    """
    if res.background is None:
        return res
    x2 = _as_2d(x)
    w = _row_weights(x2, weights)
    log_g = logsumexp(component_log_probs(res.params, x2), axis=1)
    log_u = _background_log_prob_rows(res.background._replace(
        weight=jnp.ones_like(res.background.weight)), x2)
    slope = _weighted_sum(w, jnp.exp(log_u - log_g)) - jnp.sum(w)
    drop = (slope <= 0) & (res.background.weight > 0) & res.ok
    background = res.background._replace(
        weight=jnp.where(drop, jnp.zeros_like(res.background.weight), res.background.weight))
    return res._replace(background=background,
                        objective=jnp.where(drop, _weighted_sum(w, log_g), res.objective))


BACKGROUND_NEWTON_STEPS = 30
"""Safeguarded Newton steps of :func:`maximise_background_weight` (converges in < 10)."""


def maximise_background_weight(res: EMResult, x: Array, weights: Array | None = None) -> EMResult:
    """Set the background weight to the likelihood's maximum over w0, the Gaussians fixed [N-75].

    ``l(w0) = sum_n w_n log((1 - w0) g(x_n) + w0 u(x_n))`` is concave in w0 with
    ``l'(w0) = sum_n w_n / (t_n + w0)``, ``t_n = 1 / (u(x_n)/g(x_n) - 1)``.  Where ``l'(0) <= 0``
    the maximum is w0 = 0 (:func:`settle_background`, [N-45]); else the root of ``l'`` in
    (0, 1), found by :data:`BACKGROUND_NEWTON_STEPS` Newton steps kept inside a bracket
    (bisection where a step leaves it).  EM approaches that maximum slowly (the likelihood is
    flat in w0 near it), so its stopping rule fires with w0 still near its start.  The result
    gets the maximising w0 and the objective ``l`` there (at least the old one); the Gaussian
    parameters stay.  A result without a background, or not ``ok``, is returned unchanged.
    Pure; vmap over restarts and groups.
    """
    if res.background is None:
        return res
    x2 = _as_2d(x)
    w = _row_weights(x2, weights)
    pos = w > 0
    log_g = logsumexp(component_log_probs(res.params, x2), axis=1)
    log_u = _background_log_prob_rows(res.background._replace(
        weight=jnp.ones_like(res.background.weight)), x2)
    t = 1.0 / jnp.expm1(jnp.where(pos, log_u - log_g, 0.0))  # +-inf where u = g (term 0)
    wt = jnp.where(pos, w, 0.0)

    def slope(w0):
        return jnp.sum(jnp.where(pos, wt / (t + w0), 0.0))

    def newton(_, state):
        w0, lo, hi = state
        d = t + w0
        f = jnp.sum(jnp.where(pos, wt / d, 0.0))
        df = -jnp.sum(jnp.where(pos, wt / (d * d), 0.0))
        lo, hi = jnp.where(f > 0, w0, lo), jnp.where(f > 0, hi, w0)
        step = w0 - f / df
        inside = (step > lo) & (step < hi) & jnp.isfinite(step)
        return jnp.where(inside, step, 0.5 * (lo + hi)), lo, hi

    dtype = res.objective.dtype
    w_start = jnp.clip(res.background.weight, 1e-12, 1.0 - 1e-12).astype(dtype)
    one = jnp.asarray(1.0 - jnp.finfo(dtype).eps, dtype)
    w_star, _, _ = lax.fori_loop(0, BACKGROUND_NEWTON_STEPS, newton,
                                 (w_start, jnp.zeros((), dtype), one))
    w_star = jnp.where(slope(jnp.zeros((), dtype)) > 0, w_star, 0.0)
    log_p = jnp.where(w_star > 0, jnp.logaddexp(jnp.log1p(-w_star) + log_g,
                                                jnp.log(w_star) + log_u), log_g)
    objective = _weighted_sum(w, log_p)
    use = (res.ok & (res.background.weight > 0) & jnp.isfinite(objective)
           & (objective >= res.objective))
    background = res.background._replace(weight=jnp.where(use, w_star, res.background.weight))
    return res._replace(background=background,
                        objective=jnp.where(use, objective, res.objective))


def refit_starts(res: EMResult, x: Array, weights: Array | None = None, *,
                 max_iter: int) -> tuple[EMResult, Array]:
    """The two states :func:`refit_settled` continues EM from, and where it does [N-75].

    ``[0]``: ``res`` with its background weight at the maximum for its Gaussians
    (:func:`maximise_background_weight`), continued where that moved the weight; ``[1]``:
    ``res`` with the background dropped (w0 = 0, objective the Gaussians' log-likelihood),
    continued where ``[0]`` keeps a background that explains less than one row (w0 N < 1).
    Both only where ``res`` is ``ok`` and iterations are left.

    Returns:
        ``(starts, active)``: an :class:`EMResult` with a leading axis 2 and ``(2,)`` bool.
    """
    settled = maximise_background_weight(res, x, weights)
    if res.background is None:
        return jax.tree.map(lambda a: jnp.stack([a, a]), settled), jnp.zeros(2, bool)
    x2 = _as_2d(x)
    w = _row_weights(x2, weights)
    zero = jnp.zeros_like(res.background.weight)
    dropped = res._replace(
        background=res.background._replace(weight=zero),
        objective=_weighted_sum(w, logsumexp(component_log_probs(res.params, x2), axis=1)))
    left = res.ok & (res.num_iterations < max_iter)
    # (b) only where the background explains less than one row: elsewhere (real outliers) the
    # Gaussians alone cannot come close, and their EM would run long for nothing
    faint = settled.background.weight * jnp.sum(w) < 1.0
    active = jnp.stack([left & (settled.background.weight != res.background.weight),
                        left & (settled.background.weight > 0) & faint])
    return jax.tree.map(lambda a, b: jnp.stack([a, b]), settled, dropped), active


def resume(step, res: EMResult, active: Array, *, max_iter: int, tol) -> EMResult:
    """:func:`iterate` continued from the finished run ``res`` where ``active`` (else ``res``).

    The continuation is the loop of :func:`iterate` from ``res``'s state, iteration count and
    trace (``max_iter`` in all, the same ``tol``); the objective at that state is evaluated again
    (and replaces the trace's entry).  Pure; vmap over runs."""
    state = lax.while_loop(lambda st: ~st[-1], _loop_body(step, max_iter, tol),
                           _resume_state(res, active))
    out = _loop_result(state)
    return jax.tree.map(lambda a, b: jnp.where(active, a, b), out, res)


def refit_settled(res: EMResult, x: Array, weights: Array | None = None, *, max_iter: int,
                  tol, reg_covar: Array | float = 0.0) -> EMResult:
    """A finished run with a background, finished [N-75]: EM continued from two states, the
    better kept (two loops after the run's; the fitters run the same in the run's own loop,
    :func:`refit_phases`, and the tests take this as their reference).

    EM approaches the background weight's maximum slowly (the likelihood is flat in w0 near
    it), so on data without outliers its stopping rule fires with w0 near its start of 0.1 %
    and the Gaussians fitted beside it -- on separated 200-row cells 0.0005-0.0014 nats below
    the maximum of the Gaussians alone (scikit-learn's).  From :func:`refit_starts`: (a) w0 at
    its maximum for those Gaussians (:func:`maximise_background_weight`; 0 where
    :func:`settle_background` drops it [N-45]) and (b) w0 = 0, EM continues (:func:`resume`;
    same ``tol``, ``max_iter`` in all; w0 = 0 is a fixed point of the update, so (b) fits the K
    Gaussians alone), and the higher log-likelihood is kept: at least the Gaussians' own
    maximum as EM reaches it, and at least ``res``'s.  Pure; vmap over runs and data sets.

    Args:
        res: one finished :class:`EMResult` (no batch axis), its trace ``(max_iter + 1,)``.
        x: ``(N,)`` or ``(N, D)`` its data; weights: ``(N,)`` (None = ones; 0 = padding).
        max_iter, tol, reg_covar: those of the run (``tol`` the threshold, e.g.
            :func:`stopping_tol`'s).
    """
    if res.background is None:
        return res
    starts, active = refit_starts(res, x, weights, max_iter=max_iter)
    step = _em_step(_as_2d(x), weights, reg_covar)
    runs = jax.vmap(lambda r, a: resume(step, r, a, max_iter=max_iter, tol=tol))(starts, active)
    return select_best(runs)[0]


def _resume_state(res: EMResult, active: Array):
    """The loop state of :func:`iterate` that continues the finished run ``res`` where
    ``active`` -- its state, iteration count and trace, the stopping rule re-armed (the previous
    objective -inf, so at least one more M-step) -- and, where not, is finished already: its
    :func:`_loop_result` is ``res`` itself, and a loop runs no iteration for it."""
    theta = (res.params, res.background)
    dtype = res.objective.dtype
    prev = jnp.where(active, -jnp.inf, res.objective).astype(dtype)
    # _loop_result takes one from the count of a failed run (its last step not made)
    j = jnp.where(active | res.ok, res.num_iterations, res.num_iterations + 1)
    conv = jnp.where(active, jnp.zeros_like(res.converged), res.converged)
    ok = jnp.where(active, jnp.ones_like(res.ok), res.ok)
    return (theta, theta, prev, j, res.objective_trace, conv, ok, ~active)


def padded_trace(res: EMResult, max_iter: int) -> EMResult:
    """``res`` with its objective trace padded with NaN to ``max_iter + 1`` entries (a
    screened run's, [N-59]), so that the loop of ``max_iter`` iterations can continue it."""
    trace = jnp.full(res.objective_trace.shape[:-1] + (max_iter + 1,), jnp.nan,
                     res.objective.dtype)
    return res._replace(objective_trace=trace.at[..., :res.objective_trace.shape[-1]].set(
        res.objective_trace))


def refit_phases(run, states0, settle, pick) -> EMResult:
    """EM and its continuations after the background is settled, in one loop [N-75].

    The three phases of :func:`refit_settled` run one after another through the same
    ``run`` -- so a program compiles its EM loop (and step) once, not once for the main run
    and again for the continuations: phase 0 runs ``states0`` to the stopping rule; from its
    result ``settle`` gives the two starts (a) and (b) and where each continues
    (:func:`refit_starts`); phase 1 continues (a), phase 2 (b) (a start not continued is a
    finished state, :func:`_resume_state`: no iteration); ``pick`` keeps the better of the
    two.  The phases are a ``lax.fori_loop`` over 3 whose body calls ``run`` once and then
    either settles (phase 0) or keeps the result (a ``lax.cond`` on the unbatched phase), so
    under ``vmap`` the settling step runs once, not at every iteration.  The
    result equals :func:`refit_settled` of phase 0's result (tested).

    Args:
        run: loop states (any leading batch axes) -> their finished :class:`EMResult`
            (:func:`iterate`'s loop, or :func:`iterate_pool`).
        states0: the loop states of phase 0.
        settle: finished result -> ``(starts, active)`` with a leading axis 2 (the two starts
            of :func:`refit_starts`, their batch axes after it).
        pick: ``(2, ...)`` results -> the better of each pair (:func:`select_best`).
    """
    like = _loop_result(states0)
    stack2 = lambda a: jnp.stack([a, a])  # noqa: E731
    take = lambda tree, k: jax.tree.map(lambda a: a[k], tree)  # noqa: E731
    pairs = jax.tree.map(stack2, like)
    carry0 = (states0, pairs, jnp.zeros((2,) + like.ok.shape, bool), pairs)

    def phase(i, carry):
        states, starts, active, results = carry
        out = run(states)

        def settled():
            s, a = settle(out)
            return _resume_state(take(s, 0), a[0]), s, a, results

        def kept():  # phase 1 or 2's result; (b) next (unused after phase 2)
            results_k = jax.tree.map(lambda r, v: lax.dynamic_update_index_in_dim(
                r, v, i - 1, 0), results, out)
            return _resume_state(take(starts, 1), active[1]), starts, active, results_k

        return lax.cond(i == 0, settled, kept)

    results = lax.fori_loop(0, 3, phase, carry0)[3]
    return pick(results)


def screened_phases(run, states0, num_groups: int, *, screen_iter: int, max_iter: int,
                    settle=None, pick=None) -> tuple[EMResult, Array]:
    """Restart screening [N-59] and the leaders' EM with its continuations [N-75] through one
    loop, so a program compiles its EM loop (a work queue's stages and the step) once.

    ``states0`` holds R loop states per group, group-major (problem ``g * R + r``).  Phase 0
    runs every problem ``screen_iter`` iterations; each group's best (:func:`select_best`)
    continues (:func:`_resume_state`: its state, count and trace) as one of G problems in the
    first G places of the same P = G * R states (the others are not queued), ``max_iter`` in
    all; with ``settle``/``pick`` that run is phase 0 of :func:`refit_phases` and phases 2-3
    continue its starts (a) and (b).  The phases are a ``lax.fori_loop`` whose body calls
    ``run`` once and then, under a ``lax.switch`` on the (unbatched) phase, makes the next
    phase's states.  The fits are those of the screening run and :func:`refit_phases` of the
    leaders run one after another, bit for bit (tests/test_batched_phases.py; and
    ``fit_em_batch`` against ``fit_mixture`` per group).

    Args:
        run: ``run(states, of, limit, count)`` -> the finished :class:`EMResult` of the first
            ``count`` of the P states (the others as given), problem ``p`` on data set
            ``of[p]``, at most ``limit`` iterations (:func:`iterate_pool`'s ``limit`` and
            ``count``).
        states0: P loop states (traces of ``max_iter + 1``).
        num_groups: G (P a multiple of it).
        screen_iter, max_iter: the screen's and the whole run's iteration caps.
        settle, pick: as :func:`refit_phases` (on G leaders), or None (no background: the
            leaders' run is the result).

    Returns:
        ``(best, objectives)``: ``(G,)`` best runs and ``(G, R)`` the screened runs'
        objectives, each group's best replaced by its final one.
    """
    num = jax.tree.leaves(states0)[0].shape[0]
    r = num // num_groups
    take = lambda tree, i: jax.tree.map(lambda a: a[i], tree)  # noqa: E731
    lead = jnp.arange(num_groups)
    like = take(_loop_result(states0), lead)
    pairs = jax.tree.map(lambda a: jnp.stack([a, a]), like)
    screened_of = jnp.repeat(lead, r)  # phase 0's problems; then the G leaders in front
    leaders_of = jnp.zeros_like(screened_of).at[:num_groups].set(lead)
    carry0 = (states0, {"objectives": jnp.zeros((num_groups, r), like.objective.dtype),
                        "index": jnp.zeros((num_groups,), jnp.argmax(jnp.zeros(2)).dtype),
                        "starts": pairs, "active": jnp.zeros((2, num_groups), bool),
                        "results": pairs})

    def phase(i, carry):
        states, kept = carry
        first_phase = i == 0
        out = run(states, jnp.where(first_phase, screened_of, leaders_of),
                  jnp.where(first_phase, screen_iter, max_iter),
                  jnp.where(first_phase, num, num_groups))
        leaders = take(out, lead)

        # each branch: the G runs the next phase continues (and where), and what it keeps
        def screened():  # the best start of each group continues, max_iter in all
            first = jax.tree.map(lambda a: a.reshape((num_groups, r) + a.shape[1:]), out)
            top, idx = jax.vmap(select_best)(first)
            return top, top.ok & ~top.converged, {**kept, "objectives": first.objective,
                                                  "index": idx}

        def main():  # the leaders' run: the result, or settled into its starts (a), (b)
            if settle is None:
                return leaders, jnp.zeros_like(leaders.ok), {
                    **kept, "results": jax.tree.map(lambda p, v: p.at[0].set(v),
                                                    kept["results"], leaders)}
            starts, active = settle(leaders)
            return take(starts, 0), active[0], {**kept, "starts": starts, "active": active}

        def continued():  # start (a) (phase 2) or (b) (phase 3) finished; (b) next
            results = jax.tree.map(lambda p, v: lax.dynamic_update_index_in_dim(
                p, v, i - 2, 0), kept["results"], leaders)
            return take(kept["starts"], 1), kept["active"][1], {**kept, "results": results}

        branches = [screened, main] + ([] if settle is None else [continued])
        res, active, kept = lax.switch(jnp.minimum(i, len(branches) - 1), branches)
        nxt = jax.vmap(_resume_state)(res, active)
        return jax.tree.map(lambda a, b: a.at[:num_groups].set(b), states, nxt), kept

    kept = lax.fori_loop(0, 2 if settle is None else 4, phase, carry0)[1]
    best = take(kept["results"], 0) if settle is None else pick(kept["results"])
    return best, kept["objectives"].at[lead, kept["index"]].set(best.objective)


def settled_em(step, states0, x: Array, weights: Array | None = None, *, max_iter: int,
               tol) -> EMResult:
    """:func:`iterate`'s loop of one run from ``states0``, finished as :func:`refit_settled`
    finishes it, in one loop [N-75] (:func:`refit_phases`); without a background just the
    loop.  Pure; vmap over runs and data sets."""
    def run(states):
        return _loop_result(lax.while_loop(lambda st: ~st[-1], _loop_body(step, max_iter, tol),
                                           states))

    if states0[0][1] is None:
        return run(states0)
    return refit_phases(run, states0,
                        lambda res: refit_starts(res, x, weights, max_iter=max_iter),
                        lambda pairs: select_best(pairs)[0])


def fit_em(
    key: Array,
    x: Array,
    num_components: int,
    *,
    num_restarts: int = 4,
    init: str = "mixed",
    max_iter: int = 100,
    tol: float = THESIS_TOL,
    reg_covar: Array | float = 0.0,
    weights: Array | None = None,
    background: UniformBackground | None = None,
    row_tol: float = 0.0,
    screen_iter: int = 0,
) -> tuple[EMResult, EMResult]:
    """EM with restarts run in parallel (``vmap``); the best log-likelihood is kept.

    Pure and jittable with ``num_components``, ``num_restarts``, ``init``, ``max_iter`` static.

    Args:
        key: PRNG key for the initialisations.
        x: ``(N,)`` or ``(N, D)`` data.
        num_components: K.
        num_restarts: number of starts (>= 1).
        init: ``"mixed"`` (default), ``"kmeans++"`` or ``"random"`` (the thesis's, [A-27]).
        max_iter, tol, reg_covar: see :func:`run_em`.
        weights: ``(N,)`` frequency weights (None = ones; zero rows are padding).
        background: initial outlier background (e.g. :func:`default_background`), or None.
            With one, the starts ignore gross outliers (:func:`init_weights`).
        row_tol: per-row part of the threshold, ``max(tol, row_tol * N)`` (:func:`stopping_tol`,
            [N-57]; 0, the default here, is the thesis's rule).
        screen_iter: iterations after which only the best start continues
            (:func:`run_restarts`, [N-59]; 0, the default here: every start to the end).

    Returns:
        ``(best, all_restarts)``: the best :class:`EMResult` and the batched results.
    """
    x = _as_2d(x)
    inits = _init_batch(key, x, num_components, num_restarts, init,
                        init_weights(x, weights, background))
    tol = stopping_tol(tol, row_tol, jnp.sum(_row_weights(x, weights)))
    return run_restarts(x, inits, max_iter=max_iter, tol=tol, reg_covar=reg_covar,
                        weights=weights, background=background, screen_iter=screen_iter)


def run_restarts(x: Array, inits: MixtureParams, *, max_iter: int, tol, reg_covar=0.0,
                 weights: Array | None = None, background: UniformBackground | None = None,
                 screen_iter: int = 0) -> tuple[EMResult, EMResult]:
    """EM from every start (leading axis R of ``inits``); the best log-likelihood is kept.

    ``screen_iter = 0``: every start runs to the stopping rule.  ``screen_iter = s > 0`` [N-59]:
    every start runs ``s`` iterations, and only the best of them continues, exactly as it would
    have run on (:func:`join_screened`: the same states and the same stopping rule, ``max_iter``
    in all), so the result is the full-restart one whenever the best start after ``s``
    iterations is the best at the end.  Pure; ``max_iter``, ``screen_iter`` static.

    Returns:
        ``(best, runs)``: the best :class:`EMResult` (background settled, [N-45]) and the
        batched runs (with screening: after ``s`` iterations, the best's ``objective`` its final
        one).
    """
    step = _em_step(x, weights, reg_covar)

    def finish(states):  # to the end, the background settled and EM continued [N-75]
        return settled_em(step, states, x, weights, max_iter=max_iter, tol=tol)

    if screen_iter <= 0 or screen_iter >= max_iter or inits.weights.shape[0] == 1:
        runs = jax.vmap(lambda p: finish(_loop_start((p, background), max_iter)))(inits)
        best, _ = select_best(runs)
        return best, runs
    first = jax.vmap(lambda p: run_em(x, p, max_iter=screen_iter, tol=tol, reg_covar=reg_covar,
                                      weights=weights, background=background))(inits)
    top, idx = select_best(first)
    # the leader continues in the same loop as its continuations (join_screened's run)
    best = finish(_resume_state(padded_trace(top, max_iter), top.ok & ~top.converged))
    return best, first._replace(objective=first.objective.at[idx].set(best.objective))


def join_screened(first: EMResult, rest: EMResult, max_iter: int) -> EMResult:
    """One run from a screened run ``first`` and its continuation ``rest`` [N-59].

    ``rest`` started at ``first``'s final state (whose objective is its first trace entry), so
    the pair is the uninterrupted run: iterations add up and the traces join.  A ``first`` that
    already stopped (converged or failed) is returned as it is, its trace padded to
    ``max_iter + 1``.  Pure (vmap over groups).
    """
    done = first.converged | ~first.ok
    n0 = first.num_iterations
    trace = jnp.full((max_iter + 1,), jnp.nan, first.objective.dtype)
    trace = trace.at[:first.objective_trace.shape[0]].set(first.objective_trace)
    tail = rest.objective_trace[1:]
    joined = trace.at[n0 + 1 + jnp.arange(tail.shape[0])].set(tail, mode="drop")
    merged = rest._replace(num_iterations=n0 + rest.num_iterations, objective_trace=joined)
    first = first._replace(objective_trace=trace)
    return jax.tree.map(lambda a, b: jnp.where(done, a, b), first, merged)


# ----------------------------------------------------------------------------------------------
# Host-side convenience (behind toapos.fit_mixture)
# ----------------------------------------------------------------------------------------------

EM_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}
"""XLA options of the compiled EM programs (:func:`em_jit`) [N-74]: LLVM vectorises the
fused pass's loops with the CPU's 512-bit registers where it has them (AVX-512; XLA's default
prefers 256 bits).  CPUs without them, and other backends, compile as by default."""


def em_jit(fn, **kwargs):
    """``jax.jit(fn, **kwargs)`` compiled with :data:`EM_COMPILER_OPTIONS` [N-74]: the jit of
    the host fitters' EM programs, for callers that compile EM (e.g. ``run_em``) themselves."""
    return jax.jit(fn, compiler_options=EM_COMPILER_OPTIONS, **kwargs)


EXPORT_SUBDIR = "toapos-exported"
"""Subdirectory of JAX's compilation cache directory that holds the exported programs of
:func:`exported_call` [N-76]."""

_EXPORT_FORMAT = b"toapos-exported 1\n"
_CALLS: dict = {}  # key digest -> the jitted call of its exported program (this process)

for _node, _name in ((EMResult, "toapos.EMResult"), (MixtureParams, "toapos.MixtureParams"),
                     (UniformBackground, "toapos.UniformBackground")):
    try:  # the pytrees of the exported programs' arguments and results
        jax.export.register_namedtuple_serialization(_node, serialized_name=_name)
    except ValueError:  # registered already
        pass


def export_dir():
    """Where :func:`exported_call` keeps exported programs: :data:`EXPORT_SUBDIR` of JAX's
    persistent compilation cache directory (``jax_compilation_cache_dir``, which the CLI sets
    unless ``TOAPOS_NO_CACHE``), or None (then nothing is exported) [N-76]."""
    from pathlib import Path

    root = jax.config.jax_compilation_cache_dir
    return Path(root) / EXPORT_SUBDIR if root else None


@functools.cache
def _can_serialize() -> bool:
    """Whether ``jax.export`` can serialize here (it needs the ``flatbuffers`` package)."""
    import importlib.util

    return importlib.util.find_spec("flatbuffers") is not None


@functools.cache
def _source_digest() -> str:
    """SHA-256 of the source of ``toapos.models`` and ``toapos.inference`` (what the exported
    programs are built from), so that an edited package never runs an old program."""
    import hashlib
    from pathlib import Path

    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]
    for path in sorted([*root.glob("models/*.py"), *root.glob("inference/*.py")]):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def _export_key(name: str, args, static: dict, compiler_options) -> str:
    """The digest an exported program is stored under: its name, static options, argument
    tree, shapes and dtypes, the toapos source and the JAX/jaxlib versions and flags."""
    import hashlib

    import jaxlib

    import toapos

    leaves, tree = jax.tree.flatten(args)
    avals = [(tuple(np.shape(a)), str(jnp.result_type(a)), isinstance(a, (bool, int, float)))
             for a in leaves]
    text = repr((name, sorted(static.items()), str(tree), avals, sorted(
        (compiler_options or {}).items()), toapos.__version__, jax.__version__,
        jaxlib.__version__, bool(jax.config.jax_enable_x64), jax.default_backend(),
        _source_digest()))
    return hashlib.sha256(text.encode()).hexdigest()


def _frame(form: bytes, fields: list[str], payload: bytes) -> bytes:
    """``payload`` framed as the cache's exported programs and the shipped executables are
    stored: a format line, one line per field, the payload's SHA-256 and the payload."""
    import hashlib

    return (form + b"".join(f.encode() + b"\n" for f in fields)
            + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def _unframe(blob, form: bytes, num_fields: int) -> tuple[list[str], bytes] | None:
    """``(fields, payload)`` of bytes :func:`_frame` made, or None when they are not such bytes
    (another format), truncated or corrupt (the checksum)."""
    import hashlib

    if not isinstance(blob, (bytes, bytearray)) or not blob.startswith(form):
        return None
    parts = bytes(blob[len(form):]).split(b"\n", num_fields + 1)
    if len(parts) != num_fields + 2:
        return None
    *fields, checksum, payload = parts
    if hashlib.sha256(payload).hexdigest().encode() != checksum:
        return None
    return [f.decode(errors="replace") for f in fields], payload


def _read_exported(path, digest: str, args):
    """The exported program stored at ``path`` under ``digest``, or None when the file is
    missing, truncated, corrupt (its checksum), of another key or of other arguments."""
    try:
        framed = _unframe(path.read_bytes(), _EXPORT_FORMAT, 1)
    except OSError:
        return None
    if framed is None or framed[0] != [digest]:
        return None
    try:
        exp = jax.export.deserialize(bytearray(framed[1]))
    except Exception:  # noqa: BLE001  (an entry JAX cannot read is traced again)
        return None
    leaves = jax.tree.leaves(args)
    if (exp.in_tree != jax.tree.structure((tuple(args), {}))
            or [(tuple(a.shape), str(a.dtype)) for a in exp.in_avals]
            != [(tuple(np.shape(a)), str(jnp.result_type(a))) for a in leaves]):
        return None
    return exp


def _write_exported(path, digest: str, exp) -> None:
    """Store ``exp`` at ``path`` atomically (a failure leaves the cache as it was)."""
    import os
    import tempfile

    blob = _frame(_EXPORT_FORMAT, [digest], bytes(exp.serialize()))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except OSError:
        pass


def exported_call(name: str, fn, args: tuple, *, static: dict, compiler_options=None):
    """``fn(*args)`` through a program exported with ``jax.export`` and kept in the cache
    directory (:func:`export_dir`), so that a later process calls it without tracing and
    lowering ``fn`` again [N-76].

    ``fn`` is a pure function of the array pytrees ``args`` (its static options baked in;
    ``static`` names them for the key).  The program is stored under a digest of the name,
    the static options, the arguments' tree, shapes and dtypes, the source of
    ``toapos.models`` and ``toapos.inference`` and the JAX/jaxlib versions and flags; an
    entry that is missing, corrupt (checksum), of another key or of other argument shapes is
    traced and exported again.  The exported program is called through ``jax.jit`` with
    ``compiler_options``, so its compiled executable comes from JAX's persistent cache.
    Returns None when the cache is off (:func:`export_dir` None) or ``jax.export`` cannot
    serialize (no ``flatbuffers``): the caller runs ``fn``.
    """
    store = export_dir()
    if store is None or not _can_serialize():
        return None
    digest = _export_key(name, args, static, compiler_options)
    call = _CALLS.get(digest)
    if call is None:
        exp = _exported(_export_path(store, name, digest), digest, fn, args)
        call = _CALLS[digest] = jax.jit(exp.call, compiler_options=compiler_options)
    return call(*args)


def exported_program(name: str, fn, args: tuple, *, static: dict, compiler_options=None):
    """The exported program :func:`exported_call` calls for ``fn(*args)``: read from the
    cache directory, or traced, exported and stored there [N-76]; None when the cache is off
    or ``jax.export`` cannot serialize."""
    store = export_dir()
    if store is None or not _can_serialize():
        return None
    digest = _export_key(name, args, static, compiler_options)
    return _exported(_export_path(store, name, digest), digest, fn, args)


def _export_path(store, name: str, digest: str):
    """The file of the exported program of ``name`` stored under ``digest`` in ``store``."""
    return store / f"{name}-{digest[:40]}.jaxexport"


def _exported(path, digest: str, fn, args):
    """The exported program at ``path`` (:func:`_read_exported`), or ``fn`` traced, exported
    and stored there."""
    exp = _read_exported(path, digest, args)
    if exp is None:
        exp = jax.export.export(jax.jit(fn))(*args)
        _write_exported(path, digest, exp)
    return exp


def exported_stored(name: str, args: tuple, *, static: dict, compiler_options=None) -> bool:
    """Whether the cache directory holds a file of the exported program of ``name`` for
    ``args``: an earlier process exported it and compiled it into the persistent cache
    [N-76] (the file is not read: :func:`exported_call` checks it when it reads it)."""
    store = export_dir()
    if store is None or not _can_serialize():
        return False
    return _export_path(store, name, _export_key(name, args, static, compiler_options)).is_file()


# ----------------------------------------------------------------------------------------------
# Compiled programs shipped between processes [N-80]
# ----------------------------------------------------------------------------------------------

_SHIP_FORMAT = b"toapos-executable 1\n"
_LOADED: dict = {}  # key digest -> a compiled executable compiled or loaded in this process
_SHIPPED: dict = {}  # key digest -> the bytes of an executable compiled here or loaded


def program_key(name: str, args: tuple, *, static: dict, compiler_options=None) -> str:
    """The digest a compiled program of ``name`` for ``args`` is known by in :func:`loaded_call`,
    :func:`compile_program` and :func:`load_program`: that of :func:`exported_call` (the
    name, static options, argument tree, shapes and dtypes, the toapos source, the JAX/jaxlib
    versions, the x64 flag and the backend) [N-80]."""
    return _export_key(name, args, static, compiler_options)


def loaded_call(name: str, args: tuple, *, static: dict, compiler_options=None):
    """``fn(*args)`` through the executable of ``name`` for these argument shapes that this
    process compiled (:func:`compile_program`) or loaded (:func:`load_program`), or None when
    it has none (the caller traces, or calls :func:`exported_call`) [N-80]."""
    if not _LOADED:
        return None
    call = _LOADED.get(program_key(name, args, static=static,
                                   compiler_options=compiler_options))
    return None if call is None else call(*args)


_CACHE_HITS = [0]  # executables JAX read from its persistent cache in this process
_FROM_CACHE: set = set()  # digests of _LOADED executables read from the persistent cache


def _count_cache_hit(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _CACHE_HITS[0] += 1


@functools.cache
def _listen_for_cache_hits() -> None:
    jax.monitoring.register_event_listener(_count_cache_hit)


def has_program(digest: str) -> bool:
    """Whether this process holds the executable of ``digest`` (:func:`compile_program`,
    :func:`load_program`)."""
    return digest in _LOADED


def compile_program(digest: str, lowered) -> None:
    """Compile ``lowered`` (a ``jax.stages.Lowered`` called with positional arguments; JAX's
    persistent cache is consulted and filled as for any compilation) and keep its executable
    under ``digest`` (:func:`program_key`) for :func:`loaded_call` and :func:`ship_program`.

    An executable JAX read from its persistent cache is kept but never shipped: serialized
    again, its sort comparators are missing and loading it fails (seen with jax 0.10.2)."""
    if digest in _LOADED:
        return
    _listen_for_cache_hits()
    hits = _CACHE_HITS[0]
    _LOADED[digest] = lowered.compile()
    if _CACHE_HITS[0] != hits:
        _FROM_CACHE.add(digest)


@functools.cache
def _host_fingerprint() -> str:
    """SHA-256 of what a compiled CPU executable depends on beyond :func:`program_key`: the
    machine, the CPU's model and instruction-set flags, the backend's platform version.  An
    executable compiled elsewhere is loaded only on a process with the same fingerprint (it
    holds machine code for its CPU)."""
    import hashlib
    import platform

    cpu = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags", "vendor_id"))]
        cpu = "".join(sorted(set(lines)))
    except OSError:
        cpu = platform.processor()
    backend = jax.devices()[0].client
    text = repr((platform.machine(), platform.system(), cpu, jax.default_backend(),
                 getattr(backend, "platform_version", "")))
    return hashlib.sha256(text.encode()).hexdigest()


def ship_program(digest: str) -> bytes | None:
    """The executable kept under ``digest`` as bytes another process loads with
    :func:`load_program` (``jax.experimental.serialize_executable``, with the digest, this
    host's fingerprint and a checksum; those it was loaded from, for a loaded one), or None
    when there is none to ship: not here, read from the persistent cache, or not
    serializable [N-80]."""
    import pickle

    from jax.experimental import serialize_executable

    if digest in _SHIPPED or digest not in _LOADED or digest in _FROM_CACHE:
        return _SHIPPED.get(digest)
    # an executable is serializable once only, and not at all when this process compiled the
    # same program before (jax 0.10.2: "`LessThan` is not serializable")
    try:
        payload, in_tree, out_tree = serialize_executable.serialize(_LOADED[digest])
        body = pickle.dumps((bytes(payload), in_tree, out_tree))
    except Exception:  # noqa: BLE001  (not serializable here: the receivers compile)
        return None
    blob = _SHIPPED[digest] = _frame(_SHIP_FORMAT, [digest, _host_fingerprint()], body)
    return blob


@functools.cache
def _initialize_lapack() -> None:
    """Lower (not compile) a Cholesky factorisation: JAX initialises its LAPACK kernels (the
    ``lapack_?potrf_ffi`` custom calls of the EM programs) when it lowers one, and a loaded
    executable that calls them in a process that has not lowered one crashes it (a
    segmentation fault, jax 0.10.2)."""
    jax.jit(jnp.linalg.cholesky).lower(np.eye(2))


def load_program(blob: bytes | None) -> str | None:
    """Load an executable shipped by :func:`ship_program` for :func:`loaded_call`; returns its
    digest, or None -- and the caller compiles the program itself -- when ``blob`` is None,
    not such bytes, truncated or corrupt (its checksum), from a host of another fingerprint
    (machine, CPU flags, platform version), or JAX cannot deserialize it [N-80].  An
    executable already here is not loaded again."""
    import pickle

    from jax.experimental import serialize_executable

    framed = _unframe(blob, _SHIP_FORMAT, 2)
    if framed is None:
        return None
    (digest, host), body = framed
    if digest in _LOADED:
        return digest
    if host != _host_fingerprint():
        return None
    _initialize_lapack()
    try:
        payload, in_tree, out_tree = pickle.loads(body)
        _LOADED[digest] = serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    except Exception:  # noqa: BLE001  (another jaxlib, an unreadable payload: compile here)
        return None
    _SHIPPED[digest] = bytes(blob)  # shipped on as it came (a loaded one, serialized, is not
    return digest  # loadable)


_fit_em_jit = em_jit(
    fit_em, static_argnames=("num_components", "num_restarts", "init", "max_iter",
                             "screen_iter")
)


# The host fitters' set-up and finishing steps, each one compiled program: run eagerly, every
# primitive of them would compile on its own for each new data shape (~90 small programs per
# fit, as long as the fit's own compilation on a short run).
_log_likelihood_jit = jax.jit(log_likelihood)
_init_weights_jit = jax.jit(init_weights)
# the map-reduce EM's starts (toapos.analysis.network): one program, not ~60 primitive compiles
init_batch_jit = jax.jit(_init_batch, static_argnums=(2, 3, 4))


def result_to_fit(method: str, res: EMResult, x, seconds: float, info: dict,
                  weights=None) -> MixtureFit:
    """Convert one :class:`EMResult` into a :class:`~toapos.inference.fit_result.MixtureFit`.

    ``log_likelihood`` is the plain (weighted) log-likelihood (6.4) at the returned parameters,
    background included (for QB it is recomputed; the penalised objective stays in
    ``objective_trace``).
    """
    n_it = int(res.num_iterations)
    trace = np.asarray(res.objective_trace)[: n_it + 1]
    ll = float(_log_likelihood_jit(res.params, _as_2d(np.asarray(x)),
                                   None if weights is None else jnp.asarray(weights),
                                   res.background))
    background = None
    if res.background is not None:
        background = UniformBackground(*(np.asarray(a, dtype=float) for a in res.background))
    return MixtureFit(
        method=method,
        weights=np.asarray(res.params.weights),
        means=np.asarray(res.params.means),
        covariances=np.asarray(res.params.covariances),
        log_likelihood=ll,
        num_iterations=n_it,
        converged=bool(res.converged),
        objective_trace=trace,
        seconds=seconds,
        data=np.asarray(x),
        info=info,
        background=background,
        sample_weights=None if weights is None else np.asarray(weights),
    )


OUTLIER_MODELS = ("uniform", None)
"""``outliers=`` of the host fitters: the uniform background [N-36], or none."""


def _median_np(x2: np.ndarray, w: np.ndarray | None) -> np.ndarray:
    """:func:`weighted_median` per column in NumPy (the same order statistic): a selection in
    O(N) without weights; XLA's sort of 10^6 rows costs a fraction of a second on the CPU."""
    if w is None:
        k = (x2.shape[0] - 1) // 2
        return np.partition(x2, k, axis=0)[k]
    order = np.argsort(x2, axis=0, kind="stable")
    cw = np.cumsum(w[order], axis=0)
    idx = np.argmax(cw >= 0.5 * cw[-1], axis=0)
    return np.take_along_axis(x2, order, axis=0)[idx, np.arange(x2.shape[1])]


def _robust_np(x, weights=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Host versions of the median and :func:`robust_scale`: ``(x2, median, scale, weights)``."""
    x2 = np.asarray(x, dtype=float)
    x2 = x2[:, None] if x2.ndim == 1 else x2
    w = None if weights is None else np.asarray(weights, dtype=float)
    med = _median_np(x2, w)
    dev = np.abs(x2 - med)
    mad = 1.4826 * _median_np(dev, w)
    mean_abs = 1.2533 * (dev.mean(axis=0) if w is None else (w @ dev) / w.sum())
    return x2, med, np.where(mad > 0, mad, mean_abs), w


def _gross_outliers_np(x, weights=None) -> np.ndarray:
    """:func:`gross_outliers` on the host (the same rows)."""
    x2, med, scale, w = _robust_np(x, weights)
    far = np.any(np.abs(x2 - med) > GROSS_OUTLIER_SDS * scale, axis=1)
    return far if w is None else far & (w > 0)


def _default_background_np(x, gross: np.ndarray, weights=None) -> UniformBackground:
    """:func:`default_background` on the host, from the rows' :func:`gross_outliers`."""
    x2 = np.asarray(x, dtype=float)
    x2 = x2[:, None] if x2.ndim == 1 else x2
    w = np.ones(x2.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    pos = w > 0
    lo, hi = x2[pos].min(axis=0), x2[pos].max(axis=0)
    pad = BACKGROUND_PAD * (hi - lo)
    w0 = np.clip(np.sum(w[gross]) / np.sum(w), MIN_BACKGROUND_WEIGHT, 0.5)
    dtype = jnp.asarray(x2[:1]).dtype
    if x2.shape[1] == 1:
        lo, hi, pad = lo[0], hi[0], pad[0]
    return UniformBackground(jnp.asarray(w0, dtype), jnp.asarray(lo - pad, dtype),
                             jnp.asarray(hi + pad, dtype))


def host_reg_covar(x, weights=None, scale: float = 1e-6):
    """:func:`default_reg_covar` computed on the host (NumPy; the same value) [N-25]."""
    _, _, s, _ = _robust_np(x, weights)
    return scale * float(np.mean(s ** 2))


def count_gross_outliers(x, weights=None) -> int:
    """Number of rows farther than 50 robust sd from the median (:func:`gross_outliers`)."""
    return int(np.sum(_gross_outliers_np(x, weights)))


def background_data_error(n: int, num_inliers: int, num_distinct: int, num_components: int,
                          dim: int) -> str | None:
    """Why ``n`` rows with ``num_inliers`` inliers (``num_distinct`` distinct inlier values)
    cannot carry a K-component mixture with the background, or None when they can [N-36]."""
    j = num_parameters(num_components, dim, background=True)
    if num_inliers >= j and num_distinct >= num_components:
        return None
    return (f"only {num_inliers} of {n} rows ({num_distinct} distinct values) lie within "
            f"{GROSS_OUTLIER_SDS:g} robust sd of the median; the rest are gross outliers, and a "
            f"{num_components}-component mixture with a background needs at least "
            f"{max(j, num_components)} inlier rows (J(k), eq. 6.32) [N-36]")


def prepare_background(x, num_components: int, outliers, weights=None):
    """The initial background of a host fit and the number of gross outliers, checked.

    Returns:
        ``(background or None, num_gross_outliers)``.

    Raises:
        ValueError: ``outliers`` not ``"uniform"``/None, or fewer inlier rows (within 50
            robust sd of the median) than the J(k) parameters (6.32) or than k distinct values.
    """
    if outliers not in OUTLIER_MODELS:
        raise ValueError(f"outliers must be 'uniform' or None, got {outliers!r}")
    if outliers is None:
        return None, 0
    gross = _gross_outliers_np(x, weights)
    inliers = np.asarray(x)[~gross]
    n, d = np.asarray(x).shape
    message = background_data_error(n, len(inliers), num_distinct_rows(inliers),
                                    num_components, d)
    if message:
        raise ValueError(message)
    return _default_background_np(x, gross, weights), int(gross.sum())


def background_share_error(method: str, weight: float, num_samples: float, num_components: int,
                           dim: int) -> str | None:
    """Why a fitted background of ``weight`` leaves too few inliers, or None [N-36]."""
    inliers = (1.0 - float(weight)) * num_samples
    j = num_parameters(num_components, dim, background=True)
    if inliers >= j:
        return None
    return (f"{method}: the outlier background took {float(weight):.1%} of the rows, leaving "
            f"{inliers:.1f} for the Gaussian components, fewer than their {j} parameters "
            "(J(k), eq. 6.32): the data look like outliers only")


def check_background_share(fit: MixtureFit) -> MixtureFit:
    """Raise when the fitted background leaves fewer inliers than the J(k) parameters."""
    if fit.background is None:
        return fit
    message = background_share_error(fit.method, float(fit.background.weight), fit.num_samples,
                                     fit.num_components, fit.dim)
    if message:
        raise ValueError(message)
    return fit


def continue_em(x: Array, params: MixtureParams, background: UniformBackground | None,
                background0: UniformBackground | None = None, *, max_iter: int = 100,
                tol: float = THESIS_TOL, row_tol: float = 0.0, reg_covar: Array | float = 0.0,
                weights: Array | None = None) -> EMResult:
    """Algorithm 5 from a fit's parameters (e.g. a subsample's, [N-58]), background settled.

    A background weight of 0 (the subsample's likelihood preferred none: its few gross
    outliers may all be missing from it) restarts at ``background0``'s weight, so the full
    data decide again; it is finished as in :func:`fit_em`, in the same loop
    (:func:`settled_em`, [N-75]).  Pure; ``max_iter`` static.
    """
    x = _as_2d(x)
    if background is not None and background0 is not None:
        background = background._replace(weight=jnp.where(
            background.weight > 0, background.weight, background0.weight))
    tol = stopping_tol(tol, row_tol, jnp.sum(_row_weights(x, weights)))
    return settled_em(_em_step(x, weights, reg_covar), _loop_start((params, background), max_iter),
                      x, weights, max_iter=max_iter, tol=tol)


_continue_em_jit = em_jit(continue_em, static_argnames=("max_iter",))


def bucket_padded(x: Array, weights: Array | None) -> tuple[Array, Array]:
    """``(N, D)`` data and weights padded with zero-weight rows to a bucket of rows, so that
    one compiled program of :func:`fit_mixture_em` serves every size of the bucket [N-64].

    Buckets: :func:`toapos.inference.batched.bucket_size` (the next power of two, at least 64
    rows) for ``N <= LARGE_ROWS``; above, the data as given.  The weights come back as an array
    in every case (None becomes a boolean mask, the unit-weight path of the 1-D pass [N-42]),
    so sizes that fill their bucket exactly share the program of the padded ones.  EM, its
    starts and its stopping rule are padding-invariant (zero-weight rows add nothing; the random
    draws of row ``i`` do not depend on the array's length);
    :func:`toapos.inference.batched.fit_em_orders` pads the same way, so each order's fit is
    ``fit_mixture``'s.
    """
    from toapos.inference.batched import bucket_size, padded_chunk  # (batched builds on em)

    n = x.shape[0]
    size = bucket_size(n) if n <= LARGE_ROWS else n
    mask = np.ones(n, bool)
    if size != n:  # padded on the host: no eager scatter compiled per data size
        xp, mask = padded_chunk(np.asarray(x), size)
        x = jnp.asarray(xp)
    if weights is None:
        return x, jnp.asarray(mask)
    wp = np.zeros(size, x.dtype)
    wp[:n] = np.asarray(weights, x.dtype)
    return x, jnp.asarray(wp)


def subsample_rows(num_rows: int, size: int, seed: int) -> np.ndarray:
    """Sorted indices of ``size`` distinct rows out of ``num_rows``, drawn with ``seed`` [N-58]."""
    return np.sort(np.random.default_rng(seed).choice(num_rows, size=size, replace=False))


def fit_mixture_em(x, num_components: int, *, seed: int = 0, max_iter=None, tol=None,
                   num_restarts=None, init=None, reg_covar=None, weights=None,
                   outliers="uniform", row_tol=None, start_rows=None,
                   screen_iter=None, pad_rows=None) -> MixtureFit:
    """EM behind :func:`toapos.fit_mixture` (validated ``(N, D)`` float data and weights).

    Defaults: 4 restarts (``init="mixed"``), ``max_iter=100``, the threshold
    ``max(tol, row_tol * N)`` with ``tol=exp(-6)`` [A-28] and ``row_tol=1e-6`` [N-57] (a
    ``tol`` given alone is the threshold: ``row_tol`` then defaults to 0),
    ``reg_covar`` = :func:`default_reg_covar` (MAD-based) [N-25], the uniform outlier background
    (:func:`default_background`, [N-36]; ``outliers=None`` fits without one).  With at least
    :data:`LARGE_ROWS` rows the restarts run on a random subsample of ``start_rows``
    (default :data:`SUBSAMPLE_ROWS`) rows and the best continues on all rows
    (:func:`continue_em`) [N-58]; ``start_rows=0`` runs them on all rows.  The floor, the
    background's range and the gross outliers always come from all rows.  The restarts are
    screened: after ``screen_iter`` (default :data:`SCREEN_ITER`) iterations only the best
    continues [N-59]; ``screen_iter=0`` runs every restart to the end.

    ``pad_rows`` (at least N; data without weights on the large-data path only): the
    continuation on all rows and the final log-likelihood run on the rows padded to this many
    with zero-weight rows, a boolean mask marking the real ones, so data sets of similar size
    share one compiled program of each [N-79] (the fit of the exact rows up to round-off); the
    fit's ``data`` and ``sample_weights`` are then the padded rows and the 0/1 mask.
    """
    t0 = time.perf_counter()
    xj = jnp.asarray(x)
    wj = None if weights is None else jnp.asarray(weights, xj.dtype)
    background, num_gross = prepare_background(x, num_components, outliers, weights)
    reg = jnp.asarray(host_reg_covar(x, weights) if reg_covar is None else reg_covar, xj.dtype)
    init = "mixed" if init is None else init
    row_tol = default_row_tol(tol, row_tol)
    tol = THESIS_TOL if tol is None else float(tol)
    start_rows = SUBSAMPLE_ROWS if start_rows is None else int(start_rows)
    if start_rows < 0:
        raise ValueError(f"start_rows must be >= 0, got {start_rows}")
    max_iter = 100 if max_iter is None else int(max_iter)
    options = {"num_components": num_components, "init": init, "max_iter": max_iter,
               "num_restarts": 4 if num_restarts is None else int(num_restarts), "tol": tol,
               "reg_covar": reg, "row_tol": row_tol,
               "screen_iter": SCREEN_ITER if screen_iter is None else int(screen_iter)}
    if options["screen_iter"] < 0:
        raise ValueError(f"screen_iter must be >= 0, got {options['screen_iter']}")
    if pad_rows is not None and int(pad_rows) < xj.shape[0]:
        raise ValueError(f"pad_rows must be >= the {xj.shape[0]} rows, got {pad_rows}")
    large = 0 < start_rows < xj.shape[0] and xj.shape[0] >= LARGE_ROWS
    info: dict = {}
    if large:
        rows = jnp.asarray(subsample_rows(xj.shape[0], start_rows, seed))
        # on the subsample the restarts are cheap: each runs to the thesis's absolute rule
        start, runs = _fit_em_jit(jax.random.PRNGKey(seed), xj[rows],
                                  **{**options, "row_tol": 0.0, "screen_iter": 0},
                                  weights=None if wj is None else wj[rows],
                                  background=background)
        if pad_rows is not None and wj is None:  # one program per padded size [N-79]
            n = xj.shape[0]
            x = np.pad(np.asarray(x), ((0, int(pad_rows) - n), (0, 0)))
            mask = np.arange(int(pad_rows)) < n
            xj, wj, weights = jnp.asarray(x), jnp.asarray(mask), mask.astype(x.dtype)
        best = _continue_em_jit(xj, start.params, start.background, background,
                                max_iter=max_iter, tol=tol, row_tol=row_tol, reg_covar=reg,
                                weights=wj)
        info["subsample"] = {"rows": start_rows, "num_iterations": int(start.num_iterations),
                             "restart_log_likelihoods": np.asarray(runs.objective).tolist()}
        restarts = [float(best.objective)]
    else:
        xp, wp = bucket_padded(xj, wj)  # one program per bucket of sizes [N-64]
        best, runs = _fit_em_jit(jax.random.PRNGKey(seed), xp, **options, weights=wp,
                                 background=background)
        restarts = np.asarray(runs.objective).tolist()
    jax.block_until_ready(best)
    seconds = time.perf_counter() - t0
    if not bool(best.ok):
        raise ValueError("em: every restart produced a non-finite log-likelihood")
    info = {
        "restart_log_likelihoods": restarts,
        "reg_covar": float(reg),
        "init": init,
        "tol": tol,
        "row_tol": row_tol,
        "screen_iter": options["screen_iter"],
        "outliers": outliers,
        "num_gross_outliers": num_gross,
        **info,
    }
    fit = check_background_share(result_to_fit("em", best, x, seconds, info, weights))
    warn_collapsed(fit.covariances, fit.weights, fit.num_samples, float(reg), "em")
    return fit
