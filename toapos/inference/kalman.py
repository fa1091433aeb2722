"""Kalman filter family: KF (Algorithm 1), EKF (Algorithm 2), iterated EKF ([N-7]), UT (Alg. 3).

Every filter is a pure function driven by ``lax.scan``: the carry holds the predicted Gaussian
``N(x_{k|k-1}, P_{k|k-1})``; each step conditions on the measurement ``y_k`` (3.16 / 3.19), then
predicts (3.17 / 3.20).  The initial ``(mean, cov)`` is ``x_{1|0} = x_0, P_{1|0} = P_0`` as in
Algorithms 1-2, so the first step performs no time update.

Conventions:

* Measurement updates are in Joseph form, ``P = (I - K H) P (I - K H)^T + K R K^T``, and
  symmetrised; ``S`` is factored by Cholesky, never inverted.
* Missing measurements are masks: ``masks[k, j] = False`` drops component ``j`` of ``y_k`` (its
  row of ``H`` and its residual are zeroed and its block of ``R`` replaced by the identity, which
  decouples it exactly).  A fully masked step is a prediction only and adds 0 to the likelihood.
* The innovation log-likelihood ``log N(y_k; y_{k|k-1}, S_k)`` of the kept components is summed
  into ``log_likelihood`` (needed by the filter bank, eq. 5.15a).
* Optional innovation gating ([N-5]): ``gate="vector"`` rejects the whole step when
  ``nu^T S^{-1} nu > chi2_{m, p}`` (``m`` = kept components), ``gate="component"`` rejects each
  component with ``nu_j^2 / S_jj > chi2_{1, p}`` and re-forms ``S`` from the rest.  The decision
  per step is reported in ``FilterResult.accepted``.

Shapes: ``state_dim`` = n, ``num_measurements`` = m, ``num_timesteps`` = T.  Model matrices may be
fixed ``(m, n)`` / ``(m, m)`` or per step ``(T, m, n)`` / ``(T, m, m)``.

Example:
    >>> dyn = constant_velocity(1.0, 1.0)                                   # doctest: +SKIP
    >>> res = kalman_filter(x0, P0, dyn, jnp.eye(2, 4), 25.0 * jnp.eye(2), ys)
    >>> res.filtered_means.shape, float(res.log_likelihood)
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import cho_solve

from toapos.models.dynamics import LinearDynamics

__all__ = [
    "FilterResult",
    "UTResult",
    "predict",
    "condition_on",
    "kalman_filter",
    "extended_kalman_filter",
    "unscented_transform",
    "gate_thresholds",
    "SmootherResult",
    "rts_smoother",
]

_LOG_2PI = float(np.log(2.0 * np.pi))


class FilterResult(NamedTuple):
    """Output of :func:`kalman_filter` / :func:`extended_kalman_filter`.

    Attributes:
        filtered_means: ``(T, n)`` ``x_{k|k}``.
        filtered_covs: ``(T, n, n)`` ``P_{k|k}``.
        predicted_means: ``(T, n)`` ``x_{k|k-1}`` (the prior used at step k).
        predicted_covs: ``(T, n, n)`` ``P_{k|k-1}``.
        log_likelihood: ``()`` sum of the innovation log-likelihoods.
        step_log_likelihoods: ``(T,)`` ``log N(y_k; y_{k|k-1}, S_k)`` of the kept components.
        accepted: ``(T, m)`` bool, components actually used (mask and gate).
        num_iterations: ``(T,)`` int, linearisation passes of the measurement update (1 for KF/EKF).
    """

    filtered_means: jnp.ndarray
    filtered_covs: jnp.ndarray
    predicted_means: jnp.ndarray
    predicted_covs: jnp.ndarray
    log_likelihood: jnp.ndarray
    step_log_likelihoods: jnp.ndarray
    accepted: jnp.ndarray
    num_iterations: jnp.ndarray


class UTResult(NamedTuple):
    """Output of :func:`unscented_transform` (Algorithm 3, eqs. 5.6-5.9).

    Attributes:
        mean: ``(p,)`` transformed mean (5.9a).
        cov: ``(p, p)`` transformed covariance (5.9b), repaired to PSD if needed.
        cross_cov: ``(n, p)`` cross-covariance of input and output.
        sigma_points: ``(2n+1, p)`` propagated sigma points.
        repaired: ``()`` bool, True when the covariance was not PSD and eigenvalues were clipped.
    """

    mean: jnp.ndarray
    cov: jnp.ndarray
    cross_cov: jnp.ndarray
    sigma_points: jnp.ndarray
    repaired: jnp.ndarray


def _symmetrise(P):
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


def predict(mean, cov, F, Q):
    """Time update ``x' = F x``, ``P' = F P F^T + Q`` (3.17a-b).

    Args:
        mean: ``(n,)``; cov: ``(n, n)``; F: ``(n, n)``; Q: ``(n, n)``.
    """
    return F @ mean, _symmetrise(F @ cov @ F.T + Q)


def _masked_model(H, R, residual, mask):
    """Zero masked rows of H and residual; replace masked blocks of R by the identity."""
    m = residual.shape[-1]
    H_m = jnp.where(mask[:, None], H, 0.0)
    r_m = jnp.where(mask, residual, 0.0)
    both = mask[:, None] & mask[None, :]
    R_m = jnp.where(both, R, jnp.eye(m, dtype=R.dtype))
    return H_m, R_m, r_m


def _innovation(cov, H_m, R_m):
    S = _symmetrise(H_m @ cov @ H_m.T + R_m)
    return S, jnp.linalg.cholesky(S)


def condition_on(mean, cov, H, R, residual, mask=None):
    """Measurement update with Gaussian identity ``p(x | y) ∝ N(y; H x + c, R) N(x; m, P)`` (3.16).

    ``residual`` is the innovation ``nu = y - y_{k|k-1}`` (for the KF ``y - H m``, for the EKF
    ``y - h(m)``).  Joseph-form covariance, Cholesky solves.

    Args:
        mean: ``(n,)`` prior mean; cov: ``(n, n)`` prior covariance.
        H: ``(m, n)`` measurement matrix (Jacobian); R: ``(m, m)`` noise covariance.
        residual: ``(m,)`` innovation.
        mask: ``(m,)`` bool, components to use (default all).

    Returns:
        ``(mean, cov, log_lik, gain)``: posterior ``(n,)``, ``(n, n)``, the innovation
        log-likelihood ``log N(nu; 0, S)`` over the kept components, and the gain ``(n, m)``.
    """
    if mask is None:
        mask = jnp.ones(residual.shape, dtype=bool)
    H_m, R_m, r_m = _masked_model(H, R, residual, mask)
    S, L = _innovation(cov, H_m, R_m)
    K = cho_solve((L, True), H_m @ cov).T
    n = mean.shape[-1]
    I_KH = jnp.eye(n, dtype=cov.dtype) - K @ H_m
    new_cov = _symmetrise(I_KH @ cov @ I_KH.T + K @ R_m @ K.T)
    new_mean = mean + K @ r_m
    alpha = jax.scipy.linalg.solve_triangular(L, r_m, lower=True)
    m_eff = jnp.sum(mask)
    log_lik = -0.5 * alpha @ alpha - jnp.sum(jnp.log(jnp.diag(L))) - 0.5 * m_eff * _LOG_2PI
    return new_mean, new_cov, log_lik, K


def gate_thresholds(num_measurements: int, probability: float, kind: str) -> np.ndarray:
    """Chi-square gate thresholds ([N-5]): ``(m+1,)`` for ``kind="vector"``, ``(1,)`` else.

    Entry ``j`` of the vector table is ``chi2_{j, p}`` (entry 0 is +inf: nothing to test).
    """
    from scipy.stats import chi2

    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {probability}")
    if kind == "vector":
        dof = np.arange(num_measurements + 1)
        thr = np.where(dof > 0, chi2.ppf(probability, np.maximum(dof, 1)), np.inf)
        return thr
    if kind == "component":
        return np.array([chi2.ppf(probability, 1)])
    raise ValueError(f"gate must be 'vector' or 'component', got {kind!r}")


def _gate(cov, H, R, residual, mask, thresholds, kind):
    """Accepted components after the chi-square innovation test ([N-5])."""
    if thresholds is None:
        return mask
    H_m, R_m, r_m = _masked_model(H, R, residual, mask)
    S, L = _innovation(cov, H_m, R_m)
    thr = jnp.asarray(thresholds, dtype=cov.dtype)
    if kind == "vector":
        alpha = jax.scipy.linalg.solve_triangular(L, r_m, lower=True)
        d2 = alpha @ alpha
        ok = d2 <= thr[jnp.sum(mask)]
        return mask & ok
    z2 = r_m**2 / jnp.diag(S)
    return mask & (z2 <= thr[0])


def _gate_with_guard(gated, mask, g_on, misses, max_misses):
    """Apply the gate unless ``max_misses`` consecutive steps had every measurement rejected.

    Returns ``(accepted, new_misses)``; a forced step accepts the whole (masked) vector.
    """
    force = misses >= max_misses
    acc = jnp.where(g_on & ~force, gated, mask)
    any_obs = jnp.any(mask)
    any_acc = jnp.any(acc)
    new = jnp.where(any_acc, 0, jnp.where(any_obs, misses + 1, misses))
    return acc, new


def _per_step(a, num_timesteps, ndim):
    """Broadcast a fixed model matrix to ``(T, ...)`` (no copy when already per step)."""
    a = jnp.asarray(a)
    if a.ndim == ndim:
        return jnp.broadcast_to(a, (num_timesteps, *a.shape))
    return a


def _masks_or_all(masks, emissions):
    if masks is None:
        return jnp.ones(emissions.shape, dtype=bool)
    return jnp.asarray(masks, dtype=bool)


@partial(jax.jit, static_argnames=("gate", "gate_probability", "gate_max_misses"))
def kalman_filter(
    initial_mean,
    initial_cov,
    dynamics: LinearDynamics,
    H,
    R,
    emissions,
    masks=None,
    *,
    gate_probability: float | None = None,
    gate: str = "vector",
    gate_steps=None,
    gate_max_misses: int | None = None,
) -> FilterResult:
    """Kalman filter, Algorithm 1 (eqs. 3.16-3.17), over ``lax.scan``.

    Args:
        initial_mean: ``(n,)`` ``x_{1|0}``.
        initial_cov: ``(n, n)`` ``P_{1|0}``.
        dynamics: :class:`LinearDynamics` with ``(n, n)`` (or ``(T, n, n)``) ``F``, ``Q``.
        H: ``(m, n)`` or ``(T, m, n)``.
        R: ``(m, m)`` or ``(T, m, m)``.
        emissions: ``(T, m)`` measurements ``y_k`` (values at masked entries are ignored, NaN ok).
        masks: ``(T, m)`` bool, True = observed (default all).
        gate_probability: chi-square gate probability (e.g. 0.99) or None for no gating.
        gate: ``"vector"`` or ``"component"`` ([N-5]).
        gate_steps: ``(T,)`` bool, steps where the gate applies (default all), e.g. False during
            a warm-up so that a poor prior cannot lock every measurement out.
        gate_max_misses: after this many consecutive steps with every measurement rejected the
            next step is accepted whole (track-loss guard, [N-6]); None = never.

    Returns:
        :class:`FilterResult`.
    """
    T, m = emissions.shape
    gate_steps = jnp.ones(T, bool) if gate_steps is None else jnp.asarray(gate_steps, bool)
    thresholds = None if gate_probability is None else gate_thresholds(m, gate_probability, gate)
    Fs = _per_step(dynamics.F, T, 2)
    Qs = _per_step(dynamics.Q, T, 2)
    Hs = _per_step(H, T, 2)
    Rs = _per_step(R, T, 2)
    masks = _masks_or_all(masks, emissions)
    ys = jnp.where(masks, emissions, 0.0)

    max_misses = 2**30 if gate_max_misses is None else int(gate_max_misses)

    def step(carry, inputs):
        mean, cov, ll, misses = carry
        F, Q, H_k, R_k, y, mask, g_on = inputs
        residual = y - H_k @ mean
        gated = _gate(cov, H_k, R_k, residual, mask, thresholds, gate)
        acc, misses = _gate_with_guard(gated, mask, g_on, misses, max_misses)
        f_mean, f_cov, step_ll, _ = condition_on(mean, cov, H_k, R_k, residual, acc)
        p_mean, p_cov = predict(f_mean, f_cov, F, Q)
        out = (f_mean, f_cov, mean, cov, step_ll, acc)
        return (p_mean, p_cov, ll + step_ll, misses), out

    init = (jnp.asarray(initial_mean), jnp.asarray(initial_cov), jnp.zeros((), ys.dtype),
            jnp.zeros((), jnp.int32))  # fmt: skip
    (_, _, ll, _), outs = lax.scan(step, init, (Fs, Qs, Hs, Rs, ys, masks, gate_steps))
    f_m, f_P, p_m, p_P, step_ll, acc = outs
    return FilterResult(f_m, f_P, p_m, p_P, ll, step_ll, acc, jnp.ones(T, dtype=jnp.int32))


def _iterated_update(mean, cov, y, h, spec, R, mask, num_iter, tol):
    """Iterated EKF measurement update ([N-7]); ``num_iter = 1`` is the EKF update (3.19).

    Iterates ``x^{(i+1)} = x_{k|k-1} + K_i [y - h(x^{(i)}) - H_i (x_{k|k-1} - x^{(i)})]`` until
    ``||x^{(i+1)} - x^{(i)}|| < tol`` or ``num_iter`` passes.  The likelihood is that of the
    first linearisation (the EKF innovation ``y - h(x_{k|k-1})``).
    """
    jac = jax.jacfwd(h)

    def one(x_lin):
        H_i = jac(x_lin, spec)
        residual = y - h(x_lin, spec) - H_i @ (mean - x_lin)
        new_mean, new_cov, ll, _ = condition_on(mean, cov, H_i, R, residual, mask)
        return new_mean, new_cov, ll

    x1, P1, ll0 = one(mean)
    if num_iter == 1:
        return x1, P1, ll0, jnp.ones((), jnp.int32)

    def cond(c):
        i, _, _, delta = c
        return (i < num_iter) & (delta >= tol)

    def body(c):
        i, x, _, _ = c
        x_new, P_new, _ = one(x)
        return i + 1, x_new, P_new, jnp.linalg.norm(x_new - x)

    delta0 = jnp.linalg.norm(x1 - mean)
    i, x, P, _ = lax.while_loop(cond, body, (jnp.ones((), jnp.int32), x1, P1, delta0))
    return x, P, ll0, i


@partial(
    jax.jit,
    static_argnames=("h", "f", "num_iter", "gate", "gate_probability", "gate_max_misses"),
)
def extended_kalman_filter(
    initial_mean,
    initial_cov,
    dynamics: LinearDynamics,
    h: Callable,
    R,
    emissions,
    specs=None,
    masks=None,
    *,
    f: Callable | None = None,
    num_iter: int = 1,
    tol: float = 1e-3,
    gate_probability: float | None = None,
    gate: str = "vector",
    gate_steps=None,
    gate_max_misses: int | None = None,
) -> FilterResult:
    """Extended Kalman filter, Algorithm 2 (3.19-3.20); iterated EKF when ``num_iter > 1``.

    Jacobians by ``jax.jacfwd``.  The measurement model is ``y_k = h(x_k, spec_k) + e_k``.

    Args:
        initial_mean: ``(n,)`` ``x_{1|0}``; initial_cov: ``(n, n)`` ``P_{1|0}``.
        dynamics: ``Q`` (and ``F`` when ``f`` is None) of the motion model, fixed or per step.
        h: ``h(state (n,), spec) -> (m,)`` measurement function (static: a module-level function).
        R: ``(m, m)`` or ``(T, m, m)`` measurement-noise covariance.
        emissions: ``(T, m)``.
        specs: pytree with leading axis T passed to ``h`` per step (stations, kinds...), or None.
        masks: ``(T, m)`` bool, True = observed.
        f: optional nonlinear ``f(state) -> state``; None uses the linear ``dynamics.F``.
        num_iter: linearisation passes per update ([N-7]: 10 for the IEKF).
        tol: IEKF stopping tolerance on the state change ([N-7]: 1e-3).
        gate_probability, gate: chi-square innovation gating ([N-5]), evaluated at the prior.
        gate_steps: ``(T,)`` bool, steps where the gate applies (default all).
        gate_max_misses: consecutive all-rejected steps before a forced update (None = never).

    Returns:
        :class:`FilterResult`.
    """
    T, m = emissions.shape
    gate_steps = jnp.ones(T, bool) if gate_steps is None else jnp.asarray(gate_steps, bool)
    thresholds = None if gate_probability is None else gate_thresholds(m, gate_probability, gate)
    Fs = _per_step(dynamics.F, T, 2)
    Qs = _per_step(dynamics.Q, T, 2)
    Rs = _per_step(R, T, 2)
    masks = _masks_or_all(masks, emissions)
    ys = jnp.where(masks, emissions, 0.0)
    specs_xs = jnp.zeros(T) if specs is None else specs
    h_s = (lambda x, s: h(x)) if specs is None else h

    max_misses = 2**30 if gate_max_misses is None else int(gate_max_misses)

    def step(carry, inputs):
        mean, cov, ll, misses = carry
        F, Q, R_k, y, mask, spec, g_on = inputs
        H0 = jax.jacfwd(h_s)(mean, spec)
        residual0 = y - h_s(mean, spec)
        gated = _gate(cov, H0, R_k, residual0, mask, thresholds, gate)
        acc, misses = _gate_with_guard(gated, mask, g_on, misses, max_misses)
        f_mean, f_cov, step_ll, iters = _iterated_update(
            mean, cov, y, h_s, spec, R_k, acc, num_iter, tol
        )
        if f is None:
            p_mean, p_cov = predict(f_mean, f_cov, F, Q)
        else:
            Fk = jax.jacfwd(f)(f_mean)
            p_mean, p_cov = f(f_mean), _symmetrise(Fk @ f_cov @ Fk.T + Q)
        out = (f_mean, f_cov, mean, cov, step_ll, acc, iters)
        return (p_mean, p_cov, ll + step_ll, misses), out

    init = (jnp.asarray(initial_mean), jnp.asarray(initial_cov), jnp.zeros((), ys.dtype),
            jnp.zeros((), jnp.int32))  # fmt: skip
    (_, _, ll, _), outs = lax.scan(step, init, (Fs, Qs, Rs, ys, masks, specs_xs, gate_steps))
    f_m, f_P, p_m, p_P, step_ll, acc, iters = outs
    return FilterResult(f_m, f_P, p_m, p_P, ll, step_ll, acc, iters)


class SmootherResult(NamedTuple):
    """Output of :func:`rts_smoother`.

    Attributes:
        smoothed_means: ``(T, n)`` ``x_{t|T}``; smoothed_covs: ``(T, n, n)`` ``P_{t|T}``.
    """

    smoothed_means: jnp.ndarray
    smoothed_covs: jnp.ndarray


@jax.jit
def rts_smoother(filtered_means, filtered_covs, predicted_means, predicted_covs, F,
                 breaks=None) -> SmootherResult:
    """Rauch-Tung-Striebel fixed-interval smoother of a filter's output (thesis future work).

    Backward pass ``G_t = P_{t|t} F_t^T P_{t+1|t}^{-1}`` (Cholesky solve),
    ``x_{t|T} = x_{t|t} + G_t (x_{t+1|T} - x_{t+1|t})``,
    ``P_{t|T} = P_{t|t} + G_t (P_{t+1|T} - P_{t+1|t}) G_t^T``: the exact posterior marginals of a
    linear Gaussian model (and the usual approximation after an EKF, linearised where the filter
    linearised).

    Args:
        filtered_means: ``(T, n)``; filtered_covs: ``(T, n, n)``.
        predicted_means: ``(T, n)`` ``x_{t|t-1}``; predicted_covs: ``(T, n, n)`` (step t's prior,
            as :class:`FilterResult` stores them).
        F: ``(n, n)`` or ``(T, n, n)``; ``F[t]`` predicts from t to t + 1.
        breaks: ``(T,)`` bool, ``breaks[t]`` True cuts the link between t - 1 and t (the prior of
            step t did not come from step t - 1, e.g. a re-seed): step t - 1 is not smoothed
            through it.

    Returns:
        :class:`SmootherResult`.
    """
    T, n = filtered_means.shape
    Fs = _per_step(F, T, 2)
    breaks = jnp.zeros(T, bool) if breaks is None else jnp.asarray(breaks, bool)

    def back(carry, inp):
        xs_next, Ps_next = carry
        xf, Pf, xp_next, Pp_next, F_t, cut = inp
        L = jnp.linalg.cholesky(_symmetrise(Pp_next))
        G = cho_solve((L, True), F_t @ Pf).T
        xs = xf + G @ (xs_next - xp_next)
        Ps = _symmetrise(Pf + G @ (Ps_next - Pp_next) @ G.T)
        xs = jnp.where(cut, xf, xs)
        Ps = jnp.where(cut, Pf, Ps)
        return (xs, Ps), (xs, Ps)

    inputs = (filtered_means[:-1], filtered_covs[:-1], predicted_means[1:], predicted_covs[1:],
              Fs[:-1], breaks[1:])
    last = (filtered_means[-1], filtered_covs[-1])
    _, (xs, Ps) = lax.scan(back, last, inputs, reverse=True)
    return SmootherResult(jnp.concatenate([xs, last[0][None]]),
                          jnp.concatenate([Ps, last[1][None]]))


def unscented_transform(mean, cov, g: Callable, lam=1.0, min_eigenvalue=0.0) -> UTResult:
    """Unscented transform of ``N(mean, cov)`` through ``g``, Algorithm 3 (eqs. 5.6-5.9).

    ``cov = U Sigma U^T`` (eigendecomposition, equal to the SVD of a PSD matrix) (5.6); sigma
    points ``mean - r^{(j)}`` with ``r^{(0)} = 0``, ``r^{(±i)} = ±sqrt(n+lam) sigma_i u_i`` (5.7);
    weights ``lam/(n+lam)`` and ``1/(2(n+lam))`` (5.8); output moments (5.9).  The UT is exact for
    affine ``g``.  ``lam`` must exceed ``-n``; for ``lam < 0`` the weighted covariance may lose
    positive semi-definiteness, so its eigenvalues are clipped at ``min_eigenvalue`` and
    ``repaired`` says so ([N-8]).

    Args:
        mean: ``(n,)``; cov: ``(n, n)`` PSD.
        g: ``g(x (n,)) -> (p,)``.
        lam: spread parameter λ ([N-8]: default 1, so n + λ = 3 for n = 2).
        min_eigenvalue: floor of the repaired covariance's eigenvalues.

    Returns:
        :class:`UTResult`.
    """
    mean = jnp.asarray(mean)
    n = mean.shape[-1]
    if isinstance(lam, (int, float)) and lam <= -n:
        raise ValueError(f"UT needs lam > -n = {-n}, got {lam}")
    evals, U = jnp.linalg.eigh(_symmetrise(jnp.asarray(cov)))
    scale = jnp.sqrt((n + lam) * jnp.clip(evals, 0.0, None))
    offsets = (U * scale[None, :]).T  # (n, n): row i = sqrt(n+lam) sigma_i u_i
    r = jnp.concatenate([jnp.zeros((1, n), mean.dtype), offsets, -offsets], axis=0)
    points = mean[None, :] - r
    y = jax.vmap(g)(points)
    w0 = lam / (n + lam)
    wi = 1.0 / (2.0 * (n + lam))
    w = jnp.concatenate([jnp.array([w0]), jnp.full(2 * n, wi)]).astype(mean.dtype)
    y_mean = w @ y
    dy = y - y_mean
    dx = points - mean
    y_cov = _symmetrise((w[:, None] * dy).T @ dy)
    cross = (w[:, None] * dx).T @ dy
    ev, V = jnp.linalg.eigh(y_cov)
    bad = jnp.min(ev) < min_eigenvalue
    fixed = _symmetrise((V * jnp.clip(ev, min_eigenvalue, None)) @ V.T)
    y_cov = jnp.where(bad & (lam < 0), fixed, y_cov)
    return UTResult(y_mean, y_cov, cross, y, bad & (lam < 0))
