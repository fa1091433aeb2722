"""Two-station TOF + TDOA fusion and the jump-Markov Kalman filter bank (thesis Ch. 5).

Pieces, in the order of the thesis's flow diagram (Fig. 5.4):

1. :func:`local_frame` / :func:`to_local` / :func:`to_global`: the frame of Fig. 5.2 with the
   serving BS at ``(-D/2, 0)`` and the neighbour at ``(D/2, 0)``.
2. :func:`intersect_local` / :func:`solve_position`: the closed-form circle-hyperbola
   intersection (5.1) and ``g(z, delta)`` with ``r1 = z1/2`` [A-11].
3. :func:`gauss_moments` (5.4-5.5) and :func:`ut_moments` (Algorithm 3, 5.9): the position
   pseudo-measurement ``N(theta_hat(delta), Lambda(delta))`` for both modes;
   :func:`pseudo_measurements` gives both at once.
4. :func:`filter_bank`: Algorithm 4 (5.13-5.17) with fixed-size arrays inside ``lax.scan``.
5. :func:`select_states`: delayed state selection at handovers (5.18) by a backward pass over the
   stored parent indices; :func:`mixture_moments`: the MMSE estimate (5.19).
6. :func:`crlb_tof_tdoa`: the static CRLB (5.20-5.22) with ``mu = (2 r1, r21)`` [A-13];
   :func:`performance_measure`: the approximate performance measure (5.23-5.24) with the
   alpha rule [A-15].

Mode convention (Sec. 5.2.1): ``delta = +1`` is the solution with positive local y, i.e. to the
*left* of the directed line serving -> neighbour; mode index 0 <-> ``delta = +1`` and index 1 <->
``delta = -1`` in every array.

Degenerate and empty intersections [N-9]; ``status`` codes returned by
:func:`intersect_local`:

* ``0`` two distinct solutions (``r1 + r2 > D`` and ``|r21| < D``);
* ``1`` ``B = (2 r1 + r21)^2 - D^2 <= 0`` (``r1 + r2 <= D``: the degenerate case, or the empty
  case caused by noise): ``gy`` is set to 0, so both modes coincide on the baseline;
* ``2`` ``|r21| >= D - eps`` (noise pushed the TDOA outside the hyperbola's range): ``r21`` is
  clipped to ``±(D - eps)`` before solving; ``3`` = both ``1`` and ``2``.

The same rule holds inside the UT sigma-point propagation (every sigma point is solved with it).

Role swaps [N-11] (same two BSs, serving and neighbour exchanged): the local frame turns by 180°,
so the physical solution with ``delta = +1`` before the swap has ``delta = -1`` after it.  The bank
takes a per-step ``flips`` flag and maps the previous mode through the frame change (``a -> -a``)
before applying the transition matrix, so a sticky ``Pi`` keeps the *physical* solution; the stored
``modes`` are always in the frame of their own step.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from toapos.inference.kalman import condition_on, predict, rts_smoother, unscented_transform
from toapos.models.dynamics import LinearDynamics

__all__ = [
    "Frame",
    "BankResult",
    "SelectionResult",
    "PerformanceMeasure",
    "local_frame",
    "to_local",
    "to_global",
    "intersect_local",
    "solve_position",
    "analytic_jacobian",
    "gauss_moments",
    "ut_moments",
    "pseudo_measurements",
    "tof_tdoa_covariance",
    "tof_tdoa_mean",
    "transition_matrices",
    "filter_bank",
    "select_states",
    "lineage",
    "smooth_lineage",
    "alternative",
    "mixture_moments",
    "crlb_tof_tdoa",
    "performance_measure",
]

_LOG_HALF = float(np.log(0.5))


class Frame(NamedTuple):
    """Local frame of a BS pair (Fig. 5.2): ``theta_bar = rotation @ theta + translation``.

    Attributes:
        rotation: ``(2, 2)`` R.
        translation: ``(2,)`` t [m].
        baseline: ``()`` D = ||l2 - l1|| [m].
    """

    rotation: jnp.ndarray
    translation: jnp.ndarray
    baseline: jnp.ndarray


def local_frame(serving, neighbour) -> Frame:
    """Rotation and translation putting ``serving`` at ``(-D/2, 0)``, ``neighbour`` at ``(D/2, 0)``.

    Args:
        serving: ``(2,)`` position l1 [m]; neighbour: ``(2,)`` position l2 [m].
    """
    serving = jnp.asarray(serving)
    neighbour = jnp.asarray(neighbour)
    d = neighbour - serving
    phi = jnp.arctan2(d[1], d[0])
    c, s = jnp.cos(phi), jnp.sin(phi)
    R = jnp.array([[c, s], [-s, c]])
    t = -R @ (serving + neighbour) / 2.0
    return Frame(R, t, jnp.linalg.norm(d))


def to_local(frame: Frame, theta):
    """``theta_bar = R theta + t`` for ``theta`` of shape ``(..., 2)``."""
    return theta @ frame.rotation.T + frame.translation


def to_global(frame: Frame, theta_bar):
    """``theta = R^T (theta_bar - t)`` for ``theta_bar`` of shape ``(..., 2)``."""
    return (theta_bar - frame.translation) @ frame.rotation


def _safe_sqrt(x):
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def intersect_local(r1, r21, D, eps=1e-3):
    """Closed-form circle-hyperbola intersection in the local frame, eq. (5.1).

    ``gx = -r21 (r21 + 2 r1) / (2D)`` (5.1b), ``gy = sqrt((D^2 - r21^2)((2 r1 + r21)^2 - D^2)) /
    (2D)`` (5.1c); the solutions are ``(gx, ±gy)``.  Infeasible input from noise is handled as in
    the module docstring (clip ``r21`` to ``±(D - eps)``, ``gy = 0`` when ``B <= 0``).

    Args:
        r1: ``()`` serving range [m]; r21: ``()`` range difference ``r2 - r1`` [m].
        D: ``()`` baseline [m]; eps: clipping margin [m].

    Returns:
        ``(gx, gy, status)``: ``gy >= 0`` [m] and the int status code.
    """
    clipped = jnp.abs(r21) >= D - eps
    r21 = jnp.clip(r21, -D + eps, D - eps)
    gx = -r21 * (r21 + 2.0 * r1) / (2.0 * D)
    A = D**2 - r21**2
    B = (2.0 * r1 + r21) ** 2 - D**2
    degenerate = B <= 0
    gy = _safe_sqrt(A * B) / (2.0 * D)
    status = degenerate.astype(jnp.int32) + 2 * clipped.astype(jnp.int32)
    return gx, gy, status


def solve_position(z, delta, frame: Frame, eps=1e-3):
    """``g(z, delta)`` in global coordinates with ``r1 = z1 / 2``, ``r21 = z2`` [A-11], (5.1).

    Args:
        z: ``(2,)`` ``(TOF round trip 2 r1, TDOA r2 - r1)`` [m].
        delta: ``+1`` or ``-1`` (the module's mode convention).
        frame: :class:`Frame` of (serving, neighbour).

    Returns:
        ``(2,)`` position [m].
    """
    gx, gy, _ = intersect_local(z[0] / 2.0, z[1], frame.baseline, eps)
    return to_global(frame, jnp.stack([gx, delta * gy]))


def analytic_jacobian(r1, r21, delta, frame: Frame):
    """Analytic ``d g / d (r1, r21)`` of the closed form (5.1) in global coordinates, ``(2, 2)``.

    Singular (infinite) where ``gy = 0``; use only for two distinct solutions.
    """
    D = frame.baseline
    A = D**2 - r21**2
    B = (2 * r1 + r21) ** 2 - D**2
    sq = jnp.sqrt(A * B)
    J_local = jnp.array(
        [
            [-r21 / D, -(r1 + r21) / D],
            [
                delta * A * (2 * r1 + r21) / (D * sq),
                delta * (A * (2 * r1 + r21) - B * r21) / (2 * D * sq),
            ],
        ]
    )
    return frame.rotation.T @ J_local


def tof_tdoa_covariance(sigma_dl, sigma_ul):
    """Covariance of ``z = (TOF, TDOA)`` [m^2], eq. (5.3), ``(2, 2)``."""
    return jnp.array(
        [[sigma_dl**2 + sigma_ul**2, -(sigma_dl**2)], [-(sigma_dl**2), 2.0 * sigma_dl**2]]
    )


def tof_tdoa_mean(theta, serving, neighbour):
    """Noise-free ``mu(theta) = (2 r1, r2 - r1)`` [m] [A-13, A-14], ``(2,)``."""
    r1 = jnp.linalg.norm(theta - serving)
    r2 = jnp.linalg.norm(theta - neighbour)
    return jnp.stack([2.0 * r1, r2 - r1])


def gauss_moments(z, R, delta, frame: Frame, eps=1e-3):
    """Gauss approximation (5.4-5.5): ``theta_hat = g(z, delta)``, ``P = g' R g'^T``.

    ``g'`` (``(2, 2)``, with respect to z) by ``jax.jacfwd``.

    Returns:
        ``(mean (2,), cov (2, 2))``.
    """
    g = lambda zz: solve_position(zz, delta, frame, eps)
    J = jax.jacfwd(g)(z)
    cov = J @ R @ J.T
    return g(z), 0.5 * (cov + cov.T)


def ut_moments(z, R, delta, frame: Frame, lam=1.0, eps=1e-3, min_eigenvalue=1e-9):
    """UT moments of ``g(z - e, delta)``, ``e ~ N(0, R)`` (Algorithm 3, eqs. 5.6-5.9).

    Returns:
        ``(mean (2,), cov (2, 2))``.
    """
    ut = unscented_transform(
        z,
        R,
        lambda zz: solve_position(zz, delta, frame, eps),
        lam=lam,
        min_eigenvalue=min_eigenvalue,
    )
    return ut.mean, ut.cov


def pseudo_measurements(
    z, R, serving, neighbour, *, method: str = "ut", lam=1.0, eps=1e-3, min_variance=1e-6
):
    """Position pseudo-measurements of both modes from one (TOF, TDOA) pair.

    Args:
        z: ``(2,)`` ``(TOF 2 r1, TDOA r2 - r1)`` [m]; R: ``(2, 2)`` its covariance (5.3).
        serving, neighbour: ``(2,)`` station positions [m].
        method: ``"ut"`` (5.9, default) or ``"gauss"`` (5.5).
        lam: UT λ; eps: clipping margin [m].
        min_variance: ``[m^2]`` added to the diagonal of Lambda so that it stays positive definite
            where a solution is degenerate (documented regularisation).

    Returns:
        ``(means (2, 2), covs (2, 2, 2), status ())``: index 0 is ``delta = +1``, index 1 is
        ``delta = -1``; status as in :func:`intersect_local` for the measured z.
    """
    frame = local_frame(serving, neighbour)
    outs = []
    for delta in (1.0, -1.0):
        if method == "ut":
            outs.append(ut_moments(z, R, delta, frame, lam, eps))
        elif method == "gauss":
            outs.append(gauss_moments(z, R, delta, frame, eps))
        else:
            raise ValueError(f"method must be 'ut' or 'gauss', got {method!r}")
    means = jnp.stack([o[0] for o in outs])
    covs = jnp.stack([o[1] for o in outs]) + min_variance * jnp.eye(2)
    _, _, status = intersect_local(z[0] / 2.0, z[1], frame.baseline, eps)
    return means, covs, status


def transition_matrices(pair_changed, stay=None):
    """Log mode-transition matrices ``log Pi_t`` [A-12], ``(T, 2, 2)``.

    ``stay=None``: uniform ``Pi = 0.5``.  Otherwise sticky: ``Pi = [[stay, 1-stay], [1-stay,
    stay]]`` while the BS pair is unchanged and uniform at steps where ``pair_changed`` is True.

    Args:
        pair_changed: ``(T,)`` bool, the unordered BS pair differs from the previous step's.
        stay: probability of keeping the (physical) mode, or None.
    """
    pair_changed = jnp.asarray(pair_changed, dtype=bool)
    uniform = jnp.full((2, 2), _LOG_HALF)
    if stay is None:
        return jnp.broadcast_to(uniform, (pair_changed.shape[0], 2, 2))
    sticky = jnp.log(jnp.array([[stay, 1.0 - stay], [1.0 - stay, stay]]))
    return jnp.where(pair_changed[:, None, None], uniform, sticky)


class BankResult(NamedTuple):
    """Output of :func:`filter_bank` for ``M`` kept branches over ``T`` steps.

    Attributes:
        means: ``(T, M, n)`` filtered ``x^{(i)}_{t|t}`` of the kept branches.
        covs: ``(T, M, n, n)`` ``P^{(i)}_{t|t}``.
        log_weights: ``(T, M)`` normalised log weights after pruning (5.15-5.16), sorted.
        modes: ``(T, M)`` ``delta^{(i)}_t`` in ``{+1, -1}`` (frame of step t).
        parents: ``(T, M)`` int, index of each branch's parent among the previous step's branches.
        mmse_mean: ``(T, n)`` MMSE estimate (5.19a); mmse_cov: ``(T, n, n)`` (5.19b).
        log_likelihood: ``()`` ``log p(y_{1:T})`` of the kept mixture (sum of per-step
            log-normalisers of 5.15a; exact when no branch is ever pruned).
        mode_index: ``(T, M)`` int, the full mode of each branch: ``delta index * C + component
            combination`` (``delta index`` 0 <-> +1, 1 <-> -1; equal to the delta index for C = 1).
        reseeded: ``(T,)`` bool, the bank was re-seeded from the step's two solutions.
    """

    means: jnp.ndarray
    covs: jnp.ndarray
    log_weights: jnp.ndarray
    modes: jnp.ndarray
    parents: jnp.ndarray
    mmse_mean: jnp.ndarray
    mmse_cov: jnp.ndarray
    log_likelihood: jnp.ndarray
    mode_index: jnp.ndarray | None = None
    reseeded: jnp.ndarray | None = None


def mixture_moments(log_weights, means, covs):
    """MMSE moments of a Gaussian mixture, eq. (5.19).

    Args:
        log_weights: ``(M,)`` normalised log weights (``-inf`` for empty branches).
        means: ``(M, n)``; covs: ``(M, n, n)``.

    Returns:
        ``(mean (n,), cov (n, n))``.
    """
    w = jnp.exp(log_weights - jax.scipy.special.logsumexp(log_weights))
    mean = w @ means
    d = means - mean
    cov = jnp.einsum("m,mij->ij", w, covs) + jnp.einsum("m,mi,mj->ij", w, d, d)
    return mean, 0.5 * (cov + cov.T)


def _gauss_loglik(residual, S):
    L = jnp.linalg.cholesky(S)
    a = jax.scipy.linalg.solve_triangular(L, residual, lower=True)
    return (
        -0.5 * a @ a - jnp.sum(jnp.log(jnp.diag(L))) - 0.5 * residual.shape[-1] * np.log(2 * np.pi)
    )


def _mahalanobis2(residual, S):
    L = jnp.linalg.cholesky(S)
    a = jax.scipy.linalg.solve_triangular(L, residual, lower=True)
    return a @ a


@partial(jax.jit, static_argnames=("num_branches", "renormalise", "num_components",
                                   "reseed_after", "keep_both", "merge_components"))
def filter_bank(
    initial_mean,
    initial_cov,
    dynamics: LinearDynamics,
    H,
    pseudo_means,
    pseudo_covs,
    log_transition=None,
    flips=None,
    valid=None,
    log_initial_modes=None,
    *,
    num_branches: int = 2,
    renormalise: bool = True,
    merge_tol=1e-9,
    num_components: int = 1,
    initial_log_weights=None,
    initial_modes=None,
    reseed_means=None,
    reseed_covs=None,
    reseed_after: int = 0,
    reseed_threshold=18.42,
    reseed_vel_var=1.0,
    pseudo_log_jacobians=None,
    keep_both: bool = False,
    merge_components: bool = False,
    transition_index=None,
) -> BankResult:
    """Kalman filter bank with splitting and pruning, Algorithm 4 (eqs. 5.13-5.17).

    Fixed-size arrays: ``M = num_branches`` branches are carried, ``S M`` exist after splitting
    into the ``S`` modes; empty branches carry log weight ``-inf``.  Child ``i + M s`` continues
    parent ``i`` with mode ``s`` (5.14; for the thesis's two modes, s = 0 is ``delta = +1`` and
    s = 1 is ``delta = -1``).  Weights (5.15a) are updated in log space, normalised (5.15b), the
    ``M`` best kept (5.16) and renormalised ([N-9], ``renormalise``), then the kept branches get
    the measurement update (5.17).  The first step has no time update (``x_{1|0} = x_0``) and
    uses ``log_initial_modes`` instead of the transition matrix.

    Error components (the NLOS-aware bank): with ``num_components = C`` the modes are
    ``S = 2 C`` pairs (intersection solution, component combination of the two links), mode
    ``s = d C + c`` with ``d`` the delta index; ``pseudo_means[t, s]`` is then the solution ``d``
    of the measurements corrected by the combination's mean error, with its UT covariance.  The
    transition matrix covers both parts; a role swap (``flips``) maps the previous mode's delta
    ``d -> 1 - d`` and keeps its component index.

    Starting from several branches: ``initial_mean (M0, n)``, ``initial_cov (M0, n, n)`` with
    ``initial_log_weights (M0,)`` and ``initial_modes (M0,)`` (mode indices): the bank then
    starts *after* step 0 -- these branches are its filtered state at step 0 (e.g. both
    intersection solutions of the first epoch), step 0's pseudo-measurements are not used again.

    ``keep_both=True`` prunes per intersection solution: the ``M / 2`` best children of each
    delta survive (M even), so the mirror hypothesis is never lost where the two solutions
    coincide (device on a baseline) and can win back when the geometry separates them [T-5];
    the thesis's pruning (5.16) is the default.

    Mode evidence across components: a pseudo-measurement ``theta = g(z - m_c)`` is a change of
    variables of the measurement, so its density in position space differs from the
    measurement's by ``|det dg/dz|``, which depends on the component's correction ``m_c``.
    ``pseudo_log_jacobians (T, S)`` (``log |det dg/dz|`` per mode) is added to each child's
    log-likelihood so that components are compared on the measurement's density [T-4]; with the
    thesis's two modes it is the same for both (the mirror images have equal Jacobians) and
    cancels.

    Merged components (``merge_components=True``, a Gaussian-sum update, GPB1 over the
    components [T-6]): a branch is then an intersection solution only.  Each branch carries the
    probabilities of the component combinations (``C``); at a step every (branch, solution)
    child is updated with every combination's pseudo-measurement, weighted by its prior (the
    carried probabilities through the transition matrix) times its likelihood, and the ``C``
    updated states are merged by moments into one child, so ``2 M`` children compete in the
    pruning instead of ``2 C M``.  The pruned variant (default) keeps the best combination
    per branch, which follows a biased combination once chosen; the merged one keeps every
    combination in proportion to its evidence.  ``mode_index`` reports the most probable
    combination.

    Re-seeding (``reseed_after > 0``): when at ``reseed_after`` consecutive valid steps every
    kept branch's innovation exceeds the chi-square gate ``reseed_threshold`` (its squared
    Mahalanobis distance), the bank restarts from ``reseed_means (T, 2, p)``, ``reseed_covs (T,
    2, p, p)`` of that step (both solutions, weight 1/2 each, velocity 0 with
    ``reseed_vel_var``) instead of locking onto a wrong solution.

    Args:
        initial_mean: ``(n,)`` x0 (or ``(M0, n)``, see above); initial_cov: ``(n, n)`` P0.
        dynamics: CV model (5.10f-g); ``F``, ``Q`` fixed ``(n, n)`` or per step ``(T, n, n)``
            (step t's matrices predict from t to t + 1).
        H: ``(p, n)`` position selector ``[I 0]``.
        pseudo_means: ``(T, S, p)`` ``theta_hat_t(s)``.
        pseudo_covs: ``(T, S, p, p)`` ``Lambda_t(s)``.
        log_transition: ``(T, S, S)`` or ``(S, S)`` ``log Pi_t^{a,b}`` (default uniform) [A-12].
        flips: ``(T,)`` bool, role swap at t: the previous mode is mapped first (see above).
        valid: ``(T,)`` bool, False = no pseudo-measurement at t (prediction only, no split).
        log_initial_modes: ``(S,)`` ``log p(s_1)`` (default uniform).
        num_branches: M.
        renormalise: renormalise the kept weights after pruning.
        merge_tol: children of parents whose predicted means and covariances agree to
            ``merge_tol`` (relative to the largest entry) and that take the same mode are the same
            hypothesis: their weights are added before pruning, so that M = 2 keeps two distinct
            branches even where a degenerate pseudo-measurement made the parents identical (an
            exact operation on the mixture; [N-9]).  A negative value disables merging.
        num_components: C (static).
        initial_log_weights, initial_modes: see above.
        reseed_means, reseed_covs, reseed_after, reseed_threshold, reseed_vel_var: see above.
        pseudo_log_jacobians: ``(T, S)`` or None (see above).
        keep_both: prune per intersection solution (static; see above).
        merge_components: merge the component combinations per branch (static; see above).
        transition_index: ``(T,)`` int: ``log_transition`` is then a table ``(L, S, S)`` of
            the distinct matrices and step t uses ``log_transition[transition_index[t]]``
            (memory ``L S^2`` instead of ``T S^2``).

    Returns:
        :class:`BankResult`.
    """
    T, S = pseudo_means.shape[:2]
    C = num_components
    if S != 2 * C:
        raise ValueError(f"pseudo-measurements need 2 x num_components = {2 * C} modes, got {S}")
    M = num_branches
    if keep_both and M % 2:
        raise ValueError(f"keep_both needs an even number of branches, got {M}")
    dtype = pseudo_means.dtype
    initial_mean = jnp.asarray(initial_mean, dtype)
    n = initial_mean.shape[-1]
    if log_transition is None:
        log_transition = jnp.full((1, S, S), -np.log(S), dtype)
    log_transition = jnp.asarray(log_transition, dtype)
    if transition_index is None:
        if log_transition.ndim == 2:
            log_transition = log_transition[None]
        transition_index = (jnp.zeros(T, jnp.int32) if log_transition.shape[0] == 1
                            else jnp.arange(T, dtype=jnp.int32))
    transition_index = jnp.broadcast_to(jnp.asarray(transition_index, jnp.int32), (T,))
    flips = jnp.zeros(T, bool) if flips is None else jnp.asarray(flips, bool)
    valid = jnp.ones(T, bool) if valid is None else jnp.asarray(valid, bool)
    if log_initial_modes is None:
        log_initial_modes = jnp.full(S, -np.log(S), dtype)
    log_initial_modes = jnp.asarray(log_initial_modes, dtype)
    if reseed_means is None or reseed_after <= 0:
        reseed_means = jnp.zeros((T, 2) + pseudo_means.shape[2:], dtype)
        reseed_covs = jnp.broadcast_to(jnp.eye(pseudo_means.shape[-1], dtype=dtype),
                                       (T, 2) + pseudo_covs.shape[2:])

    # children of the pruning: i + M s over the modes s (default) or i + M d over the two
    # solutions d (merged components, where the C combinations are merged within a child)
    S_child = 2 if merge_components else S
    children = jnp.arange(S_child * M, dtype=jnp.int32)
    parent_of = children % M
    mode_of = children // M
    flip_of = (1 - jnp.arange(S) // C) * C + jnp.arange(S) % C  # delta d -> 1 - d
    neg_inf = jnp.asarray(-jnp.inf, dtype)
    pdim = pseudo_means.shape[-1]
    uniform_comp = jnp.full((M, C), -np.log(C), dtype)

    def seed_state(means2, covs2):
        xs = jnp.zeros((M, n), dtype).at[:2, :pdim].set(means2)
        Ps = jnp.broadcast_to(jnp.diag(jnp.zeros(n, dtype).at[pdim:].set(reseed_vel_var)),
                              (M, n, n))
        Ps = Ps.at[:2, :pdim, :pdim].set(covs2)
        lw = jnp.full(M, neg_inf).at[:2].set(jnp.log(0.5))
        md = jnp.zeros(M, jnp.int32).at[1].set(C)
        return xs, Ps, lw, md

    def update(x, P, r, L):
        xm, Pm, _, _ = condition_on(x, P, H, L, r)
        return xm, Pm

    def pruned_children(means, covs, lw, modes, comp_lp, started, y_all, Lam_all, log_pi, flip,
                        ok, log_jac):
        """Children over every mode; the measurement update waits for the pruning."""
        prev_eff = jnp.where(flip, flip_of[modes], modes)[parent_of]
        new_mode = jnp.where(ok, mode_of, modes[parent_of])
        x_c = means[parent_of]
        P_c = covs[parent_of]
        resid = y_all[new_mode] - x_c @ H.T
        Sm = jnp.einsum("ij,cjk,lk->cil", H, P_c, H) + Lam_all[new_mode]
        loglik = jax.vmap(_gauss_loglik)(resid, Sm) + log_jac[new_mode]
        log_tr = jnp.where(started, log_pi[prev_eff, new_mode], log_initial_modes[new_mode])
        # 3. weight update (5.15a) in log space
        lw_bar = jnp.where(
            ok, lw[parent_of] + log_tr + loglik, jnp.where(children < M, lw[parent_of], neg_inf)
        )

        def finish(idx):  # 5. measurement update (5.17) of the kept children
            xu, Pu = jax.vmap(update)(x_c[idx], P_c[idx], resid[idx], Lam_all[new_mode[idx]])
            d2 = jax.vmap(_mahalanobis2)(resid[idx], Sm[idx])
            return (jnp.where(ok, xu, x_c[idx]), jnp.where(ok, Pu, P_c[idx]),
                    new_mode[idx].astype(jnp.int32), comp_lp[parent_of[idx]], d2)

        return lw_bar, finish

    def merged_children(means, covs, lw, modes, comp_lp, started, y_all, Lam_all, log_pi, flip,
                        ok, log_jac):
        """One child per (branch, solution): the C combinations updated and merged by moments."""
        d_prev = jnp.where(flip, 1 - modes // C, modes // C)  # (M,) solution in this frame
        rows = d_prev[:, None] * C + jnp.arange(C)[None, :]  # (M, C) previous modes
        # prior of the new mode s given the branch's combination probabilities (M, S)
        log_prior = jax.scipy.special.logsumexp(comp_lp[:, :, None] + log_pi[rows], axis=1)
        log_prior = jnp.where(started, log_prior, log_initial_modes[None, :])
        resid = y_all[None] - means[:, None] @ H.T  # (M, S, p)
        Sm = jnp.einsum("ij,mjk,lk->mil", H, covs, H)[:, None] + Lam_all[None]
        loglik = jax.vmap(jax.vmap(_gauss_loglik))(resid, Sm) + log_jac[None]
        joint = (log_prior + loglik).reshape(M, 2, C)
        lw_d = jax.scipy.special.logsumexp(joint, axis=-1)  # (M, 2)
        empty = ~jnp.isfinite(lw_d)
        post = jnp.where(empty[..., None], -np.log(C), joint - jnp.where(empty, 0.0, lw_d)[
            ..., None])
        upd = jax.vmap(jax.vmap(update, in_axes=(None, None, 0, 0)), in_axes=(0, 0, 0, None))
        xu, Pu = upd(means, covs, resid, Lam_all)  # (M, S, n), (M, S, n, n)
        xm, Pm = jax.vmap(jax.vmap(mixture_moments))(post, xu.reshape(M, 2, C, n),
                                                     Pu.reshape(M, 2, C, n, n))
        d2 = jax.vmap(jax.vmap(_mahalanobis2))(resid, Sm).reshape(M, 2, C)
        best_c = jnp.argmax(post, axis=-1)  # (M, 2)
        d2_best = jnp.take_along_axis(d2, best_c[..., None], axis=-1)[..., 0]
        # child i + M d (no measurement: the branch keeps its solution, prior-propagated memory)
        d_child = mode_of
        comp_prior = log_prior.reshape(M, 2, C)[parent_of, d_child]
        comp_prior = comp_prior - jax.scipy.special.logsumexp(comp_prior, axis=-1, keepdims=True)
        keep_d = jnp.where(ok, d_child, d_prev[parent_of])
        lw_bar = jnp.where(ok, lw[parent_of] + lw_d[parent_of, d_child],
                           jnp.where(d_child == d_prev[parent_of], lw[parent_of], neg_inf))
        x_all = jnp.where(ok, xm[parent_of, d_child], means[parent_of])
        P_all = jnp.where(ok, Pm[parent_of, d_child], covs[parent_of])
        c_all = jnp.where(ok, post[parent_of, d_child], comp_prior)
        m_all = (keep_d * C + jnp.where(ok, best_c[parent_of, d_child],
                                        jnp.argmax(comp_prior, axis=-1))).astype(jnp.int32)
        d2_all = d2_best[parent_of, d_child]

        def finish(idx):
            return x_all[idx], P_all[idx], m_all[idx], c_all[idx], d2_all[idx]

        return lw_bar, finish

    children_of = merged_children if merge_components else pruned_children

    def step(carry, inputs):
        means, covs, lw, modes, comp_lp, started, ll, misses = carry
        y_all, Lam_all, tr_idx, flip, ok, F, Q, seed_m, seed_c, log_jac = inputs
        log_pi = log_transition[tr_idx]
        # 2. splitting (5.14): children share the parent's predicted state
        lw_bar, finish = children_of(means, covs, lw, modes, comp_lp, started, y_all, Lam_all,
                                     log_pi, flip, ok, log_jac)
        log_norm = jax.scipy.special.logsumexp(lw_bar)
        lw_bar = lw_bar - log_norm  # (5.15b)
        # merge duplicates: children of identical parents with the same mode are one hypothesis
        # (their futures coincide); their weights are added so pruning keeps distinct branches
        scale = 1.0 + jnp.abs(means).max() + jnp.abs(covs).max()
        d_mean = jnp.abs(means[:, None] - means[None]).max(axis=-1)
        d_cov = jnp.abs(covs[:, None] - covs[None]).max(axis=(-2, -1))
        same = (jnp.maximum(d_mean, d_cov) <= merge_tol * scale) & jnp.isfinite(lw)[None, :]
        canonical = jnp.argmax(same | jnp.eye(M, dtype=bool), axis=1)  # first identical parent
        target = canonical[parent_of] + M * mode_of
        hit = target[None, :] == children[:, None]  # (child slots, children)
        lw_bar = jax.scipy.special.logsumexp(jnp.where(hit, lw_bar[None, :], neg_inf), axis=1)
        # 4. pruning (5.16): keep the M best (or the M / 2 best of each delta)
        if keep_both:
            d_child = (children // M) // (1 if merge_components else C)
            halves = [lax.top_k(jnp.where(d_child == d, lw_bar, neg_inf), M // 2) for d in (0, 1)]
            lw_keep = jnp.concatenate([h[0] for h in halves])
            idx = jnp.concatenate([h[1] for h in halves])
            order = jnp.argsort(-lw_keep)
            lw_keep, idx = lw_keep[order], idx[order]
        else:
            lw_keep, idx = lax.top_k(lw_bar, M)
        if renormalise:
            lw_keep = lw_keep - jax.scipy.special.logsumexp(lw_keep)
        xf, Pf, kept_modes, kept_comp, d2 = finish(idx)
        parents = parent_of[idx]
        # re-seed when every kept branch disagrees with its pseudo-measurement
        alive = jnp.isfinite(lw_keep)
        far = ok & started & jnp.all(jnp.where(alive, d2 > reseed_threshold, True))
        misses = jnp.where(far, misses + 1, jnp.where(ok, 0, misses))
        reseed = (reseed_after > 0) & (misses >= max(reseed_after, 1))
        sx, sP, slw, smd = seed_state(seed_m, seed_c)
        xf = jnp.where(reseed, sx, xf)
        Pf = jnp.where(reseed, sP, Pf)
        lw_keep = jnp.where(reseed, slw, lw_keep)
        kept_modes = jnp.where(reseed, smd, kept_modes)
        kept_comp = jnp.where(reseed, uniform_comp, kept_comp)
        parents = jnp.where(reseed, 0, parents)
        misses = jnp.where(reseed, 0, misses)
        mm, mc = mixture_moments(lw_keep, xf, Pf)
        # 1. time update (5.13) for the next step
        xp, Pp = jax.vmap(lambda x, P: predict(x, P, F, Q))(xf, Pf)
        delta = 1 - 2 * (kept_modes // C)
        out = (xf, Pf, lw_keep, delta, parents, mm, mc, kept_modes, reseed)
        new_ll = ll + jnp.where(ok & ~reseed, log_norm, 0.0)
        return (xp, Pp, lw_keep, kept_modes, kept_comp, started | ok, new_ll, misses), out

    Fs = jnp.broadcast_to(jnp.asarray(dynamics.F, dtype), (T, n, n))
    Qs = jnp.broadcast_to(jnp.asarray(dynamics.Q, dtype), (T, n, n))
    if pseudo_log_jacobians is None:
        pseudo_log_jacobians = jnp.zeros((T, S), dtype)
    xs = (pseudo_means, pseudo_covs, transition_index, flips, valid, Fs, Qs,
          jnp.asarray(reseed_means, dtype), jnp.asarray(reseed_covs, dtype),
          jnp.asarray(pseudo_log_jacobians, dtype))
    if initial_mean.ndim == 2:
        # several initial branches = the filtered state at step 0; the scan starts at step 1
        m0 = initial_mean.shape[0]
        means0 = jnp.zeros((M, n), dtype).at[:m0].set(initial_mean)
        covs0 = jnp.broadcast_to(jnp.eye(n, dtype=dtype), (M, n, n)).at[:m0].set(
            jnp.asarray(initial_cov, dtype))
        lw0 = jnp.full(M, neg_inf).at[:m0].set(jnp.asarray(initial_log_weights, dtype))
        lw0 = lw0 - jax.scipy.special.logsumexp(lw0)
        modes0 = jnp.zeros(M, jnp.int32).at[:m0].set(jnp.asarray(initial_modes, jnp.int32))
        mm0, mc0 = mixture_moments(lw0, means0, covs0)
        xp0, Pp0 = jax.vmap(lambda x, P: predict(x, P, Fs[0], Qs[0]))(means0, covs0)
        comp0 = jnp.where(jnp.arange(C)[None, :] == (modes0 % C)[:, None], 0.0, neg_inf)
        init = (xp0, Pp0, lw0, modes0, comp0, jnp.asarray(True), jnp.zeros((), dtype),
                jnp.zeros((), jnp.int32))
        (*_, ll, _), outs = lax.scan(step, init, jax.tree.map(lambda a: a[1:], xs))
        first = (means0, covs0, lw0, 1 - 2 * (modes0 // C), jnp.zeros(M, jnp.int32), mm0, mc0,
                 modes0, jnp.asarray(False))
        outs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, outs)
    else:
        means0 = jnp.broadcast_to(initial_mean, (M, n))
        covs0 = jnp.broadcast_to(jnp.asarray(initial_cov, dtype), (M, n, n))
        lw0 = jnp.full(M, neg_inf).at[0].set(0.0)
        modes0 = jnp.zeros(M, jnp.int32)
        init = (means0, covs0, lw0, modes0, uniform_comp, jnp.asarray(False),
                jnp.zeros((), dtype), jnp.zeros((), jnp.int32))
        (*_, ll, _), outs = lax.scan(step, init, xs)
    xf, Pf, lw, modes, parents, mm, mc, mode_index, reseeded = outs
    return BankResult(xf, Pf, lw, modes, parents.astype(jnp.int32), mm, mc, ll, mode_index,
                      reseeded)


class SelectionResult(NamedTuple):
    """Delayed state selection (5.18).

    Attributes:
        branch: ``(T,)`` int, index of the selected branch at each step.
        mean: ``(T, n)`` selected ``x_{t|t}(delta_hat)``; cov: ``(T, n, n)``.
        modes: ``(T,)`` selected mode sequence ``delta_hat_t`` in ``{+1, -1}``.
    """

    branch: jnp.ndarray
    mean: jnp.ndarray
    cov: jnp.ndarray
    modes: jnp.ndarray


@jax.jit
def select_states(result: BankResult, handovers) -> SelectionResult:
    """State selection at handovers, eq. (5.18), by a backward pass over parent indices.

    At each handover time ``t~`` (the set of involved BSs differs from the previous step's) the
    best branch ``argmax_delta w_{t~}(delta)`` is chosen and every step ``t`` in ``[t~_0, t~)``
    takes
    the estimate of that branch's ancestor at ``t``.  Steps after the last handover are decided
    at the final step.  No history is copied: the lineage is traced back through
    ``result.parents``.

    Args:
        result: :class:`BankResult` of :func:`filter_bank`.
        handovers: ``(T,)`` bool, True at steps where the BS set changes (ignored at step 0).

    Returns:
        :class:`SelectionResult`.
    """
    handovers = jnp.asarray(handovers, bool)
    best = jnp.argmax(result.log_weights, axis=-1).astype(jnp.int32)  # (T,)
    T = best.shape[0]

    def back(idx, t):
        # idx: selected branch at step t; the branch at t-1 is the parent of the branch followed
        follow = jnp.where(handovers[t] & (t > 0), best[t], idx)
        prev = result.parents[t, follow]
        return prev, idx

    _, branch = lax.scan(back, best[T - 1], jnp.arange(T), reverse=True)
    steps = jnp.arange(T)
    return SelectionResult(
        branch,
        result.means[steps, branch],
        result.covs[steps, branch],
        result.modes[steps, branch],
    )


def lineage(result: BankResult) -> jnp.ndarray:
    """``(T,)`` branch index of the final best branch's ancestor at every step."""
    T = result.parents.shape[0]
    last = jnp.argmax(result.log_weights[-1]).astype(jnp.int32)

    def back(idx, t):
        return result.parents[t, idx], idx

    _, branch = lax.scan(back, last, jnp.arange(T), reverse=True)
    return branch


@jax.jit
def smooth_lineage(result: BankResult, dynamics: LinearDynamics, breaks=None):
    """Rauch-Tung-Striebel pass along the surviving branch (the final best branch's ancestry).

    Given its mode sequence the bank's model is linear Gaussian (pseudo-measurements with known
    covariances, 5.10), so the backward pass over that branch's filtered moments is the exact
    fixed-interval smoother conditional on the sequence; the predicted moments are recomputed
    from the parent's filtered ones.  Steps where the lineage restarts (a re-seed, ``breaks``)
    are not smoothed across.

    Args:
        result: :class:`BankResult`.
        dynamics: the bank's ``F``, ``Q`` (fixed or per step).
        breaks: ``(T,)`` bool, cut the link into step t (default: ``result.reseeded``).

    Returns:
        ``(branch (T,), SmootherResult)``.
    """
    branch = lineage(result)
    T, M, n = result.means.shape
    steps = jnp.arange(T)
    xf = result.means[steps, branch]
    Pf = result.covs[steps, branch]
    Fs = jnp.broadcast_to(jnp.asarray(dynamics.F, xf.dtype), (T, n, n))
    Qs = jnp.broadcast_to(jnp.asarray(dynamics.Q, xf.dtype), (T, n, n))
    prev = jnp.concatenate([branch[:1], result.parents[steps[1:], branch[1:]]])
    x_par = result.means[jnp.maximum(steps - 1, 0), prev]
    P_par = result.covs[jnp.maximum(steps - 1, 0), prev]
    F_prev = Fs[jnp.maximum(steps - 1, 0)]
    Q_prev = Qs[jnp.maximum(steps - 1, 0)]
    xp = jnp.einsum("tij,tj->ti", F_prev, x_par)
    Pp = jnp.einsum("tij,tjk,tlk->til", F_prev, P_par, F_prev) + Q_prev
    if breaks is None:
        breaks = result.reseeded if result.reseeded is not None else jnp.zeros(T, bool)
    return branch, rts_smoother(xf, Pf, xp, Pp, Fs, breaks)


def alternative(result: BankResult):
    """The other hypothesis per step: the branches whose delta differs from the best branch's.

    Returns:
        ``(mean (T, n), weight (T,))``: their weighted mean and total weight (which may
        underflow to 0 while the branches exist); where no such branch is kept the mean is NaN
        (no alternative).
    """
    best = jnp.argmax(result.log_weights, axis=-1)
    d_best = jnp.take_along_axis(result.modes, best[:, None], axis=1)
    other = (result.modes != d_best) & jnp.isfinite(result.log_weights)
    lw = jnp.where(other, result.log_weights, -jnp.inf)
    lse = jax.scipy.special.logsumexp(lw, axis=-1)
    any_other = jnp.any(other, axis=-1)
    w_in = jnp.exp(lw - jnp.where(any_other, lse, 0.0)[:, None])
    mean = jnp.einsum("tm,tmn->tn", w_in, result.means)
    return (jnp.where(any_other[:, None], mean, jnp.nan),
            jnp.where(any_other, jnp.exp(lse), 0.0))


def crlb_tof_tdoa(theta, serving, neighbour, R):
    """Static CRLB of the TOF + TDOA snapshot, eqs. (5.20-5.22) with ``mu = (2 r1, r21)`` [A-13].

    ``J = dmu^T R^{-1} dmu`` with ``dmu = [2 u1^T; u2^T - u1^T]``; returns ``sqrt(tr J^{-1})`` [m]
    and ``J^{-1}`` ``(2, 2)``.  ``tr J^{-1} = tr J / det J`` for 2x2; exactly collinear points
    (``det J = 0``) give ``+inf`` (never NaN).

    Args:
        theta: ``(2,)`` true position [m]; serving, neighbour: ``(2,)`` [m]; R: ``(2, 2)`` (5.3).
    """
    dmu = jax.jacfwd(tof_tdoa_mean)(theta, serving, neighbour)  # (2, 2)
    L = jnp.linalg.cholesky(R)
    W = jax.scipy.linalg.solve_triangular(L, dmu, lower=True)
    J = W.T @ W
    det = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]
    tiny = jnp.finfo(J.dtype).tiny
    ok = det > tiny * 1e4
    safe = jnp.where(ok, det, 1.0)
    J_inv = jnp.array([[J[1, 1], -J[0, 1]], [-J[1, 0], J[0, 0]]]) / safe
    bound = jnp.where(ok, jnp.sqrt(jnp.trace(J) / safe), jnp.inf)
    return bound, jnp.where(ok, J_inv, jnp.inf)


class PerformanceMeasure(NamedTuple):
    """Approximate performance measure of the bank, eq. (5.24).

    Attributes:
        cov: ``(T, n, n)`` ``C^{PM}_{t|t}``.
        mean: ``(T, n)`` ``x_hat_{t|t}`` of the PM mixture.
        alpha: ``(T,)`` ``alpha^{(1)}_t`` (weight of the true sequence; the shadow gets 1 - alpha).
        true_mean, shadow_mean: ``(T, n)`` noise-free KF estimates of both sequences.
        rmse_bound: ``(T,)`` ``sqrt(tr C^{PM})`` of the position block [m].
    """

    cov: jnp.ndarray
    mean: jnp.ndarray
    alpha: jnp.ndarray
    true_mean: jnp.ndarray
    shadow_mean: jnp.ndarray
    rmse_bound: jnp.ndarray


def _mirror(theta, serving, neighbour):
    frame = local_frame(serving, neighbour)
    loc = to_local(frame, theta)
    return to_global(frame, loc * jnp.array([1.0, -1.0]))


@jax.jit
def performance_measure(
    initial_mean,
    initial_cov,
    dynamics: LinearDynamics,
    truth,
    serving,
    neighbour,
    R,
    pair_changed,
    close_distance,
    truth_velocity=None,
    close_speed=jnp.inf,
) -> PerformanceMeasure:
    """Approximate performance measure ``C^{PM}`` (5.23-5.24) with the alpha rule [A-15].

    Two Kalman filters run on the noise-free ``z0_t = (2 r_s, r_n - r_s)(theta_t)`` [A-14], each
    with the model linearised about its own solution (5.23): the true sequence about the true
    position, the shadow sequence about the mirror image of the truth in the current baseline.
    ``alpha_t = 0.5`` while the ambiguity is alive, ``1`` otherwise.  The ambiguity is alive at
    the start (the branches are initiated from the same prior) and from every later step where
    the two solutions coincide -- positions closer than ``close_distance``, as (5.24) is written
    -- until the next change of the unordered BS pair.  At such a step the shadow filter is
    re-initiated from the true filter.  Option (not in the thesis): with ``truth_velocity`` the
    solutions must also coincide in velocity (the truth's and its mirror image's closer than
    ``close_speed``): a CV tracker crossing a baseline at speed keeps its velocity, so the mirror
    hypothesis (which would reverse the cross-baseline velocity) is then not re-born there.

    Args:
        initial_mean: ``(n,)``; initial_cov: ``(n, n)``; dynamics: CV model.
        truth: ``(T, 2)`` true positions [m]; serving, neighbour: ``(T, 2)`` station positions.
        R: ``(2, 2)`` (5.3).
        pair_changed: ``(T,)`` bool, the unordered pair differs from the previous step's.
        close_distance: ``()`` [m] distance between the two solutions below which they count as
            coinciding [A-15].
        truth_velocity: ``(T, 2)`` [m/s] true velocity for the velocity test, or None
            (positions only, as (5.24)).
        close_speed: ``()`` [m/s] velocity-difference threshold (used with ``truth_velocity``).

    Returns:
        :class:`PerformanceMeasure`.
    """
    n = initial_mean.shape[-1]
    pad = jnp.zeros((2, n - 2), truth.dtype)
    shadow = jax.vmap(_mirror)(truth, serving, neighbour)
    close = jnp.linalg.norm(shadow - truth, axis=-1) < close_distance
    if truth_velocity is not None:
        # the mirror image's velocity: reflect about the baseline direction
        d = neighbour - serving
        u = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        v = jnp.asarray(truth_velocity, truth.dtype)
        v_shadow = 2.0 * jnp.sum(v * u, -1, keepdims=True) * u - v
        close = close & (jnp.linalg.norm(v_shadow - v, axis=-1) < close_speed)

    def linearised_update(x, P, theta_lin, z0, s, nb):
        Hp = jax.jacfwd(tof_tdoa_mean)(theta_lin, s, nb)
        H = jnp.concatenate([Hp, pad], axis=1)
        resid = z0 - tof_tdoa_mean(theta_lin, s, nb) - Hp @ (x[:2] - theta_lin)
        xm, Pm, _, _ = condition_on(x, P, H, R, resid)
        return xm, Pm

    def step(carry, inputs):
        xt, Pt, xs, Ps, alive, first = carry
        th, sh, s, nb, changed, cl = inputs
        reinit = cl & ~first
        xs = jnp.where(reinit, xt, xs)
        Ps = jnp.where(reinit, Pt, Ps)
        alive = first | cl | (alive & ~changed)
        z0 = tof_tdoa_mean(th, s, nb)
        xt, Pt = linearised_update(xt, Pt, th, z0, s, nb)
        xs, Ps = linearised_update(xs, Ps, sh, z0, s, nb)
        a = jnp.where(alive, 0.5, 1.0)
        mean = a * xt + (1 - a) * xs
        dt_, ds_ = xt - mean, xs - mean
        C = a * (Pt + jnp.outer(dt_, dt_)) + (1 - a) * (Ps + jnp.outer(ds_, ds_))
        out = (C, mean, a, xt, xs, jnp.sqrt(jnp.trace(C[:2, :2])))
        xt, Pt = predict(xt, Pt, dynamics.F, dynamics.Q)
        xs, Ps = predict(xs, Ps, dynamics.F, dynamics.Q)
        return (xt, Pt, xs, Ps, alive, jnp.asarray(False)), out

    x0 = jnp.asarray(initial_mean, truth.dtype)
    P0 = jnp.asarray(initial_cov, truth.dtype)
    init = (x0, P0, x0, P0, jnp.asarray(True), jnp.asarray(True))
    xs_in = (truth, shadow, serving, neighbour, jnp.asarray(pair_changed, bool), close)
    _, outs = lax.scan(step, init, xs_in)
    return PerformanceMeasure(*outs)
