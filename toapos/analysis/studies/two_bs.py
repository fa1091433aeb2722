"""The thesis's Chapter 5 study: two-BS TOF + TDOA fusion with a jump-Markov filter bank.

``toapos study two-bs --runs 1000 --out DIR`` (thesis Sec. 5.2.1).  The whole Monte Carlo
study is one jitted, ``vmap``-ped function (:func:`simulate_runs`): per run, noisy (TOF, TDOA)
pairs (5.2) -> UT pseudo-measurements of both modes (Algorithm 3) -> Kalman filter bank with
M = 2 (Algorithm 4) -> state selection at handovers (5.18), MMSE estimate (5.19), and the
approximate performance measure (5.24) from the run's own initialisation.

Values the thesis leaves open are fields of :class:`TwoBSConfig`, all written to config.json and
report.md.  The flower trajectory (not given by the thesis, [N-13]) is the 6-petal polar curve
around BS5

    r(phi) = r0 - a cos(6 phi),  phi(t) = omega (t - t_1),   r0 = 695 m, a = 95 m,
    omega = (pi/6) / 17.5 rad/s,

sampled at t = 1, 2, ..., 210 s (T = 1 s, one full flower).  It starts at (600, 0) on the BS5-BS1
baseline, reaches phi = 30 deg (the BS1/BS2 bisector, where the neighbour changes from BS1 to BS2)
at t = 18.5 s, so the first pair change is at t = 19 s, and passes (689.6, 384.6) at t = 18 s
(thesis: (690, 390)).  Speed ``omega sqrt(r^2 + r'^2)`` is 18.0 m/s at the petal minima (on the
baselines), 26.9 m/s at phi = 15 deg and 23.6 m/s at the petal tips (r = 790 m < 866 m, so BS5
serves throughout and the neighbour cycles BS1 -> BS2 -> ... -> BS6 -> BS1).

Start [S-4].  Fig. 5.8 shows the weights of both modes equal until the first pair change
(t = 19 s); that needs a prior that is mirror-symmetric about the BS5-BS1 baseline.  The default
filter start is therefore the closest BS itself (on the baseline, the thesis's real-data
initialisation, Sec. 5.2.2); the thesis's simulation text (a uniform draw in a 50 m disc around
the closest BS, P0 sd 10 m [A-25]) is the ``init="disc"`` variant: its random cross-baseline
offset, held with sd 10 m while the pseudo-measurements carry almost no cross-baseline
information near the baseline, commits the bank to one mode long before the pair change.

Contract: :func:`run` (config -> :class:`TwoBSResult` with the main study and its variants, no
I/O) and :func:`write` (result -> report.md, config.json, summary.json, curves.csv, figures).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from toapos.inference import filter_bank as fb
from toapos.models.dynamics import constant_velocity, position_selector

__all__ = [
    "SITES_83B",
    "TwoBSConfig",
    "TwoBSResult",
    "checks",
    "flower_trajectory",
    "run",
    "run_two_bs",
    "select_pairs",
    "simulate_runs",
    "site_positions",
    "study_inputs",
    "variant_label",
    "variants",
    "write",
]

#: The 7-site layout, ISD 1500 m [N-12].  ``hex_sites(1, 1500)`` has the same
#: points in another order.
SITES_83B: dict[str, tuple[float, float]] = {
    "BS1": (1500.0, 0.0),
    "BS2": (750.0, 1299.0),
    "BS3": (-750.0, 1299.0),
    "BS4": (-750.0, -1299.0),
    "BS5": (0.0, 0.0),
    "BS6": (750.0, -1299.0),
    "BS7": (-1500.0, 0.0),
}


@dataclass(frozen=True)
class TwoBSConfig:
    """Settings of the Chapter 5 study.  ``[N-n]``/``[A-n]`` (docs/assumptions.md) mark open values.

    Attributes:
        runs: Monte Carlo runs (thesis 1000).
        seed: seed of every random draw.
        dt: sampling period T [s] [A-24].
        num_steps: number of reports (t = dt, 2 dt, ...) [N-13: one full flower, 210 s].
        r0, amplitude, petals: flower ``r = r0 - amplitude cos(petals phi)`` [m] [N-13].
        omega: angular speed [rad/s] [N-13: first pair change at t = 19 s].
        sigma_dl, sigma_ul: link noise std [m] [A-13].
        sigma_w: process noise [m/s^2] (thesis).
        init_radius: initial position uniform in this disc around the closest BS [m] (thesis).
        p0_pos_std, p0_vel_std: P0 standard deviations [m], [m/s] [A-25].
        num_branches: M (thesis 2).
        ut_lambda: UT lambda [N-8].
        stay: sticky Pi stay probability, or None for uniform Pi [A-12].
        close_factor: the two solutions count as coinciding for the alpha rule of (5.24) [A-15]
            when closer than ``close_factor * sigma_dl``.
        close_speed: ``None`` (the default): alpha on positions only, as (5.24) is written;
            a number [m/s]: also require the velocities of the truth and of its mirror image to
            differ by less than this (an option, not in the thesis).
        clip_eps: margin of the r21 clipping [m] [N-9].
        min_variance: diagonal regularisation of Lambda [m^2] [N-10].
        renormalise: renormalise kept weights after pruning [N-10].
        init: ``"closest-bs"`` (default [S-4]: x0 exactly at the closest BS, the thesis's
            real-data initialisation, Sec. 5.2.2; mirror-symmetric about the first baseline, so
            the weights stay equal until the first pair change as in Fig. 5.8) or ``"disc"``
            (the simulation text, Sec. 5.2.1: x0 uniform in the ``init_radius`` disc around the
            closest BS).
        pseudo: pseudo-measurement moments: ``"ut"`` (Algorithm 3, thesis) or ``"gauss"`` (5.5).
        resolve_factor: the mode counts as resolvable at steps where the two solutions are more
            than ``resolve_factor * sigma_dl`` apart (for the mode-agreement statistics) [N-14].
        collinear_angle_deg: a point counts as near-collinear with its BS pair when the angle
            BS1-UE-BS2 is within this many degrees of 180 (or of 0) [N-14, used for the CRLB check].
    """

    runs: int = 1000
    seed: int = 0
    dt: float = 1.0
    num_steps: int = 210
    r0: float = 695.0
    amplitude: float = 95.0
    petals: int = 6
    omega: float = float(np.pi / 6.0 / 17.5)
    sigma_dl: float = 8.0
    sigma_ul: float = 8.0
    sigma_w: float = 1.0
    init_radius: float = 50.0
    p0_pos_std: float = 10.0
    p0_vel_std: float = 1.0
    num_branches: int = 2
    ut_lambda: float = 1.0
    stay: float | None = None
    close_factor: float = 4.0
    close_speed: float | None = None
    clip_eps: float = 1e-3
    min_variance: float = 1e-6
    renormalise: bool = True
    collinear_angle_deg: float = 20.0
    init: str = "closest-bs"
    resolve_factor: float = 10.0
    pseudo: str = "ut"


NOT_FROM_THESIS = {
    "dt": "A-24: garbled; T = 1 s from the Fig. 5.5/5.8 indexing",
    "num_steps": "N-13: duration not given; one full flower",
    "r0": "N-13: flower equation not given",
    "amplitude": "N-13: flower equation not given",
    "petals": "N-13: flower equation not given",
    "omega": "N-13: speed chosen so that the first pair change is at t = 19 s",
    "sigma_dl": "A-13: 'sigma = 8 m' of Fig. 5.6 read as sigma_dl = sigma_ul = 8 m",
    "sigma_ul": "A-13",
    "p0_pos_std": "A-25: garbled, most plausible 10 m",
    "p0_vel_std": "A-25: garbled, most plausible 1 m/s",
    "ut_lambda": "N-8: lambda not given",
    "stay": "A-12: Pi not given; None = uniform 0.5",
    "close_factor": "A-15: alpha = 0.5 while the solutions are closer than close_factor*sigma_dl",
    "close_speed": "A-15: option, not in (5.24): None = positions only as written; a number = "
                   "also mirror velocities closer than close_speed [m/s]",
    "clip_eps": "N-9: infeasibility handling",
    "min_variance": "N-10: floor on Lambda",
    "renormalise": "N-10: Fig. 5.8 shows normalised weights after pruning",
    "init": "S-4: 'closest-bs' (symmetric, reproduces Fig. 5.8; the thesis's real-data start); "
            "'disc' = the simulation text (50 m disc around the closest BS)",
    "resolve_factor": "N-14: separation above which the mode must be right (statistics only)",
    "collinear_angle_deg": "N-14: definition of 'collinear points' for the CRLB check",
}


def site_positions() -> tuple[list[str], np.ndarray]:
    """Names and ``(7, 2)`` positions [m] of the seven sites [N-12]."""
    names = list(SITES_83B)
    return names, np.array([SITES_83B[n] for n in names])


def flower_trajectory(cfg: TwoBSConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Report times ``(T,)`` [s], true positions ``(T, 2)`` [m] and velocities ``(T, 2)`` [m/s]."""
    t = cfg.dt * np.arange(1, cfg.num_steps + 1)
    phi = cfg.omega * (t - t[0])
    r = cfg.r0 - cfg.amplitude * np.cos(cfg.petals * phi)
    dr = cfg.petals * cfg.amplitude * np.sin(cfg.petals * phi)  # dr/dphi
    c, s = np.cos(phi), np.sin(phi)
    vel = cfg.omega * np.stack([dr * c - r * s, dr * s + r * c], axis=1)
    return t, np.stack([r * c, r * s], axis=1), vel


def select_pairs(positions: np.ndarray, sites: np.ndarray) -> dict[str, np.ndarray]:
    """Serving = nearest, neighbour = second-nearest site (Sec. 5.2.1) and the change flags.

    Returns:
        dict of ``serving``, ``neighbour`` ``(T,)`` site indices, ``pair_changed`` ``(T,)``
        (unordered pair differs from the previous step's: a handover that brings a new BS),
        ``role_swap`` ``(T,)`` (same two BSs, roles exchanged: maps delta -> -delta).
    """
    d = np.linalg.norm(positions[:, None, :] - sites[None], axis=-1)
    order = np.argsort(d, axis=1, kind="stable")
    s, n = order[:, 0], order[:, 1]
    prev_s, prev_n = np.r_[s[0], s[:-1]], np.r_[n[0], n[:-1]]
    same_set = np.minimum(s, n) == np.minimum(prev_s, prev_n)
    same_set &= np.maximum(s, n) == np.maximum(prev_s, prev_n)
    changed = ~same_set
    swap = same_set & (s != prev_s)
    changed[0] = swap[0] = False
    return {"serving": s, "neighbour": n, "pair_changed": changed, "role_swap": swap}


@partial(jax.jit, static_argnames=("num_branches", "renormalise", "lam", "method"))
def simulate_runs(
    keys,
    truth,
    serving,
    neighbour,
    pair_changed,
    role_swap,
    initial_means,
    initial_cov,
    dynamics,
    R,
    log_transition,
    close_distance,
    truth_velocity,
    close_speed,
    clip_eps,
    min_variance,
    *,
    num_branches: int = 2,
    renormalise: bool = True,
    lam: float = 1.0,
    method: str = "ut",
):
    """All Monte Carlo runs of the study at once (``vmap`` over runs).

    Args:
        keys: ``(runs, 2)`` PRNG keys (one per run, for the link noise).
        truth: ``(T, 2)``; serving, neighbour: ``(T, 2)`` station positions [m].
        pair_changed, role_swap: ``(T,)`` bool.
        initial_means: ``(runs, 4)`` x0 per run; initial_cov: ``(4, 4)``.
        dynamics: CV model; R: ``(2, 2)`` (5.3); log_transition: ``(T, 2, 2)``.
        close_distance, close_speed, clip_eps, min_variance: see :class:`TwoBSConfig`.
        truth_velocity: ``(T, 2)`` [m/s] (for the alpha rule of the performance measure).

    Returns:
        dict of per-run arrays: ``z (runs, T, 2)``, ``status (runs, T)``, ``mmse (runs, T, 4)``,
        ``selected (runs, T, 4)``, ``selected_modes (runs, T)``, ``log_weights (runs, T, M)``,
        ``modes (runs, T, M)``, ``pm_trace (runs, T)`` (position trace of C_PM), ``alpha (T,)``.
    """
    H = position_selector(4, truth.dtype)
    mu = jax.vmap(fb.tof_tdoa_mean)(truth, serving, neighbour)
    L = jnp.linalg.cholesky(R)

    def one(key, x0):
        e = jax.random.normal(key, truth.shape, truth.dtype) @ L.T
        z = mu + e
        pmeans, pcovs, status = jax.vmap(
            lambda zz, s, n: fb.pseudo_measurements(
                zz, R, s, n, method=method, lam=lam, eps=clip_eps, min_variance=min_variance
            )
        )(z, serving, neighbour)
        bank = fb.filter_bank(
            x0, initial_cov, dynamics, H, pmeans, pcovs, log_transition, role_swap,
            num_branches=num_branches, renormalise=renormalise,
        )  # fmt: skip
        sel = fb.select_states(bank, pair_changed)
        pm = fb.performance_measure(
            x0, initial_cov, dynamics, truth, serving, neighbour, R, pair_changed,
            close_distance, truth_velocity, close_speed,
        )  # fmt: skip
        pm_trace = jnp.trace(pm.cov[:, :2, :2], axis1=1, axis2=2)
        return {
            "z": z,
            "status": status,
            "mmse": bank.mmse_mean,
            "selected": sel.mean,
            "selected_modes": sel.modes,
            "log_weights": bank.log_weights,
            "modes": bank.modes,
            "pm_trace": pm_trace,
            "alpha": pm.alpha,
        }

    out = jax.vmap(one)(keys, initial_means)
    out["alpha"] = out["alpha"][0]
    return out


def _true_modes(truth, serving_xy, neighbour_xy):
    """Sign of the truth's local y in the frame serving -> neighbour (+1 left, -1 right, 0 on)."""
    d = neighbour_xy - serving_xy
    cross = d[:, 0] * (truth[:, 1] - serving_xy[:, 1]) - d[:, 1] * (truth[:, 0] - serving_xy[:, 0])
    local_y = cross / np.linalg.norm(d, axis=1)
    return np.sign(local_y), local_y


def study_inputs(cfg: TwoBSConfig) -> tuple[tuple, dict, dict]:
    """Geometry and the arguments of :func:`simulate_runs` for ``cfg``.

    Returns:
        ``(args, kwargs, geometry)``: ``simulate_runs(*args, **kwargs)`` runs the Monte Carlo;
        ``geometry`` holds ``names, sites, times, truth, velocity, pairs, s_xy, n_xy, R, x0``.
    """
    if cfg.runs < 1 or cfg.num_steps < 2:
        raise ValueError("runs must be >= 1 and num_steps >= 2")
    if cfg.pseudo not in ("ut", "gauss"):
        raise ValueError(f"pseudo must be 'ut' or 'gauss', got {cfg.pseudo!r}")
    if cfg.init not in ("disc", "closest-bs"):
        raise ValueError(f"init must be 'disc' or 'closest-bs', got {cfg.init!r}")
    if cfg.close_speed is not None and not cfg.close_speed > 0:
        raise ValueError(f"close_speed must be None or > 0 m/s, got {cfg.close_speed!r}")
    if cfg.stay is not None and not 0.0 < cfg.stay < 1.0:
        raise ValueError(f"stay must be None or in (0, 1), got {cfg.stay!r}")
    names, sites = site_positions()
    times, truth, velocity = flower_trajectory(cfg)
    pairs = select_pairs(truth, sites)
    s_xy, n_xy = sites[pairs["serving"]], sites[pairs["neighbour"]]
    dtype = jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_noise = jax.random.split(key)
    keys = jax.random.split(k_noise, cfg.runs)
    # initial position uniform in a disc around the closest BS, v0 = 0
    ku, ka = jax.random.split(k_init)
    radius = cfg.init_radius if cfg.init == "disc" else 0.0
    rad = radius * jnp.sqrt(jax.random.uniform(ku, (cfg.runs,), dtype))
    ang = 2 * jnp.pi * jax.random.uniform(ka, (cfg.runs,), dtype)
    closest = sites[np.argmin(np.linalg.norm(sites - truth[0], axis=1))]
    x0 = jnp.stack(
        [closest[0] + rad * jnp.cos(ang), closest[1] + rad * jnp.sin(ang)]
        + [jnp.zeros(cfg.runs, dtype)] * 2,
        axis=1,
    )
    P0 = jnp.diag(jnp.array([cfg.p0_pos_std**2] * 2 + [cfg.p0_vel_std**2] * 2, dtype))
    dyn = constant_velocity(cfg.dt, cfg.sigma_w, dtype)
    R = fb.tof_tdoa_covariance(cfg.sigma_dl, cfg.sigma_ul).astype(dtype)
    log_pi = fb.transition_matrices(pairs["pair_changed"], cfg.stay).astype(dtype)
    args = (
        keys, jnp.asarray(truth, dtype), jnp.asarray(s_xy, dtype), jnp.asarray(n_xy, dtype),
        jnp.asarray(pairs["pair_changed"]), jnp.asarray(pairs["role_swap"]), x0, P0, dyn, R,
        log_pi, cfg.close_factor * cfg.sigma_dl, jnp.asarray(velocity, dtype),
        jnp.inf if cfg.close_speed is None else cfg.close_speed,
        cfg.clip_eps, cfg.min_variance,
    )  # fmt: skip
    kw = dict(num_branches=cfg.num_branches, renormalise=cfg.renormalise, lam=cfg.ut_lambda,
              method=cfg.pseudo)  # fmt: skip
    geometry = dict(names=names, sites=sites, times=times, truth=truth, velocity=velocity,
                    pairs=pairs, s_xy=s_xy, n_xy=n_xy, R=R, x0=x0)  # fmt: skip
    return args, kw, geometry


# the study's post-processing programs, compiled once per process (not once per call)
@jax.jit
def _crlb_along(truth, s_xy, n_xy, R):
    """sqrt(tr CRLB) of (5.20-5.22) at every epoch of the route."""
    return jax.vmap(lambda th, s, n: fb.crlb_tof_tdoa(th, s, n, R)[0])(truth, s_xy, n_xy)


@partial(jax.jit, static_argnums=(4, 5))
def _noise_free_solutions(mu, R, s_xy, n_xy, lam: float, eps: float):
    """The UT pseudo-measurements of the noise-free solutions (Fig. 5.3) at every epoch."""
    return jax.vmap(lambda zz, s, n: fb.pseudo_measurements(zz, R, s, n, lam=lam, eps=eps)[0])(
        mu, s_xy, n_xy)


def run_two_bs(cfg: TwoBSConfig, *, quiet: bool = True) -> dict:
    """Run the study and return every array needed by the report (NumPy, float64).

    Returns:
        dict with the configuration, geometry (``times``, ``truth``, ``sites``, pairs), the
        per-run outputs of :func:`simulate_runs`, derived curves (``rmse_mmse``, ``rmse_sel``,
        ``pm_bound``, ``crlb``), noise-free solutions of both modes, and ``seconds``.
    """
    args, kw, g = study_inputs(cfg)
    names, sites, times, truth, velocity = (
        g["names"],
        g["sites"],
        g["times"],
        g["truth"],
        g["velocity"],
    )
    pairs, s_xy, n_xy, R, x0 = g["pairs"], g["s_xy"], g["n_xy"], g["R"], g["x0"]
    t0 = time.perf_counter()
    out = jax.block_until_ready(simulate_runs(*args, **kw))
    seconds = time.perf_counter() - t0
    out = {k: np.asarray(v) for k, v in out.items()}

    err_mmse = np.linalg.norm(out["mmse"][..., :2] - truth, axis=-1)
    err_sel = np.linalg.norm(out["selected"][..., :2] - truth, axis=-1)
    crlb = np.asarray(_crlb_along(jnp.asarray(truth), jnp.asarray(s_xy), jnp.asarray(n_xy),
                                  jnp.asarray(R)))
    true_modes, local_y = _true_modes(truth, s_xy, n_xy)
    # noise-free UT solutions of both modes (Fig. 5.3)
    mu = np.asarray(
        jax.vmap(fb.tof_tdoa_mean)(jnp.asarray(truth), jnp.asarray(s_xy), jnp.asarray(n_xy))
    )
    nf = _noise_free_solutions(jnp.asarray(mu), jnp.asarray(R), jnp.asarray(s_xy),
                               jnp.asarray(n_xy), cfg.ut_lambda, cfg.clip_eps)
    u1 = truth - s_xy
    u2 = truth - n_xy
    cosang = np.sum(u1 * u2, 1) / (np.linalg.norm(u1, axis=1) * np.linalg.norm(u2, axis=1))
    angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    collinear = (angle > 180 - cfg.collinear_angle_deg) | (angle < cfg.collinear_angle_deg)
    return {
        "config": cfg,
        "site_names": names,
        "sites": sites,
        "times": times,
        "truth": truth,
        "velocity": velocity,
        **pairs,
        "true_modes": true_modes,
        "local_y": local_y,
        **out,
        "err_mmse": err_mmse,
        "err_sel": err_sel,
        "rmse_mmse": np.sqrt(np.mean(err_mmse**2, axis=0)),
        "rmse_sel": np.sqrt(np.mean(err_sel**2, axis=0)),
        "pm_bound": np.sqrt(np.mean(out["pm_trace"], axis=0)),
        "crlb": crlb,
        "collinear": collinear,
        "noise_free_solutions": np.asarray(nf),
        "initial_means": np.asarray(x0),
        "seconds": seconds,
    }


def checks(res: dict) -> dict:
    """The thesis's statements (Figs. 5.6, 5.8) and the mode-resolution statistics [N-14]."""
    cfg = res["config"]
    changes = np.flatnonzero(res["pair_changed"])
    first = int(changes[0]) if len(changes) else res["truth"].shape[0]
    w = np.exp(res["log_weights"])  # (runs, T, M)
    # label-free: where both solutions coincide the mode labels carry no meaning
    w_top = w.max(axis=-1)  # (runs, T) weight of the best kept branch
    before = w_top[:, :first] - 0.5
    after = w_top[:, first] - 0.5 if first < w_top.shape[1] else np.array([np.nan])
    # selected mode = truth after the first change, where the two solutions are well apart
    far = 2.0 * np.abs(res["local_y"]) > cfg.resolve_factor * cfg.sigma_dl
    mask = far.copy()
    mask[:first] = False
    agree = res["selected_modes"][:, mask] == res["true_modes"][mask][None]
    # steps where the truth is > 100 m from the baseline: an error above that distance means
    # the estimate sits on the mirror side
    wide = np.abs(res["local_y"]) > 100.0
    wide[:first] = False
    crlb = res["crlb"]
    away = ~res["collinear"]
    pooled = res["err_mmse"].ravel()
    pooled_sel = res["err_sel"].ravel()
    ratio = res["rmse_mmse"] / res["pm_bound"]
    return {
        "first_pair_change_s": float(res["times"][first]) if first < len(res["times"]) else None,
        "num_pair_changes": len(changes),
        "num_role_swaps": int(np.sum(res["role_swap"])),
        "weights_before_first_change_max_abs_dev_from_half_median_run": float(
            np.median(before.max(axis=1))
        ),
        "weights_at_first_change_abs_dev_from_half_median_run": float(np.median(after)),
        "fraction_runs_collapsed_at_first_change": float(np.mean(after > 0.49)),
        "fraction_runs_selected_modes_equal_truth_after_first_change": float(
            np.mean(agree.all(axis=1))
        ),
        "fraction_steps_selected_mode_correct_after_first_change": float(np.mean(agree)),
        "crlb_max_away_from_collinear_m": float(np.max(crlb[away])) if away.any() else None,
        "fraction_crlb_below_80m_away_from_collinear": float(np.mean(crlb[away] < 80.0)),
        "fraction_crlb_below_80m_all_points": float(np.mean(crlb < 80.0)),
        "rmse_mmse_mean_m": float(np.mean(res["rmse_mmse"])),
        "rmse_sel_mean_m": float(np.mean(res["rmse_sel"])),
        "pm_bound_mean_m": float(np.mean(res["pm_bound"])),
        "rmse_over_pm_mean": float(np.mean(ratio)),
        "rmse_over_pm_median": float(np.median(ratio)),
        "rmse_over_pm_max": float(np.max(ratio)),
        "median_sel_error_over_pm_after_first_change_median": float(
            np.median(np.median(res["err_sel"], axis=0)[first:] / res["pm_bound"][first:])
        ),
        "fraction_runs_on_mirror_somewhere_after_first_change": float(
            np.mean((res["err_sel"][:, wide] > np.abs(res["local_y"][wide])[None]).any(axis=1))
        ),
        "err95_mmse_m": float(np.percentile(pooled, 95)),
        "err95_selected_m": float(np.percentile(pooled_sel, 95)),
        "fraction_infeasible_measurements": float(np.mean(res["status"] != 0)),
        "seconds_run": float(res["seconds"]),
    }


def variant_label(cfg: TwoBSConfig) -> str:
    """Short label of a study variant: initialisation, P0, moments, transition matrix, alpha."""
    label = f"init {cfg.init}"
    if cfg.p0_pos_std != 10.0:
        label += f", P0 sd {cfg.p0_pos_std:g} m"
    if cfg.pseudo != "ut":
        label += f", {cfg.pseudo}"
    if cfg.stay is not None:
        label += f", sticky {cfg.stay:g}"
    if cfg.close_speed is not None:
        label += f", alpha velocity test {cfg.close_speed:g} m/s"
    return label


def variants(cfg: TwoBSConfig) -> list[TwoBSConfig]:
    """The comparisons the report shows beside ``cfg``: the other start (the thesis's disc or
    the symmetric one), the disc with P0 sd 100 m (the other way to Fig. 5.8), the alpha rule
    with the velocity test, and the Gauss approximation (5.5) in place of the UT."""
    other = "disc" if cfg.init == "closest-bs" else "closest-bs"
    out = [dataclasses.replace(cfg, init=other)]
    if cfg.init != "disc" or cfg.p0_pos_std != 100.0:
        out.append(dataclasses.replace(cfg, init="disc", p0_pos_std=100.0))
    out.append(dataclasses.replace(cfg, close_speed=2.0 if cfg.close_speed is None else None))
    out.append(dataclasses.replace(cfg, pseudo="gauss" if cfg.pseudo == "ut" else "ut"))
    return out


@dataclass
class TwoBSResult:
    """What :func:`run` computes and :func:`write` writes.

    Attributes:
        config: the main study's settings.
        main: the arrays of the main study (:func:`run_two_bs`).
        summary: :func:`checks` of the main study.
        variants: ``(label, arrays, summary)`` of each comparison (:func:`variants`).
        seconds: wall time per variant, including compilation.
    """

    config: TwoBSConfig
    main: dict
    summary: dict
    variants: list = dataclasses.field(default_factory=list)
    seconds: dict = dataclasses.field(default_factory=dict)


def run(cfg: TwoBSConfig, *, with_variants: bool = True, quiet: bool = True) -> TwoBSResult:
    """Run the Chapter 5 study (and its comparison variants); no I/O."""
    main = run_two_bs(cfg, quiet=quiet)
    seconds = {variant_label(cfg): main["seconds"]}
    out = []
    for v in variants(cfg) if with_variants else []:
        r = run_two_bs(v, quiet=quiet)
        seconds[variant_label(v)] = r["seconds"]
        out.append((variant_label(v), r, checks(r)))
    return TwoBSResult(cfg, main, checks(main), out, seconds)


#: Per headline number: the summary key, its label, and the assumptions that drive it.
_HEADLINES = (
    ("rmse_over_pm_mean", "mean over time of RMSE (5.19) / sqrt(tr C_PM) (5.24)",
     "[S-4] start, [A-15] alpha rule on positions (and its close_factor), [A-25] P0, [A-13] "
     "sigma = 8 m, [A-24] T = 1 s, flower [N-13]"),
    ("err95_selected_m", "95 % error of the state-selection estimate (5.18) [m]",
     "[S-4] start, [A-12] uniform Pi, [A-13] sigma = 8 m, flower [N-13] (baseline crossings)"),
    ("err95_mmse_m", "95 % error of the MMSE estimate (5.19) [m]",
     "[S-4] start (the ambiguity before t = 19 s puts the MMSE between the solutions)"),
    ("fraction_runs_on_mirror_somewhere_after_first_change",
     "share of runs on the mirror solution somewhere after the first change",
     "[S-4] start, [A-12] uniform Pi, M = 2 pruning (thesis)"),
    ("weights_before_first_change_max_abs_dev_from_half_median_run",
     "median run's largest |w - 1/2| before the first pair change (Fig. 5.8: 0)",
     "[S-4] start, [A-25] P0"),
    ("fraction_crlb_below_80m_away_from_collinear", "CRLB (5.22) < 80 m away from collinear points",
     "[A-13] sigma = 8 m and mu = (2 r1, r21); collinear_angle_deg [N-14]"),
)


def write(result: TwoBSResult, out_dir: str | Path) -> Path:
    """Write report.md, figures/*.png, config.json, summary.json and curves.csv into ``out_dir``."""
    from toapos.analysis import plots
    from toapos.analysis.report import Report
    from toapos.io import write_json, write_table

    out = Path(out_dir)
    res, cfg, summary = result.main, result.config, result.summary
    config = dataclasses.asdict(cfg)
    write_json(out / "config.json", {
        "config": config, "not_from_thesis": NOT_FROM_THESIS, "sites": SITES_83B,
        "variants": [{"label": lab, "config": dataclasses.asdict(r["config"])}
                     for lab, r, _ in result.variants]})  # fmt: skip
    write_json(out / "summary.json", {
        "main": summary, "main_label": variant_label(cfg),
        "variants": [{"label": lab, "summary": sm, "config": dataclasses.asdict(r["config"])}
                     for lab, r, sm in result.variants],
    })  # fmt: skip
    import pandas as pd

    curves = pd.DataFrame(
        {
            "time_s": res["times"],
            "true_x_m": res["truth"][:, 0],
            "true_y_m": res["truth"][:, 1],
            "serving": [res["site_names"][i] for i in res["serving"]],
            "neighbour": [res["site_names"][i] for i in res["neighbour"]],
            "pair_changed": res["pair_changed"],
            "rmse_mmse_m": res["rmse_mmse"],
            "rmse_selected_m": res["rmse_sel"],
            "pm_bound_m": res["pm_bound"],
            "alpha_true": res["alpha"],
            "crlb_m": res["crlb"],
        }
    )
    write_table(out / "curves.csv", curves)

    rep = Report(out, "Two-BS TOF + TDOA fusion with a jump-Markov filter bank (thesis Ch. 5)")
    rep.text(
        f"{cfg.runs} Monte Carlo runs, seed {cfg.seed}, {cfg.num_steps} reports at T = {cfg.dt} s "
        f"[A-24] on the 7-site layout [N-12] (ISD 1500 m). Serving = nearest, neighbour "
        "= second-nearest site. Per report: one TOF and one TDOA (5.2) with "
        f"σ_dl = {cfg.sigma_dl} m, σ_ul = {cfg.sigma_ul} m [A-13]; UT pseudo-measurements of "
        f"both modes (Algorithm 3, λ = {cfg.ut_lambda}); CV model with σ_w = {cfg.sigma_w} m/s²; "
        f"Kalman filter bank (Algorithm 4) with M = {cfg.num_branches}; Π "
        f"{'uniform [A-12]' if cfg.stay is None else f'sticky {cfg.stay} [A-12]'}. Main study: "
        f"**{variant_label(cfg)}**. The vmapped study took {res['seconds']:.1f} s including "
        "compilation."
    )
    rep.heading("Headline numbers and the assumptions that drive them")
    rep.table([{"number": label, variant_label(cfg): summary[key],
                **{lab: sm[key] for lab, _, sm in result.variants}, "driven by": drive}
               for key, label, drive in _HEADLINES], floatfmt=".3g")
    rep.text(
        "Start [S-4]. Fig. 5.8 shows both weights equal until the first pair change at t = 19 s. "
        "Equal weights need a prior that is mirror-symmetric about the BS5–BS1 baseline: the "
        "filter starts exactly at the closest BS (BS5, on that baseline; the thesis's real-data "
        "initialisation). With the simulation text's start (x0 uniform in a 50 m disc around "
        "BS5, P0 = diag(10², 10², 1, 1) [A-25]) each run's random cross-baseline offset, held "
        "with σ = 10 m while the pseudo-measurements carry almost no cross-baseline information "
        "near the baseline, favours one mode long before the pair change; with M = 2 pruning the "
        "other lineage is lost, and the run follows the mirror solution when it picked wrong. "
        "With P0 sd 100 m the same disc start is nearly symmetric again."
    )
    rep.text(
        "α of (5.24) [A-15]: ½ from the start and from every step where the two solutions "
        f"coincide (closer than {cfg.close_factor:g}·σ_dl = {cfg.close_factor * cfg.sigma_dl:g} m"
        + (")" if cfg.close_speed is None else
           f" and mirror velocities within {cfg.close_speed:g} m/s, an option not in the thesis)")
        + " until the next change of the unordered BS pair; 1 otherwise. The flower crosses a "
        "baseline at every petal minimum, so the position-only rule (as (5.24) is written) "
        "re-arms the ambiguity there; the velocity test (a CV tracker keeps its cross-baseline "
        "velocity through the crossing) is the variant."
    )
    sums = [(variant_label(cfg), summary)] + [(lab, sm) for lab, _, sm in result.variants]

    def rows_of(items):
        return [{"quantity": label, **{name: sm[key] for name, sm in sums}} for label, key in items]

    rep.heading("Checks of the thesis's statements (Figs. 5.6, 5.8) [N-14]")
    rep.table(rows_of([
        ("weights equal until the first pair change: median over runs of max (w_best − ½)",
         "weights_before_first_change_max_abs_dev_from_half_median_run"),
        ("weights collapse at the first pair change: fraction of runs with w_best > 0.99",
         "fraction_runs_collapsed_at_first_change"),
        (f"selected mode = truth at every step after the first change where the solutions are "
         f"> {cfg.resolve_factor * cfg.sigma_dl:g} m apart: fraction of runs",
         "fraction_runs_selected_modes_equal_truth_after_first_change"),
        ("selected mode correct: fraction of those steps",
         "fraction_steps_selected_mode_correct_after_first_change"),
        (f"CRLB < 80 m away from collinear points (BS–UE–BS angle not within "
         f"{cfg.collinear_angle_deg:g}° of 0/180): fraction",
         "fraction_crlb_below_80m_away_from_collinear"),
        ("max CRLB away from collinear points [m]", "crlb_max_away_from_collinear_m"),
        ("CRLB < 80 m over all points: fraction", "fraction_crlb_below_80m_all_points"),
    ]), floatfmt=".3g")  # fmt: skip
    rep.heading("Accuracy against the bound")
    rep.table(rows_of([
        ("mean RMSE over time, MMSE (5.19) [m]", "rmse_mmse_mean_m"),
        ("mean RMSE over time, state selection (5.18) [m]", "rmse_sel_mean_m"),
        ("mean sqrt(tr C_PM) (5.24) [m]", "pm_bound_mean_m"),
        ("RMSE / PM over time: mean", "rmse_over_pm_mean"),
        ("RMSE / PM over time: median", "rmse_over_pm_median"),
        ("RMSE / PM over time: max", "rmse_over_pm_max"),
        ("median state-selection error / PM after the first change: median over time",
         "median_sel_error_over_pm_after_first_change_median"),
        ("runs on the mirror side at some step after the first change (selected error above "
         "the truth's distance to the baseline, where that exceeds 100 m): fraction",
         "fraction_runs_on_mirror_somewhere_after_first_change"),
        ("95 % error, MMSE [m]", "err95_mmse_m"),
        ("95 % error, state selection [m]", "err95_selected_m"),
        ("fraction of infeasible (clipped) measurement pairs", "fraction_infeasible_measurements"),
        ("wall time of the vmapped runs incl. compilation [s]", "seconds_run"),
    ]), floatfmt=".3g")  # fmt: skip
    rep.text(
        "The bound is a linearised, noise-free, known-mode quantity: it ignores model mismatch "
        "(the petals' accelerations, 2.5–3.8 m/s², exceed σ_w = 1 m/s²), the bias of the "
        "pseudo-measurements near the baselines, where noise makes many pairs infeasible "
        "(r1 + r2 < D) and the rule of [N-9] puts both solutions on the baseline, and the "
        "occasional wrong lineage kept after a baseline crossing; the RMSE therefore stays above "
        "it. The median error stays close to the bound while the few runs on the mirror solution "
        "(hundreds of metres off) set the RMSE peaks before each pair change."
    )
    _figures(rep, result, plots)
    rep.heading("Settings (values not from the thesis are marked)")
    rep.table(
        [{"setting": k, "value": str(v), "source": NOT_FROM_THESIS.get(k, "thesis")}
         for k, v in config.items()]
    )  # fmt: skip
    return rep.write()


def _figures(rep, result: TwoBSResult, plots) -> None:
    res, cfg = result.main, result.config
    t = res["times"]
    changes = t[res["pair_changed"]]
    sites, names, truth = res["sites"], res["site_names"], res["truth"]
    rep.figure(plots.plot_two_bs_geometry(sites, names, truth, res["noise_free_solutions"],
                                          res["pair_changed"]),
               "two_bs_trajectory", "Fig. 5.3: trajectory, both noise-free solution sets, "
               "BS-pair changes")
    rep.figure(plots.plot_two_bs_crlb(sites, names, truth, res["crlb"],
                                      f"σ_dl = σ_ul = {cfg.sigma_dl:g} m"),
               "two_bs_crlb", "Fig. 5.6: CRLB along the trajectory (capped at 10 km for display)")
    panels = [(res["log_weights"][0], res["modes"][0],
               f"run 0, M = {cfg.num_branches}, {variant_label(cfg)}")]
    panels += [(r["log_weights"][0], r["modes"][0], f"run 0, {lab}")
               for lab, r, _ in result.variants if r["config"].pseudo == cfg.pseudo
               and r["config"].close_speed == cfg.close_speed]
    rep.figure(plots.plot_bank_weights(t, panels, changes), "two_bs_weights",
               "Fig. 5.8: normalised mode weights after pruning, one run, per start; dotted "
               "lines: BS-pair changes")
    other = [(lab, r) for lab, r, _ in result.variants if r["config"].init != cfg.init][:1]
    rep.figure(plots.plot_rmse_against_bound(
        t, [(res["rmse_mmse"], f"RMSE of the MMSE estimate (5.19), {variant_label(cfg)}")]
        + [(r["rmse_mmse"], f"RMSE, {lab}") for lab, r in other],
        [(res["rmse_sel"], f"RMSE after state selection (5.18), {variant_label(cfg)}"),
         (np.median(res["err_sel"], axis=0), "median error after state selection")]
        + [(r["rmse_sel"], f"state selection, {lab}") for lab, r in other],
        res["pm_bound"], changes, f"{cfg.runs} Monte Carlo runs"),
        "two_bs_rmse", "Fig. 5.9: RMSE against the performance measure, and state selection")
    rep.figure(plots.plot_trajectory_scatter(sites, names, truth, res["selected"][..., :2]),
               "two_bs_scatter", "Fig. 5.10: scatter of the estimated trajectories")
    rep.figure(plots.plot_error_cdfs([(res["err_mmse"], "MMSE (5.19)"),
                                      (res["err_sel"], "state selection (5.18)")]),
               "two_bs_cdf", "Error CDF over all runs and steps, with 95th percentiles")

