"""Snapshot position estimators: WLS, steepest descent, (damped) Gauss-Newton, ML (thesis Ch. 3).

One epoch's measurements are a vector ``y (num_measurements,)`` described by a
:class:`toapos.models.measurements.MeasurementSpec` (mixed kinds, masked padding rows), and an error
density from :mod:`toapos.models.noise`, either

* :class:`~toapos.models.noise.GaussianNoise` -- any covariance R ``(M, M)`` (independent, or
  correlated such as TDOAs sharing a reference [A-8]), giving the (W)NLS cost (3.2b)/(3.2c)
  J(theta) = 1/2 (y - h)^T R^-1 (y - h), or
* :class:`~toapos.models.noise.MixtureNoise` -- an independent 1-D Gaussian mixture per row
  (robust positioning: ML (3.2a), J(theta) = -sum_m log p_m(y_m - h_m(theta)) [A-4]).

The objective J is :func:`toapos.models.position.negative_log_likelihood` (the position
likelihood of the NumPyro program).

Estimators (all pure, ``jit``-able and ``vmap``-able over epochs; loops are ``lax.while_loop``):

* :func:`wls_toa` (2.10), :func:`wls_tdoa` (2.11), :func:`wls_aoa` (2.12) -- closed-form linearised
  WLS with ``weights`` = ``"thesis"`` (W = R^-1), ``"identity"`` or ``"propagated"`` [A-3];
* :func:`solve` with ``method`` = ``"sd"`` (3.5), ``"gn"`` (3.6), ``"dgn"`` (3.7, step halving
  over {1, 1/2, 1/4, 1/8} with ``fallback_step`` [A-5]) or ``"ml"`` (Newton on the negative
  log-likelihood, Levenberg-shifted when the Hessian is indefinite, step halving down to 2^-12);
* :func:`maximum_likelihood` -- ``solve(method="ml")`` from several starts, best objective kept
  (starts from :func:`grid_starts`: a coarse grid search of J, or :func:`spread_starts`).

Every estimator returns a :class:`StaticResult` with the estimate, a covariance, a convergence
flag, the iteration count and a status code.  **Rules for geometry that cannot determine a
position** (``converged=False`` and the status, never a confident answer):

* ``TOO_FEW`` -- fewer valid rows than unknowns (2 for the iterative estimators; WLS: 3 TOAs,
  3 TDOAs (4 stations), 2 AOAs).
* ``COLLINEAR`` -- no AOA row and all stations involved lie on one line (this includes the case
  of only two distinct stations): every TOA/TOF/TDOA/RSS value is then symmetric about that line,
  so the mirror position fits equally well.  Test: sqrt(lambda_min / lambda_max) of the scatter
  matrix of the involved station positions below ``collinear_tol`` (default 1e-6).
* ``SINGULAR`` -- the information matrix at the solution is singular or has condition number
  above ``1 / cond_tol`` (default cond_tol = 1e-12); e.g. parallel bearings.
* ``MAX_ITER`` -- the stopping rule was not met within ``max_iter`` iterations.
* ``DIVERGED`` -- a non-finite cost or iterate, or a runaway estimate: farther from the centroid
  of the involved stations than ``max_range_factor`` (default 10) times their spread (at least
  1 km).  Far outside the network TDOA/TOF costs flatten along the hyperbola asymptotes, so the
  relative-decrease rule can be met at an absurd position; that is a failure, not a fix.

Stopping rule ([N-2], :class:`StopRule`): stop when ||alpha_k p_k|| < ``step_tol``
(1e-3 m), when the relative decrease of J is below ``rel_tol`` (1e-9), when no trial step
decreases J (damped GN with ``fallback_step=None``, and ML), or after ``max_iter`` (50) iterations.

Covariance: (H^T R^-1 H)^-1 at the solution for Gaussian noise (``cov_source`` 0).  For ML under a
mixture: the inverse observed information (Hessian of J by autodiff, ``cov_source`` 1); when that
is not positive definite, the Gauss-Newton information with each row weighted by the inverse of its
mixture variance (a conservative fallback, ``cov_source`` 2).
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array, lax

from toapos.models import measurements as mm
from toapos.models.noise import (
    GaussianNoise,
    MixtureParams,
    mixture_log_prob_derivatives_1d,
    mixture_moments_1d,
)
from toapos.models.position import negative_log_likelihood

__all__ = [
    "OK",
    "TOO_FEW",
    "COLLINEAR",
    "SINGULAR",
    "MAX_ITER",
    "DIVERGED",
    "STATUS_NAMES",
    "StopRule",
    "StaticResult",
    "solve",
    "solve_batch",
    "mixture_derivatives",
    "steepest_descent",
    "gauss_newton",
    "damped_gauss_newton",
    "maximum_likelihood",
    "maximum_likelihood_batch",
    "core_components",
    "looks_gaussian",
    "spread_starts",
    "grid_starts",
    "grid_search",
    "subset_starts",
    "distinct_starts",
    "wls_toa",
    "wls_tdoa",
    "wls_aoa",
    "geometry_status",
]

OK, TOO_FEW, COLLINEAR, SINGULAR, MAX_ITER, DIVERGED = 0, 1, 2, 3, 4, 5
#: Name of each status code (``toapos.locate`` writes these in its ``status`` column).
STATUS_NAMES = {
    OK: "ok",
    TOO_FEW: "too_few",
    COLLINEAR: "collinear",
    SINGULAR: "singular",
    MAX_ITER: "max_iter",
    DIVERGED: "diverged",
}

DGN_STEPS = (1.0, 0.5, 0.25, 0.125)
ML_STEPS = tuple(2.0**-i for i in range(13))


class StopRule(NamedTuple):
    """Stopping rule of the line-search iterations ([N-2]); static configuration."""

    step_tol: float = 1e-3
    rel_tol: float = 1e-9
    max_iter: int = 50


DEFAULT_STOP = StopRule()


class StaticResult(NamedTuple):
    """Result of a snapshot estimator.

    Attributes:
        theta: ``(2,)`` position estimate [m] (the last iterate when not converged).
        cov: ``(2, 2)`` covariance of the estimate [m^2].
        converged: bool, ``status == OK``.
        iterations: int, iterations run (0 for WLS).
        status: int status code (:data:`STATUS_NAMES`).
        cost: the objective J at ``theta`` (NLS: 1/2 weighted squared residual; ML: -log p).
        cov_source: 0 Gauss-Newton/Fisher information, 1 observed information (ML Hessian),
            2 fallback information (ML with an indefinite Hessian).
    """

    theta: Array
    cov: Array
    converged: Array
    iterations: Array
    status: Array
    cost: Array
    cov_source: Array


# ---------------------------------------------------------------------------------------------
# Objectives
# ---------------------------------------------------------------------------------------------


def _whitened(theta, y, spec, chol):
    """Whitened residual and Jacobian L^-1 e ``(M,)``, L^-1 H ``(M, 2)``."""
    e = mm.residual(y, theta, spec)
    h = mm.jacobian(theta, spec)
    return (
        jsl.solve_triangular(chol, e, lower=True),
        jsl.solve_triangular(chol, h, lower=True),
    )


def _mixture_row_variance(params: MixtureParams) -> Array:
    """Variance of each row's mixture ``(M,)``."""
    return mixture_moments_1d(params)[1]


def _eig2(a: Array) -> tuple[Array, Array]:
    """Eigenvalues (low, high) of a symmetric 2x2 matrix in closed form (no LAPACK call)."""
    half_tr = 0.5 * (a[0, 0] + a[1, 1])
    rad = jnp.sqrt(0.25 * (a[0, 0] - a[1, 1]) ** 2 + a[0, 1] ** 2)
    return half_tr - rad, half_tr + rad


def _inv2(a: Array) -> Array:
    """Inverse of a non-singular 2x2 matrix by the adjugate (callers check conditioning)."""
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    det = jnp.where(det == 0, 1.0, det)
    return jnp.array([[a[1, 1], -a[0, 1]], [-a[1, 0], a[0, 0]]]) / det


def _inv_spd_2x2(info: Array, cond_tol: float):
    """Inverse of a 2x2 information matrix and whether it is well conditioned (closed form)."""
    info = 0.5 * (info + info.T)
    lo, hi = _eig2(info)
    ok = (lo > cond_tol * hi) & (lo > 0) & jnp.isfinite(lo) & jnp.isfinite(hi)
    safe = jnp.where(ok, info, jnp.eye(2, dtype=info.dtype))
    return _inv2(safe), ok


# ---------------------------------------------------------------------------------------------
# Geometry checks
# ---------------------------------------------------------------------------------------------


def geometry_status(spec: mm.MeasurementSpec, *, min_rows: int = 2, collinear_tol: float = 1e-6):
    """Status code from the geometry alone (``OK``, ``TOO_FEW`` or ``COLLINEAR``); see module doc.

    Args:
        spec: the stack (only valid rows count; TDOA rows contribute both stations).
        min_rows: the fewest valid rows that can determine the position.
        collinear_tol: threshold on sqrt(lambda_min / lambda_max) of the station scatter.
    """
    w = spec.mask.astype(spec.station.dtype)
    n = jnp.sum(w)
    is_tdoa = (spec.kind == mm.TDOA).astype(w.dtype) * w
    pts = jnp.concatenate([spec.station, spec.ref_station])
    pw = jnp.concatenate([w, is_tdoa])
    tot = jnp.maximum(jnp.sum(pw), 1.0)
    centre = jnp.sum(pw[:, None] * pts, axis=0) / tot
    d = pts - centre
    scatter = (pw[:, None] * d).T @ d / tot
    ev = _eig2(0.5 * (scatter + scatter.T))
    ratio = jnp.sqrt(jnp.maximum(ev[0], 0.0) / jnp.maximum(ev[1], jnp.finfo(w.dtype).tiny))
    has_aoa = jnp.any(spec.mask & (spec.kind == mm.AOA))
    collinear = (~has_aoa) & ((ratio < collinear_tol) | (ev[1] <= 0))
    return jnp.where(n < min_rows, TOO_FEW, jnp.where(collinear, COLLINEAR, OK))




# ---------------------------------------------------------------------------------------------
# Iterative estimators (3.3)-(3.7)
# ---------------------------------------------------------------------------------------------


class _Carry(NamedTuple):
    """State of the line-search iteration (one problem; a leading batch axis when batched)."""

    theta: Array
    cost: Array
    k: Array
    done: Array
    status: Array


def _check_method(method: str, noise) -> bool:
    """Validate ``method`` against ``noise``; True when the noise is Gaussian."""
    if method not in ("sd", "gn", "dgn", "ml"):
        raise ValueError(f"method must be sd, gn, dgn or ml, got {method!r}")
    gaussian = isinstance(noise, GaussianNoise)
    if method != "ml" and not gaussian:
        raise ValueError(f"method {method!r} needs GaussianNoise; use method='ml' for mixtures")
    return gaussian


def mixture_derivatives(theta: Array, y: Array, spec: mm.MeasurementSpec, noise):
    """J(theta), its gradient and its Hessian under independent 1-D mixture rows (3.2a).

    With e_m = y_m - h_m(theta), H = dh/dtheta and the closed-form derivatives d1_m, d2_m of
    log p_m at e_m (:func:`toapos.models.noise.mixture_log_prob_derivatives_1d`):
    grad J = H^T d1, and nabla^2 J = -H^T diag(d2) H + sum_m d1_m nabla^2 h_m (H and the
    curvature of the measurement model in closed form, :func:`~toapos.models.measurements.
    jacobian_analytic`, :func:`~toapos.models.measurements.weighted_curvature`).  Equal to
    ``jax.grad`` / ``jax.hessian`` of :func:`negative_log_likelihood` (tested), without any
    autodiff (a Newton iteration's derivatives cost about 2.5 objective evaluations).

    Args:
        theta: ``(2,)`` [m]; y: ``(M,)``; spec: the stack; noise: :class:`MixtureNoise`.
    Returns:
        ``(J, grad (2,), hessian (2, 2))``.
    """
    j, g, hess, _ = _mixture_derivatives(theta, y, spec, noise)
    return j, g, hess


def _mixture_derivatives(theta, y, spec, noise):
    """:func:`mixture_derivatives` and the Jacobian H ``(M, 2)``."""
    e = mm.residual(y, theta, spec)
    h = mm.jacobian_analytic(theta, spec)
    lp, d1, d2 = mixture_log_prob_derivatives_1d(noise.params, e, noise.background)
    d1 = jnp.where(spec.mask, d1, 0.0)
    d2 = jnp.where(spec.mask, d2, 0.0)
    hess = mm.weighted_curvature(theta, spec, d1) - (h * d2[:, None]).T @ h
    return -jnp.sum(jnp.where(spec.mask, lp, 0.0)), h.T @ d1, 0.5 * (hess + hess.T), h


class _Problem(NamedTuple):
    """The pieces of one snapshot problem that the iteration needs (static configuration apart).

    ``chol`` is the Cholesky factor of R for Gaussian noise, computed once per solve (``None``
    for mixtures).
    """

    y: Array
    spec: mm.MeasurementSpec
    noise: object
    chol: Array | None


def _make_problem(y, spec, noise) -> _Problem:
    gaussian = isinstance(noise, GaussianNoise)
    return _Problem(y, spec, noise, jnp.linalg.cholesky(noise.cov) if gaussian else None)


def _cost(pr: _Problem, theta: Array) -> Array:
    if pr.chol is not None:
        z = jsl.solve_triangular(pr.chol, mm.residual(pr.y, theta, pr.spec), lower=True)
        return 0.5 * jnp.sum(z * z)
    return negative_log_likelihood(theta, pr.y, pr.spec, pr.noise)


def _fallback_information(pr: _Problem, theta: Array, h: Array | None = None) -> Array:
    """H^T diag(1 / var_m) H + tiny ridge: Gauss-Newton with each mixture's variance."""
    h = mm.jacobian(theta, pr.spec) if h is None else h
    wgt = jnp.where(pr.spec.mask, 1.0 / _mixture_row_variance(pr.noise.params), 0.0)
    info = (h * wgt[:, None]).T @ h
    return info + jnp.finfo(theta.dtype).eps * jnp.trace(info) * jnp.eye(2)


def _direction(pr: _Problem, theta: Array, method: str) -> Array:
    """The search direction p_k of ``method`` at ``theta`` ``(2,)`` (see :func:`solve`)."""
    if method == "ml" and pr.chol is None:
        _, g, hm, h = _mixture_derivatives(theta, pr.y, pr.spec, pr.noise)
        lo, hi = _eig2(hm)
        pd = (lo > 1e-8 * jnp.abs(hi)) & jnp.all(jnp.isfinite(hm))
        a = jnp.where(pd, hm, _fallback_information(pr, theta, h))
        return -_inv2(a) @ g
    ew, hw = _whitened(theta, pr.y, pr.spec, pr.chol)
    g = hw.T @ ew  # = -grad J
    info = hw.T @ hw
    if method == "sd":
        curv = g @ info @ g
        alpha0 = (g @ g) / jnp.where(curv > 0, curv, 1.0)
        return alpha0 * g
    info_reg = info + jnp.finfo(theta.dtype).eps * jnp.trace(info) * jnp.eye(2)
    return _inv2(info_reg) @ g


def _init(pr: _Problem, theta0: Array, collinear_tol: float) -> _Carry:
    """Start state; problems whose geometry cannot determine a position start done."""
    geo = geometry_status(pr.spec, min_rows=2, collinear_tol=collinear_tol)
    return _Carry(theta0, _cost(pr, theta0), jnp.asarray(0), geo != OK, jnp.asarray(OK))


def _accept(c: _Carry, p: Array, trial: Array, alphas: Array, method: str,
            fallback_step: float | None, stop: StopRule, final_cost) -> _Carry:
    """One iteration's bookkeeping given the direction ``p`` and the trial costs (3.3)-(3.4)."""
    ok = jnp.isfinite(trial) & (trial < c.cost)
    if not (method == "dgn" and fallback_step is not None):
        ok = ok & _long_enough(alphas, p, stop)
    first = jnp.argmax(ok)
    decreased = jnp.any(ok)
    if method == "dgn" and fallback_step is not None:
        alpha = jnp.where(decreased, alphas[first], fallback_step)
        no_progress = jnp.asarray(False)
    else:
        alpha = jnp.where(decreased, alphas[first], 0.0)
        no_progress = ~decreased
    new_cost = jnp.where(decreased, trial[first], final_cost(alpha))
    return _advance(c, alpha * p, new_cost, decreased, no_progress, stop)


def _long_enough(alphas: Array, p: Array, stop: StopRule) -> Array:
    """Which trial steps alpha p are at least ``step_tol`` long ``alphas.shape`` [N-2].

    A shorter step would end the iteration anyway (converged), so it is not tried: the line
    search stops where it is once its remaining trial steps are shorter than ``step_tol``.
    """
    return alphas * jnp.linalg.norm(p) >= stop.step_tol


def _advance(c: _Carry, step_vec: Array, new_cost: Array, decreased, no_progress,
             stop: StopRule) -> _Carry:
    theta = c.theta + step_vec
    step = jnp.linalg.norm(step_vec)
    finite = jnp.all(jnp.isfinite(theta)) & jnp.isfinite(new_cost)
    rel = jnp.abs(c.cost - new_cost) <= stop.rel_tol * jnp.abs(c.cost)
    small = (step < stop.step_tol) | (rel & decreased) | no_progress
    k = c.k + 1
    status = jnp.where(
        ~finite, DIVERGED, jnp.where(small, OK, jnp.where(k >= stop.max_iter, MAX_ITER, OK))
    )
    done = (~finite) | small | (k >= stop.max_iter)
    theta = jnp.where(finite, theta, c.theta)
    new_cost = jnp.where(finite, new_cost, c.cost)
    return _Carry(theta, new_cost, k, done, status)


def _step(pr: _Problem, c: _Carry, method: str, alphas: Array, stop: StopRule,
          fallback_step: float | None) -> _Carry:
    """One iteration of :func:`solve` (all trial steps evaluated)."""
    p = _direction(pr, c.theta, method)
    if method == "gn":
        new_cost = _cost(pr, c.theta + p)
        return _advance(c, p, new_cost, jnp.asarray(True), jnp.asarray(False), stop)
    trial = jax.vmap(lambda a: _cost(pr, c.theta + a * p))(alphas)
    return _accept(c, p, trial, alphas, method, fallback_step, stop,
                   lambda a: _cost(pr, c.theta + a * p))


def _finish(pr: _Problem, c: _Carry, cond_tol: float, collinear_tol: float,
            max_range_factor: float) -> StaticResult:
    """Covariance and the status rules at the last iterate (module docstring)."""
    if pr.chol is not None:
        _, hw = _whitened(c.theta, pr.y, pr.spec, pr.chol)
        cov, well = _inv_spd_2x2(hw.T @ hw, cond_tol)
        cov_source = jnp.asarray(0)
    else:
        _, _, hm, h = _mixture_derivatives(c.theta, pr.y, pr.spec, pr.noise)
        cov_obs, well_obs = _inv_spd_2x2(hm, cond_tol)
        var = _mixture_row_variance(pr.noise.params)
        wgt = jnp.where(pr.spec.mask, 1.0 / var, 0.0)
        cov_fb, well_fb = _inv_spd_2x2((h * wgt[:, None]).T @ h, cond_tol)
        cov = jnp.where(well_obs, cov_obs, cov_fb)
        well = well_obs | well_fb
        cov_source = jnp.where(well_obs, 1, 2)
    geo = geometry_status(pr.spec, min_rows=2, collinear_tol=collinear_tol)
    status = jnp.where(geo != OK, geo, jnp.where((c.status == OK) & ~well, SINGULAR, c.status))
    status = jnp.where((geo == OK) & _runaway(c.theta, pr.spec, max_range_factor), DIVERGED,
                       status)
    return StaticResult(c.theta, cov, status == OK, c.k, status, c.cost, cov_source)


def solve(
    y: Array,
    spec: mm.MeasurementSpec,
    noise,
    theta0: Array,
    *,
    method: str = "gn",
    stop: StopRule = DEFAULT_STOP,
    steps: tuple[float, ...] | None = None,
    fallback_step: float | None = 0.125,
    collinear_tol: float = 1e-6,
    cond_tol: float = 1e-12,
    max_range_factor: float = 10.0,
) -> StaticResult:
    """Minimise J(theta) by the line-search iteration (3.3)-(3.4) from ``theta0``.

    Methods (p_k the direction, alpha_k the step):

    * ``"sd"`` steepest descent (3.5): p = H^T R^-1 e (= -grad J); alpha = the Cauchy step of the
      Gauss-Newton model, g^T g / (g^T H^T R^-1 H g), then halved until J decreases [N-3].
    * ``"gn"`` Gauss-Newton (3.6): p = (H^T R^-1 H)^-1 H^T R^-1 e, alpha = 1.
    * ``"dgn"`` damped Gauss-Newton (3.7): GN direction, alpha = the largest of ``steps``
      (default {1, 1/2, 1/4, 1/8}) that decreases J; when none does, ``fallback_step`` (1/8
      [A-5]) or, with ``fallback_step=None``, stop as converged.
    * ``"ml"`` maximum likelihood (3.2a) under ``noise``; alpha the largest of ``steps`` (default
      2^0..2^-12) that decreases J, stop as converged when none does.  Mixture noise: Newton
      direction -(nabla^2 J)^-1 nabla J (closed-form derivatives,
      :func:`mixture_derivatives`) where the Hessian is positive
      definite, else the scoring-like direction with H^T diag(1 / var_m) H (var_m the variance
      of row m's mixture).  Gaussian noise: ML is WNLS (3.2c) and the
      direction is the Gauss-Newton (Fisher-scoring) one.

    ``sd``/``gn``/``dgn`` need :class:`GaussianNoise`.  :func:`solve_batch` runs the same
    iteration on a batch without making every problem wait for the slowest one.

    Args:
        y: ``(M,)`` measurements [row units]; spec: the stack; noise: the error density;
        theta0: ``(2,)`` initial position [m].
        stop: :class:`StopRule`; collinear_tol, cond_tol, max_range_factor: see the module
        docstring.
    Returns:
        :class:`StaticResult`.
    """
    _check_method(method, noise)
    theta0 = jnp.asarray(theta0)
    if steps is None:
        steps = ML_STEPS if method == "ml" else DGN_STEPS
    alphas = jnp.asarray(steps, dtype=theta0.dtype)
    pr = _make_problem(y, spec, noise)
    c0 = _init(pr, theta0, collinear_tol)
    c = lax.while_loop(lambda c: ~c.done,
                       lambda c: _step(pr, c, method, alphas, stop, fallback_step), c0)
    return _finish(pr, c, cond_tol, collinear_tol, max_range_factor)


class _LineCarry(NamedTuple):
    """:class:`_Carry` of :func:`solve_batch` plus the line search in progress: the direction
    ``p`` and the index ``j`` of the next trial step (0: a new direction is due)."""

    c: _Carry
    p: Array
    j: Array


def _where(mask: Array, new, old):
    """Leafwise ``where`` of two pytrees with a leading batch axis ``mask (B,)``."""
    return jax.tree.map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def _packed(tree):
    """``tree`` (leaves with a leading batch axis B) as one ``(B, F)`` float array, and the
    function taking such rows back to the tree: one gather instead of one per leaf."""
    leaves, treedef = jax.tree.flatten(tree)
    dtype = jnp.result_type(float)
    n = leaves[0].shape[0]
    flat = jnp.concatenate([a.reshape(n, -1).astype(dtype) for a in leaves], axis=1)
    sizes = [math.prod(a.shape[1:]) for a in leaves]
    ends = list(itertools.accumulate(sizes))

    def unpack(rows):
        parts = [rows[:, e - k:e] for e, k in zip(ends, sizes, strict=True)]
        return jax.tree.unflatten(treedef, [
            (x.astype(bool) if a.dtype == bool else x.astype(a.dtype)).reshape(
                (rows.shape[0],) + a.shape[1:]) for x, a in zip(parts, leaves, strict=True)])

    return flat, unpack


def _line_body(prs: _Problem, lc: _LineCarry, method: str, alphas: Array, stop: StopRule,
               fallback_step: float | None) -> _LineCarry:
    """One trial step of every problem of a batch (sequential backtracking, see solve_batch)."""
    c = lc.c
    live = ~c.done
    fresh = lc.j == 0
    p = jax.vmap(lambda q, t: _direction(q, t, method))(prs, c.theta)
    p = jnp.where(fresh[:, None], p, lc.p)
    if method == "gn":
        trial = jax.vmap(lambda q, t, d: _cost(q, t + d))(prs, c.theta, p)
        adv = jax.vmap(lambda cc, d, n: _advance(cc, d, n, jnp.asarray(True),
                                                 jnp.asarray(False), stop))(c, p, trial)
        return _LineCarry(_where(live, adv, c), p, lc.j)
    a = alphas[lc.j]
    trial = jax.vmap(lambda q, t, d, s: _cost(q, t + s * d))(prs, c.theta, p, a)
    ok = jnp.isfinite(trial) & (trial < c.cost)
    last = lc.j == alphas.shape[0] - 1
    fallback = method == "dgn" and fallback_step is not None
    if not fallback:  # trial steps shorter than step_tol are not tried (_long_enough)
        length = jnp.linalg.norm(p, axis=1)
        ok = ok & (a * length >= stop.step_tol)
        nxt = alphas[jnp.minimum(lc.j + 1, alphas.shape[0] - 1)]
        last = last | (nxt * length < stop.step_tol)
    # a non-finite direction gives non-finite trials at every step: fail at once
    fail = ~ok & (last | ~jnp.all(jnp.isfinite(p), axis=1))
    if fallback:
        fb = lax.cond(
            jnp.any(live & fail),
            lambda: jax.vmap(lambda q, t, d: _cost(q, t + fallback_step * d))(prs, c.theta, p),
            lambda: jnp.full(trial.shape, jnp.inf, trial.dtype))
        alpha = jnp.where(ok, a, fallback_step)
        new_cost = jnp.where(ok, trial, fb)
        no_progress = jnp.zeros_like(ok)
    else:  # no trial step decreases J: stop where it is (the cost at alpha = 0 is J(theta))
        alpha = jnp.where(ok, a, 0.0)
        new_cost = jnp.where(ok, trial, c.cost)
        no_progress = ~ok
    adv = jax.vmap(lambda cc, d, n, dec, nop: _advance(cc, d, n, dec, nop, stop))(
        c, alpha[:, None] * p, new_cost, ok, no_progress)
    moved = live & (ok | fail)
    return _LineCarry(_where(moved, adv, c), p, jnp.where(moved, 0, lc.j + live))


def solve_batch(
    y: Array,
    spec: mm.MeasurementSpec,
    noise,
    theta0: Array,
    *,
    method: str = "ml",
    stop: StopRule = DEFAULT_STOP,
    steps: tuple[float, ...] | None = None,
    fallback_step: float | None = 0.125,
    collinear_tol: float = 1e-6,
    cond_tol: float = 1e-12,
    max_range_factor: float = 10.0,
    tail: int = 32,
    pool: int | None = None,
    active: Array | None = None,
) -> StaticResult:
    """:func:`solve` on a batch of B problems, each stopping on its own (per-problem convergence).

    ``jax.vmap(solve)`` runs every problem of a batch until the slowest one stops, and evaluates
    every trial step of the line search: with a few problems needing 30-50 iterations where the
    median needs 5, the batch pays ~10x.  Here

    * the line search backtracks one trial step per loop step (alpha = 1 first, the next shorter
      one only where the last did not decrease J), so a problem pays for the trial steps it
      uses;
    * ``pool`` slots (default: all B) iterate; a slot whose problem stops takes the next waiting
      problem, so no slot waits for a slow neighbour (a work queue; ``pool`` 1,024 with B in the
      ten thousands keeps the slots busy);
    * once the queue is empty and at most ``pool / 8`` problems still run, those are gathered
      into a batch of ``pool / 8``, and at most ``tail`` into a batch of ``tail`` where they
      finish (the stragglers cost ``tail / pool`` per step).

    Iterates, stopping rule and results are those of ``jax.vmap(solve)`` (tested); ``jit`` it
    with the options static.

    Args:
        y: ``(B, M)``; spec: stack with a leading batch axis; noise: noise pytree with a leading
            batch axis; theta0: ``(B, 2)`` [m]; tail: size of the stragglers' batch (static,
            at most ``pool``); pool: number of slots (static, at most B; None: B);
            active: ``(B,)`` bool, the problems to solve (default all); an inactive one (e.g.
            padding of a fixed-size chunk) costs nothing and returns its start.  Other options as
            :func:`solve`.
    Returns:
        :class:`StaticResult` with a leading batch axis.
    """
    _check_method(method, noise)
    theta0 = jnp.asarray(theta0)
    if steps is None:
        steps = ML_STEPS if method == "ml" else DGN_STEPS
    alphas = jnp.asarray(steps, dtype=theta0.dtype)
    batch = theta0.shape[0]
    slots = batch if pool is None else max(1, min(int(pool), batch))
    tail = max(1, min(int(tail), slots))
    prs = jax.vmap(_make_problem)(y, spec, noise)
    c0 = jax.vmap(lambda pr, t0: _init(pr, t0, collinear_tol))(prs, theta0)
    if active is not None:
        c0 = c0._replace(done=c0.done | ~jnp.asarray(active, bool))
    fresh = lambda c: _LineCarry(c, jnp.zeros_like(c.theta), jnp.zeros_like(c.k))  # noqa: E731
    body = lambda pr, lc: _line_body(pr, lc, method, alphas, stop, fallback_step)  # noqa: E731
    take = lambda tree, i: jax.tree.map(lambda a: a[i], tree)  # noqa: E731
    running = lambda lc: jnp.sum(~lc.c.done)  # noqa: E731

    if slots == batch:  # every problem has its slot: no queue
        slot, slot_pr, lc = jnp.arange(batch), prs, fresh(c0)
    else:
        order = jnp.argsort(c0.done, stable=True)  # the problems to solve first
        n_live = jnp.sum(~c0.done)
        flat_pr, unpack_pr = _packed(prs)
        flat_c0, unpack_c0 = _packed(c0)
        row = lambda i: (unpack_pr(flat_pr[i]), unpack_c0(flat_c0[i]))  # noqa: E731
        slot = jnp.where(jnp.arange(slots) < n_live, order[:slots], batch)
        slot_pr, c = row(jnp.minimum(slot, batch - 1))
        lc = fresh(c._replace(done=c.done | (slot >= batch)))
        nxt, out = jnp.minimum(n_live, slots), c0

        def step(a):
            slot, slot_pr, lc, nxt, out = a
            was = ~lc.c.done
            lc = body(slot_pr, lc)
            fin = was & lc.c.done
            out = jax.tree.map(lambda o, n: o.at[jnp.where(fin, slot, batch)].set(n, mode="drop"),
                               out, lc.c)
            pos = nxt + jnp.cumsum(fin) - 1
            refill = fin & (pos < n_live)
            new = jnp.where(refill, order[jnp.clip(pos, 0, batch - 1)], batch)
            slot = jnp.where(fin, new, slot)
            new_pr, new_c = row(jnp.minimum(new, batch - 1))
            slot_pr = _where(refill, new_pr, slot_pr)
            lc = _where(refill, fresh(new_c), lc)
            return slot, slot_pr, lc, jnp.minimum(nxt + jnp.sum(fin), n_live), out

    # the pool while the queue lasts and more than ``mid`` problems run, then those in a batch
    # of ``mid`` while more than ``tail`` run, then the stragglers in a batch of ``tail``; loops
    # on the same slots one after the other (no gather between them: ``mid`` or ``tail`` is
    # the size the slots have already) are one loop, so their body is traced and compiled once
    mid = max(tail, slots // 8)

    def plain_loop(slot, slot_pr, lc, until):
        return lax.while_loop(lambda a: running(a[2]) > until,
                              lambda a: (a[0], a[1], body(a[1], a[2])), (slot, slot_pr, lc))

    if slots == batch:  # no queue: the pool's loop is a plain one, run with the stages below
        pending, slot_lc = mid, lc.c
    else:
        slot, slot_pr, lc, nxt, out = lax.while_loop(
            lambda a: (a[3] < n_live) | (running(a[2]) > mid), step,
            (slot, slot_pr, lc, nxt, out))
        pending = None
    for size, until in ((mid, tail), (tail, 0)):
        if size < slot.shape[0]:  # gather the running slots into a batch of ``size``
            if pending is not None:
                slot, slot_pr, lc = plain_loop(slot, slot_pr, lc, pending)
            idx = jnp.argsort(lc.c.done, stable=True)[:size]
            if slots == batch:
                slot_lc = jax.tree.map(lambda a, b, i=slot: a.at[i].set(b), slot_lc, lc.c)
            else:  # record every slot's problem (a slot without one has the index B: dropped)
                out = jax.tree.map(lambda o, n, i=slot: o.at[i].set(n, mode="drop"), out, lc.c)
            slot, lc, slot_pr = slot[idx], take(lc, idx), take(slot_pr, idx)
        pending = until
    slot, slot_pr, lc = plain_loop(slot, slot_pr, lc, pending)
    if slots == batch:  # no queue: slot i holds problem i
        out = jax.tree.map(lambda a, b: a.at[slot].set(b), slot_lc, lc.c)
    else:
        out = jax.tree.map(lambda o, n: o.at[slot].set(n, mode="drop"), out, lc.c)
    return jax.vmap(lambda pr, cc: _finish(pr, cc, cond_tol, collinear_tol, max_range_factor))(
        prs, out)


def _runaway(theta: Array, spec: mm.MeasurementSpec, factor: float) -> Array:
    """True when ``theta`` lies farther than ``factor`` x max(station spread, 1 km) from the
    centroid of the stations (and references) of the valid rows."""
    w = spec.mask.astype(theta.dtype)
    pts = jnp.concatenate([spec.station, spec.ref_station])
    uses_ref = spec.mask & (spec.kind == mm.TDOA)
    wp = jnp.concatenate([w, uses_ref.astype(theta.dtype)])
    tot = jnp.maximum(jnp.sum(wp), 1.0)
    centre = jnp.sum(wp[:, None] * pts, axis=0) / tot
    spread = jnp.sqrt(jnp.sum(wp * jnp.sum((pts - centre) ** 2, axis=1)) / tot)
    return jnp.linalg.norm(theta - centre) > factor * jnp.maximum(spread, 1000.0)


def steepest_descent(y, spec, noise, theta0, **kw) -> StaticResult:
    """Steepest descent (3.5); see :func:`solve` (default ``max_iter`` 500)."""
    kw.setdefault("stop", StopRule(max_iter=500))
    return solve(y, spec, noise, theta0, method="sd", **kw)


def gauss_newton(y, spec, noise, theta0, **kw) -> StaticResult:
    """Gauss-Newton (3.6); see :func:`solve`."""
    return solve(y, spec, noise, theta0, method="gn", **kw)


def damped_gauss_newton(y, spec, noise, theta0, **kw) -> StaticResult:
    """Damped Gauss-Newton with step halving over {1, 1/2, 1/4, 1/8} (3.7); see :func:`solve`."""
    return solve(y, spec, noise, theta0, method="dgn", **kw)


def spread_starts(theta0: Array, spec: mm.MeasurementSpec, num_ring: int = 6) -> Array:
    """Starting points for multi-start ML ``(2 + num_ring, 2)`` [m].

    ``theta0``, the centroid of the valid stations, and ``num_ring`` points on a circle around
    ``theta0`` of radius half the RMS distance of the stations from their centroid (at least 10 m).
    """
    w = spec.mask.astype(spec.station.dtype)
    tot = jnp.maximum(jnp.sum(w), 1.0)
    centre = jnp.sum(w[:, None] * spec.station, axis=0) / tot
    spread = jnp.sqrt(jnp.sum(w * jnp.sum((spec.station - centre) ** 2, axis=1)) / tot)
    radius = jnp.maximum(0.5 * spread, 10.0)
    ang = 2.0 * jnp.pi * jnp.arange(num_ring) / num_ring
    ring = theta0 + radius * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=1)
    return jnp.concatenate([theta0[None], centre[None], ring])


def grid_starts(
    y: Array,
    spec: mm.MeasurementSpec,
    noise,
    theta0: Array,
    *,
    num_grid: int = 41,
    num_best: int = 8,
    margin: float = 0.3,
) -> Array:
    """Starts for multi-start ML from a coarse grid search of J ``(4 + num_best, 2)`` [m].

    J is evaluated on a ``num_grid x num_grid`` grid over the valid stations' bounding box
    widened by ``margin`` of its size on every side (at least 100 m); the ``num_best`` grid
    points that are local minima of J in their 3x3 neighbourhood, lowest first, are returned
    after ``theta0``, the station centroid and two points of :func:`spread_starts`.  Under a
    mixture the likelihood has one basin per hypothesis of which rows are NLOS; the grid finds the
    basins that a local search from a Gaussian estimate misses.
    """
    pts, c, _ = _coarse_grid(y, spec, noise, num_grid, margin)
    best = jnp.argsort(_local_minima_score(c, num_grid))[:num_best]
    return jnp.concatenate([spread_starts(theta0, spec, 2), pts[best]])


def _coarse_grid(y, spec, noise, num_grid, margin):
    """Grid points ``(G^2, 2)``, J on them ``(G, G)`` and the spacing ``(2,)`` (see grid_starts)."""
    w = spec.mask[:, None]
    big = jnp.asarray(jnp.finfo(spec.station.dtype).max / 4, spec.station.dtype)
    lo = jnp.min(jnp.where(w, spec.station, big), axis=0)
    hi = jnp.max(jnp.where(w, spec.station, -big), axis=0)
    pad = jnp.maximum(margin * (hi - lo), 100.0)
    t = jnp.linspace(0.0, 1.0, num_grid)
    gx = lo[0] - pad[0] + t * (hi[0] - lo[0] + 2 * pad[0])
    gy = lo[1] - pad[1] + t * (hi[1] - lo[1] + 2 * pad[1])
    pts = jnp.stack(jnp.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    c = jax.vmap(lambda p: negative_log_likelihood(p, y, spec, noise))(pts)
    c = jnp.where(jnp.isfinite(c), c, jnp.inf).reshape(num_grid, num_grid)
    return pts, c, (hi - lo + 2 * pad) / (num_grid - 1)


def _local_minima_score(c, num_grid):
    """J at the grid's local minima (3x3 neighbourhood), +inf elsewhere ``(G^2,)``."""
    cp = jnp.pad(c, 1, constant_values=jnp.inf)
    neigh = jnp.stack([
        cp[1 + di:1 + di + num_grid, 1 + dj:1 + dj + num_grid]
        for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)
    ])
    is_min = jnp.all(c <= neigh, axis=0)
    return jnp.where(is_min, c, jnp.inf).reshape(-1)


def _best_start(res: StaticResult) -> StaticResult:
    """The start with the lowest objective among the converged ones (all, when none converged)."""
    score = jnp.where(res.converged, res.cost, jnp.inf)
    score = jnp.where(jnp.any(res.converged), score, jnp.where(jnp.isfinite(res.cost),
                                                               res.cost, jnp.inf))
    best = jnp.argmin(score)
    return jax.tree.map(lambda a: a[best], res)


def grid_search(
    y: Array,
    spec: mm.MeasurementSpec,
    noise,
    *,
    num_grid: int = 31,
    num_best: int = 3,
    num_fine: int = 7,
    margin: float = 0.3,
) -> Array:
    """The lowest point of J on a coarse grid refined around its best local minima ``(2,)`` [m].

    The coarse grid is that of :func:`grid_starts`; around each of its ``num_best`` lowest local
    minima a ``num_fine x num_fine`` grid spanning +- one coarse spacing is evaluated, and the
    lowest of all points is returned: a start inside the basin of the global minimum unless two
    basins are closer in depth than the fine grid resolves.  Costs
    ``num_grid^2 + num_best num_fine^2`` evaluations of J and no iteration.
    """
    pts, c, spacing = _coarse_grid(y, spec, noise, num_grid, margin)
    best = jnp.argsort(_local_minima_score(c, num_grid))[:num_best]
    t = jnp.linspace(-1.0, 1.0, num_fine)
    off = jnp.stack(jnp.meshgrid(t, t), axis=-1).reshape(-1, 2) * spacing
    fine = (pts[best][:, None, :] + off[None]).reshape(-1, 2)
    cf = jax.vmap(lambda p: negative_log_likelihood(p, y, spec, noise))(fine)
    cf = jnp.where(jnp.isfinite(cf), cf, jnp.inf)
    return fine[jnp.argmin(cf)]


def _drop_masks(num_rows: int, max_out: int):
    """``(S, M)`` bool keep-masks: all rows, and every set of 1..max_out rows left out."""
    from itertools import combinations

    out = [[True] * num_rows]
    for k in range(1, max_out + 1):
        for drop in combinations(range(num_rows), k):
            out.append([i not in drop for i in range(num_rows)])
    return jnp.asarray(out)


def subset_starts(
    y: Array,
    spec: mm.MeasurementSpec,
    noise,
    theta0: Array,
    *,
    max_out: int = 2,
    num_iter: int = 3,
    num_best: int = 2,
    num_keep: int | None = 6,
    min_separation: float = 1.0,
) -> Array:
    """Starts for robust ML from the LOS hypotheses of the rows ``(num_best, 2)`` [m] [N-39].

    Under a LOS/NLOS mixture the likelihood has about one basin per hypothesis of which rows are
    NLOS, and its minimum is near the least-squares fit of the other rows under their core
    components (:func:`core_components`).  For the full set and every set with 1..``max_out``
    rows left out (1 + M + M(M-1)/2 sets for ``max_out`` 2), a Gauss-Newton step on the kept
    rows, with residuals e_m - mu_m weighted by 1 / v_m, from two origins: ``theta0`` and the
    centroid of the valid rows' stations (a gross outlier can drag or throw ``theta0``
    kilometres off, from where a few steps do not come back); the first step of every set from
    one origin shares its residuals and Jacobian.  The ``num_keep`` first steps with the lowest
    J (all rows, the full mixture; None: all of them) take ``num_iter - 1`` more steps, and the
    ``num_best`` fits with the lowest J are returned, each at least ``min_separation`` [m] from
    the ones before it (the next best instead of a repeat of one basin; ``theta0`` where there
    is none).  Sets with fewer than 3 valid rows (nothing left to test the fit against) or a
    left-out padding row are skipped.  Fixed work, no iteration to wait for.
    """
    mu, v = core_components(noise.params)
    drop = _drop_masks(spec.mask.shape[0], max_out)
    keep = drop & spec.mask
    n_out = jnp.sum(~drop, axis=1)
    valid = (jnp.sum(keep, axis=1) >= 3) & (jnp.sum(spec.mask) - jnp.sum(keep, axis=1) == n_out)
    rows = spec.mask.astype(theta0.dtype)
    centroid = (rows @ spec.station) / jnp.maximum(jnp.sum(rows), 1.0)
    w = jnp.where(keep, 1.0 / v, 0.0)  # (S, M)

    def linear(th):  # core residual and Jacobian at th
        return mm.residual(y, th, spec) - mu, mm.jacobian_analytic(th, spec)

    def step(th, e, h, w):  # one Gauss-Newton step on the rows weighted by w
        info = (h * w[:, None]).T @ h
        info = info + jnp.finfo(th.dtype).eps * jnp.trace(info) * jnp.eye(2)
        return th + _inv2(info) @ (h.T @ (w * e))

    nll = jax.vmap(lambda t: negative_log_likelihood(t, y, spec, noise))

    def first(origin):  # every set's first step from one origin shares e and H
        e, h = linear(origin)
        return jax.vmap(lambda ww: step(origin, e, h, ww))(w)

    pts = jax.vmap(first)(jnp.stack([theta0, centroid])).reshape(-1, 2)  # (2 S, 2)
    valid = jnp.concatenate([valid, valid])
    ww = jnp.concatenate([w, w])

    def ranked(pts, cost, ok):
        return jnp.where(ok & jnp.isfinite(cost) & jnp.all(jnp.isfinite(pts), axis=1), cost,
                         jnp.inf)

    if num_keep is not None and num_keep < pts.shape[0]:  # continue the best first steps only
        keep_idx = jnp.argsort(ranked(pts, nll(pts), valid))[:num_keep]
        pts, valid, ww = pts[keep_idx], valid[keep_idx], ww[keep_idx]
    pts = lax.fori_loop(1, num_iter, lambda _, th: jax.vmap(
        lambda t, w_: step(t, *linear(t), w_))(th, ww), pts)
    cost = ranked(pts, nll(pts), valid)
    out = []
    for _ in range(num_best):  # the lowest J, then the lowest at least min_separation away
        b = jnp.argmin(cost)
        out.append(jnp.where(jnp.isfinite(cost[b]), pts[b], theta0))
        cost = jnp.where(jnp.linalg.norm(pts - pts[b], axis=1) < min_separation, jnp.inf, cost)
    return jnp.stack(out)


def distinct_starts(starts: Array, min_separation: float = 1.0) -> Array:
    """Which starts ``(S, 2)`` are at least ``min_separation`` [m] from every earlier one ``(S,)``.

    Two starts closer than that lie in one basin of J and give the same solve; the repeats need
    not be solved (``active`` of :func:`maximum_likelihood_batch`).
    """
    d = jnp.linalg.norm(starts[:, None] - starts[None], axis=-1)
    earlier = jnp.tril(jnp.ones(d.shape, bool), k=-1)
    return ~jnp.any(earlier & (d < min_separation), axis=1)


def maximum_likelihood(
    y: Array, spec: mm.MeasurementSpec, noise, starts: Array, **kw
) -> StaticResult:
    """ML (3.2a) from several starts (``vmap``), keeping the lowest objective (multi-start).

    Args:
        starts: ``(num_starts, 2)`` initial positions [m], e.g. :func:`spread_starts` of a WLS or
            GN estimate.  Results that did not converge are only kept when none did.
        **kw: passed to :func:`solve`.
    """
    res = jax.vmap(lambda t0: solve(y, spec, noise, t0, method="ml", **kw))(jnp.asarray(starts))
    return _best_start(res)


def maximum_likelihood_batch(
    y: Array, spec: mm.MeasurementSpec, noise, starts: Array, *, tail: int = 32,
    active: Array | None = None, **kw
) -> StaticResult:
    """:func:`maximum_likelihood` on B problems with S starts each, per-start convergence.

    The B x S (problem, start) pairs are one batch of :func:`solve_batch`, so no start waits for
    the slowest; the best start of every problem is kept by the rule of
    :func:`maximum_likelihood` (equal to ``vmap(maximum_likelihood)``, tested).

    Args:
        y: ``(B, M)``; spec, noise: with a leading batch axis B; starts: ``(B, S, 2)`` [m];
        tail: stragglers' batch size of :func:`solve_batch`; active: ``(B,)`` bool, the
        problems to solve (the others return their first start), or ``(B, S)``, the starts to
        solve (a start not solved is not a candidate, e.g. a repeat, :func:`distinct_starts`);
        **kw: passed to :func:`solve_batch` (e.g. ``pool``).
    Returns:
        :class:`StaticResult` with a leading batch axis B.
    """
    starts = jnp.asarray(starts)
    b, s = starts.shape[:2]
    rep = jax.tree.map(lambda a: jnp.repeat(a, s, axis=0), (y, spec, noise))
    if active is not None:
        active = jnp.asarray(active, bool)
        active = jnp.broadcast_to(active[:, None] if active.ndim == 1 else active, (b, s))
        kw["active"] = active.reshape(b * s)
    res = solve_batch(*rep, starts.reshape(b * s, 2), method="ml", tail=tail, **kw)
    res = jax.tree.map(lambda a: a.reshape((b, s) + a.shape[1:]), res)
    if active is not None:  # a start not solved is no candidate (unless none of them is)
        skip = ~active & jnp.any(active, axis=1, keepdims=True)
        res = res._replace(converged=res.converged & ~skip,
                           cost=jnp.where(skip, jnp.inf, res.cost))
    return jax.vmap(_best_start)(res)


def core_components(params: MixtureParams) -> tuple[Array, Array]:
    """Mean and variance of each row's *core* component ``(M,)``, ``(M,)``.

    The core is the component with the highest peak density pi_k / sqrt(v_k): under a LOS/NLOS
    mixture the LOS component, the one a line-of-sight error follows.
    """
    v = params.covariances[..., 0, 0]
    peak = jnp.log(params.weights) - 0.5 * jnp.log(v)
    k = jnp.argmax(peak, axis=-1)
    take = lambda a: jnp.take_along_axis(a, k[..., None], axis=-1)[..., 0]  # noqa: E731
    return take(params.means[..., 0]), take(v)


def looks_gaussian(y: Array, spec: mm.MeasurementSpec, noise, theta: Array, *,
                   z: float = 2.326) -> Array:
    """Whether the residuals at ``theta`` are consistent with every row's core component.

    Test [N-39]: T = sum_m (e_m - mu_m)^2 / v_m over the valid rows (mu_m, v_m of
    :func:`core_components`) against the upper 1 % point of chi^2 with n - 2 degrees of freedom
    (n valid rows; a least-squares fit of the 2 coordinates), by the Wilson-Hilferty
    approximation q = k (1 - 2/(9k) + z sqrt(2/(9k)))^3 (``z`` = the normal quantile, 2.326 for
    1 %).  Problems with n <= 2 rows pass (nothing to test).  Where it fails, some row is off its
    core (NLOS), and the likelihood may have a basin per hypothesis of which rows are: those
    problems get a start search; LOS-like ones one Newton solve from ``theta``.

    Args:
        y: ``(M,)``; spec: the stack; noise: :class:`MixtureNoise`; theta: ``(2,)`` [m], e.g. the
            Gauss-Newton estimate.
    Returns:
        bool scalar.
    """
    mu, v = core_components(noise.params)
    e = mm.residual(y, theta, spec)
    t = jnp.sum(jnp.where(spec.mask, (e - mu) ** 2 / v, 0.0))
    k = jnp.maximum(jnp.sum(spec.mask) - 2, 1).astype(t.dtype)
    q = k * (1.0 - 2.0 / (9.0 * k) + z * jnp.sqrt(2.0 / (9.0 * k))) ** 3
    return (jnp.sum(spec.mask) <= 2) | (jnp.isfinite(t) & (t <= q))


# ---------------------------------------------------------------------------------------------
# Linearised WLS (2.10)-(2.12)
# ---------------------------------------------------------------------------------------------


def _wls_solve(h, yv, wmat, valid, n_min, cond_tol):
    """Solve (H^T W H) x = H^T W Y on the valid rows; return x, B = (H^T W H)^-1, W, status."""
    p = h.shape[1]
    vm = valid[:, None] & valid[None, :]
    wmat = jnp.where(vm, wmat, 0.0)
    a = h.T @ wmat @ h
    a = 0.5 * (a + a.T)
    ev = jnp.linalg.eigvalsh(a)
    ok = (ev[0] > cond_tol * ev[-1]) & (ev[0] > 0)
    safe = jnp.where(ok, a, jnp.eye(p, dtype=a.dtype))
    chol = jnp.linalg.cholesky(safe)
    x = jsl.cho_solve((chol, True), h.T @ wmat @ yv)
    bread = jsl.cho_solve((chol, True), jnp.eye(p, dtype=a.dtype))
    n = jnp.sum(valid)
    status = jnp.where(n < n_min, TOO_FEW, jnp.where(ok, OK, SINGULAR))
    return x, bread, wmat, status


def _linear_cost(h, yv, x, wmat):
    """1/2 (Y - H x)^T W (Y - H x): the WLS objective at the solution."""
    r = yv - h @ x
    return 0.5 * r @ wmat @ r


def _sandwich(h, bread, wmat, cmat, valid):
    """First-order covariance of the WLS estimate, B H^T W C W H B, C = equation-error cov."""
    vm = valid[:, None] & valid[None, :]
    meat = h.T @ wmat @ jnp.where(vm, cmat, 0.0) @ wmat @ h
    cov = bread @ meat @ bread
    return 0.5 * (cov + cov.T)


def _masked_inv(r, valid):
    """Inverse of a covariance restricted to the valid rows (identity on the others), 0 outside."""
    m = r.shape[0]
    vm = valid[:, None] & valid[None, :]
    rr = jnp.where(vm, r, jnp.eye(m, dtype=r.dtype))
    chol = jnp.linalg.cholesky(rr)
    w = jsl.cho_solve((chol, True), jnp.eye(m, dtype=r.dtype))
    return jnp.where(vm, w, 0.0)


def _first_valid(mask):
    return jnp.argmax(mask)


def _result(theta, cov, status, cost):
    return StaticResult(theta, cov, status == OK, jnp.asarray(0), status, cost, jnp.asarray(0))


def _check_weights(weights):
    if weights not in ("thesis", "identity", "propagated"):
        raise ValueError(f"weights must be thesis, identity or propagated, got {weights!r}")


def wls_toa(
    ranges: Array,
    stations: Array,
    sigma: Array,
    mask: Array | None = None,
    *,
    weights: str = "thesis",
    cond_tol: float = 1e-12,
    collinear_tol: float = 1e-6,
) -> StaticResult:
    """TOA lateration by linear WLS (2.10a-c), the first valid station as reference.

    Rows i = 2..N: H_i = (l^(i) - l^(1))^T, Y_i = 1/2 (r_1^2 - r_i^2 + ||l^(i)||^2 - ||l^(1)||^2).
    ``weights`` [A-3]: ``"thesis"`` W = diag(sigma_i^2)^-1 (raw range variances of the rows),
    ``"identity"``, ``"propagated"`` W = C^-1 with C = diag(r_i^2 sigma_i^2) + r_1^2 sigma_1^2 11^T
    (first-order covariance of the Y_i errors).  Needs N >= 3 non-collinear stations.

    Args:
        ranges: ``(N,)`` one-way ranges [m]; stations: ``(N, 2)`` [m]; sigma: ``(N,)`` range error
        stds [m]; mask: ``(N,)`` bool valid rows.
    Returns:
        :class:`StaticResult`; cov is the first-order (sandwich) covariance B H^T W C W H B,
        B = (H^T W H)^-1, with C the propagated equation-error covariance (exact for any W).
    """
    _check_weights(weights)
    ranges = jnp.asarray(ranges)
    stations = jnp.asarray(stations, ranges.dtype)
    sigma = jnp.broadcast_to(jnp.asarray(sigma, ranges.dtype), ranges.shape)
    mask = jnp.ones(ranges.shape, bool) if mask is None else jnp.asarray(mask, bool)
    i1 = _first_valid(mask)
    valid = mask.at[i1].set(False)
    l1, r1 = stations[i1], ranges[i1]
    h = stations - l1
    sq = jnp.sum(stations**2, axis=1)
    yv = 0.5 * (r1**2 - ranges**2 + sq - sq[i1])
    n = ranges.shape[0]
    c = jnp.diag(ranges**2 * sigma**2) + (r1 * sigma[i1]) ** 2 * jnp.ones((n, n))
    if weights == "identity":
        wmat = jnp.eye(n, dtype=ranges.dtype)
    elif weights == "thesis":
        wmat = jnp.diag(1.0 / sigma**2)
    else:
        wmat = _masked_inv(c, valid)
    theta, bread, wmat, status = _wls_solve(h, yv, wmat, valid, 2, cond_tol)
    cov = _sandwich(h, bread, wmat, c, valid)
    cost = _linear_cost(h, yv, theta, wmat)
    spec = mm.make_spec(jnp.zeros(n, jnp.int32), stations, mask=mask, dtype=ranges.dtype)
    geo = geometry_status(spec, min_rows=3, collinear_tol=collinear_tol)
    return _result(theta, cov, jnp.where(geo != OK, geo, status), cost)


def wls_tdoa(
    tdoas: Array,
    stations: Array,
    ref_station: Array,
    cov: Array,
    mask: Array | None = None,
    *,
    weights: str = "thesis",
    cond_tol: float = 1e-12,
) -> StaticResult:
    """TDOA hyperbolic positioning by linear WLS with the extra range unknown r_ref (2.11a-d).

    All TDOAs d_i = r_i - r_ref share one reference station.  Unknowns (theta_x, theta_y, r_ref):
    H_i = (l^(i) - l_ref, d_i), Y_i = 1/2 (||l^(i)||^2 - ||l_ref||^2 - d_i^2).  ``weights``
    [A-3]: ``"thesis"`` W = R^-1 (``cov`` of the TDOAs), ``"identity"``, ``"propagated"``:
    the equation error is -r_i e_i, so C = diag(r_i) R diag(r_i) with r_i from a first
    (thesis-weighted) solution.  Needs 3 TDOAs (4 stations).

    Args:
        tdoas: ``(N,)`` range differences [m]; stations: ``(N, 2)``; ref_station: ``(2,)``;
        cov: ``(N, N)`` TDOA covariance [m^2] (e.g. :func:`toapos.models.measurements.
        tdoa_covariance`); mask: ``(N,)``.
    """
    _check_weights(weights)
    d = jnp.asarray(tdoas)
    stations = jnp.asarray(stations, d.dtype)
    ref = jnp.asarray(ref_station, d.dtype)
    mask = jnp.ones(d.shape, bool) if mask is None else jnp.asarray(mask, bool)
    n = d.shape[0]
    h = jnp.concatenate([stations - ref, d[:, None]], axis=1)
    yv = 0.5 * (jnp.sum(stations**2, axis=1) - ref @ ref - d**2)
    w_thesis = _masked_inv(jnp.asarray(cov, d.dtype), mask)
    if weights == "identity":
        wmat = jnp.eye(n, dtype=d.dtype)
    else:
        wmat = w_thesis
    x, bread, wmat, status = _wls_solve(h, yv, wmat, mask, 3, cond_tol)
    ri = jnp.linalg.norm(x[:2] - stations, axis=1)
    cp = ri[:, None] * jnp.asarray(cov, d.dtype) * ri[None, :]
    if weights == "propagated":
        x, bread, wmat, status = _wls_solve(h, yv, _masked_inv(cp, mask), mask, 3, cond_tol)
        ri = jnp.linalg.norm(x[:2] - stations, axis=1)
        cp = ri[:, None] * jnp.asarray(cov, d.dtype) * ri[None, :]
    c = _sandwich(h, bread, wmat, cp, mask)
    return _result(x[:2], c[:2, :2], status, _linear_cost(h, yv, x, wmat))


def wls_aoa(
    angles: Array,
    stations: Array,
    sigma: Array,
    mask: Array | None = None,
    *,
    weights: str = "thesis",
    cond_tol: float = 1e-12,
) -> StaticResult:
    """AOA angulation by linear WLS (2.12b-c).

    H_i = (-sin a_i, cos a_i), Y_i = l_y cos a_i - l_x sin a_i.  ``weights`` [A-3]:
    ``"thesis"`` W = diag(sigma_i^-2), ``"identity"``, ``"propagated"``: the equation error is
    r_i e_i, so W = diag(r_i^-2 sigma_i^-2) with r_i from a first solution.  Needs 2 non-parallel
    bearings (else ``SINGULAR``).

    Args:
        angles: ``(N,)`` bearings [rad]; stations: ``(N, 2)`` [m]; sigma: ``(N,)`` [rad].
    """
    _check_weights(weights)
    a = jnp.asarray(angles)
    stations = jnp.asarray(stations, a.dtype)
    sigma = jnp.broadcast_to(jnp.asarray(sigma, a.dtype), a.shape)
    mask = jnp.ones(a.shape, bool) if mask is None else jnp.asarray(mask, bool)
    s, co = jnp.sin(a), jnp.cos(a)
    h = jnp.stack([-s, co], axis=1)
    yv = stations[:, 1] * co - stations[:, 0] * s
    n = a.shape[0]
    w_thesis = jnp.diag(1.0 / sigma**2)
    wmat = jnp.eye(n, dtype=a.dtype) if weights == "identity" else w_thesis
    x, bread, wmat, status = _wls_solve(h, yv, wmat, mask, 2, cond_tol)
    ri = jnp.linalg.norm(x - stations, axis=1)
    if weights == "propagated":
        x, bread, wmat, status = _wls_solve(
            h, yv, jnp.diag(1.0 / (ri * sigma) ** 2), mask, 2, cond_tol
        )
        ri = jnp.linalg.norm(x - stations, axis=1)
    c = _sandwich(h, bread, wmat, jnp.diag((ri * sigma) ** 2), mask)
    return _result(x, c, status, _linear_cost(h, yv, x, wmat))
