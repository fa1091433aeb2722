"""The thesis's Chapter 5 study: two-BS TOF + TDOA fusion with a jump-Markov filter bank.

``toapos study two-bs --runs 1000 --out DIR`` (SPEC 8.3, Table 8.3-A/B).  The whole Monte Carlo
study is one jitted, ``vmap``-ped function (:func:`simulate_runs`): per run, noisy (TOF, TDOA)
pairs (5.2) -> UT pseudo-measurements of both modes (Algorithm 3) -> Kalman filter bank with
M = 2 (Algorithm 4) -> state selection at handovers (5.18), MMSE estimate (5.19), and the
approximate performance measure (5.24) from the run's own initialisation.

Values the thesis leaves open are fields of :class:`TwoBSConfig`, all written to config.json and
report.md.  The flower trajectory (not given by the thesis, [NIT]) is the 6-petal polar curve
around BS5

    r(phi) = r0 - a cos(6 phi),  phi(t) = omega (t - t_1),   r0 = 695 m, a = 95 m,
    omega = (pi/6) / 17.5 rad/s,

sampled at t = 1, 2, ..., 210 s (T = 1 s, one full flower).  It starts at (600, 0) on the BS5-BS1
baseline, reaches phi = 30 deg (the BS1/BS2 bisector, where the neighbour changes from BS1 to BS2)
at t = 18.5 s, so the first pair change is at t = 19 s, and passes (689.6, 384.6) at t = 18 s
(thesis: (690, 390)).  Speed ``omega sqrt(r^2 + r'^2)`` is 18.0 m/s at the petal minima (on the
baselines), 26.9 m/s at phi = 15 deg and 23.6 m/s at the petal tips (r = 790 m < 866 m, so BS5
serves throughout and the neighbour cycles BS1 -> BS2 -> ... -> BS6 -> BS1).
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
    "TwoBSConfig",
    "SITES_83B",
    "site_positions",
    "flower_trajectory",
    "select_pairs",
    "simulate_runs",
    "run_two_bs",
    "study_inputs",
    "variant_label",
    "checks",
    "write_two_bs",
]

#: Table 8.3-B (reconstructed 7-site layout), ISD 1500 m.  ``hex_sites(1, 1500)`` has the same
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
    """Settings of the Chapter 5 study.  ``[NIT]``/``[A-n]`` mark values the thesis leaves open.

    Attributes:
        runs: Monte Carlo runs (thesis 1000).
        seed: seed of every random draw.
        dt: sampling period T [s] [A-24].
        num_steps: number of reports (t = dt, 2 dt, ...) [NIT: one full flower, 210 s].
        r0, amplitude, petals: flower ``r = r0 - amplitude cos(petals phi)`` [m] [NIT].
        omega: angular speed [rad/s] [NIT: first pair change at t = 19 s].
        sigma_dl, sigma_ul: link noise std [m] [A-13].
        sigma_w: process noise [m/s^2] (thesis).
        init_radius: initial position uniform in this disc around the closest BS [m] (thesis).
        p0_pos_std, p0_vel_std: P0 standard deviations [m], [m/s] [A-25].
        num_branches: M (thesis 2).
        ut_lambda: UT lambda [NIT].
        stay: sticky Pi stay probability, or None for uniform Pi [A-12].
        close_factor: the two solutions count as coinciding for the alpha rule [A-15] when closer
            than ``close_factor * sigma_dl`` [NIT] ...
        close_speed: ... and their velocities (truth and mirror image) differ by less than this
            [m/s] [NIT].
        clip_eps: margin of the r21 clipping [m] [NIT, SPEC 6.3].
        min_variance: diagonal regularisation of Lambda [m^2] [NIT].
        renormalise: renormalise kept weights after pruning [NIT].
        init: ``"disc"`` (thesis, Table 8.3-A: x0 uniform in the ``init_radius`` disc around the
            closest BS) or ``"closest-bs"`` (x0 exactly at the closest BS, the thesis's real-data
            initialisation, Table 8.3-C; mirror-symmetric about the first baseline).
        pseudo: pseudo-measurement moments: ``"ut"`` (Algorithm 3, thesis) or ``"gauss"`` (5.5).
        resolve_factor: the mode counts as resolvable at steps where the two solutions are more
            than ``resolve_factor * sigma_dl`` apart (for the mode-agreement statistics) [NIT].
        collinear_angle_deg: a point counts as near-collinear with its BS pair when the angle
            BS1-UE-BS2 is within this many degrees of 180 (or of 0) [NIT, used for the CRLB check].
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
    close_speed: float = 2.0
    clip_eps: float = 1e-3
    min_variance: float = 1e-6
    renormalise: bool = True
    collinear_angle_deg: float = 20.0
    init: str = "disc"
    resolve_factor: float = 10.0
    pseudo: str = "ut"


NOT_FROM_THESIS = {
    "dt": "A-24: garbled; T = 1 s from the Fig. 5.5/5.8 indexing",
    "num_steps": "NIT: duration not given; one full flower",
    "r0": "NIT: flower equation not given",
    "amplitude": "NIT: flower equation not given",
    "petals": "NIT: flower equation not given",
    "omega": "NIT: speed chosen so that the first pair change is at t = 19 s",
    "sigma_dl": "A-13: 'sigma = 8 m' of Fig. 5.6 read as sigma_dl = sigma_ul = 8 m",
    "sigma_ul": "A-13",
    "p0_pos_std": "A-25: garbled, most plausible 10 m",
    "p0_vel_std": "A-25: garbled, most plausible 1 m/s",
    "ut_lambda": "NIT: SPEC 6.6 default",
    "stay": "A-12: Pi not given; None = uniform 0.5",
    "close_factor": "A-15/NIT: alpha = 0.5 while solutions closer than close_factor*sigma_dl",
    "close_speed": "A-15/NIT: ... and mirror velocities closer than close_speed [m/s]",
    "clip_eps": "NIT: SPEC 6.3 infeasibility handling",
    "min_variance": "NIT: regularisation of Lambda",
    "renormalise": "NIT: Fig. 5.8 shows normalised weights after pruning",
    "init": "thesis: disc around the closest BS; 'closest-bs' is the real-data variant",
    "resolve_factor": "NIT: separation above which the mode must be right (statistics only)",
    "collinear_angle_deg": "NIT: definition of 'collinear points' for the CRLB check",
}


def site_positions() -> tuple[list[str], np.ndarray]:
    """Names and ``(7, 2)`` positions [m] of Table 8.3-B."""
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
    """Serving = nearest, neighbour = second-nearest site (SPEC 6.1) and the change flags.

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
        log_pi, cfg.close_factor * cfg.sigma_dl, jnp.asarray(velocity, dtype), cfg.close_speed,
        cfg.clip_eps, cfg.min_variance,
    )  # fmt: skip
    kw = dict(num_branches=cfg.num_branches, renormalise=cfg.renormalise, lam=cfg.ut_lambda,
              method=cfg.pseudo)  # fmt: skip
    geometry = dict(names=names, sites=sites, times=times, truth=truth, velocity=velocity,
                    pairs=pairs, s_xy=s_xy, n_xy=n_xy, R=R, x0=x0)  # fmt: skip
    return args, kw, geometry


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
    crlb = np.asarray(
        jax.jit(jax.vmap(lambda th, s, n: fb.crlb_tof_tdoa(th, s, n, R)[0]))(
            jnp.asarray(truth), jnp.asarray(s_xy), jnp.asarray(n_xy)
        )
    )
    true_modes, local_y = _true_modes(truth, s_xy, n_xy)
    # noise-free UT solutions of both modes (Fig. 5.3)
    mu = np.asarray(
        jax.vmap(fb.tof_tdoa_mean)(jnp.asarray(truth), jnp.asarray(s_xy), jnp.asarray(n_xy))
    )
    nf = jax.jit(
        jax.vmap(
            lambda zz, s, n: fb.pseudo_measurements(
                zz, R, s, n, lam=cfg.ut_lambda, eps=cfg.clip_eps
            )[0]
        )
    )(jnp.asarray(mu), jnp.asarray(s_xy), jnp.asarray(n_xy))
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
    """SPEC 8.5 expectations and the mode-resolution statistics, as a flat dict of numbers."""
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


def _figures(rep, res: dict, variant: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    cfg = res["config"]
    t = res["times"]
    truth = res["truth"]
    sites = res["sites"]
    names = res["site_names"]
    changes = t[res["pair_changed"]]

    def draw_sites(ax):
        ax.plot(sites[:, 0], sites[:, 1], "o", color="tab:red", ms=7, label="BS sites")
        for nme, (x, y) in zip(names, sites, strict=True):
            ax.annotate(nme, (x, y), textcoords="offset points", xytext=(6, 6), fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
        ax.set_xlim(-1800, 1800)
        ax.set_ylim(-1600, 1600)
        ax.grid(alpha=0.3)

    # Fig. 5.3: trajectory, both noise-free solution sets, pair-change points
    fig, ax = plt.subplots(figsize=(7, 6.5))
    draw_sites(ax)
    nf = res["noise_free_solutions"]
    ax.plot(nf[:, 0, 0], nf[:, 0, 1], ".", color="tab:blue", ms=3, label=r"solution $\delta=+1$")
    ax.plot(nf[:, 1, 0], nf[:, 1, 1], ".", color="black", ms=3, label=r"solution $\delta=-1$")
    ax.plot(truth[:, 0], truth[:, 1], "-", color="tab:green", lw=2, label="true trajectory")
    pc = truth[res["pair_changed"]]
    ax.plot(pc[:, 0], pc[:, 1], "x", color="red", ms=10, mew=2, label="BS-pair change")
    ax.plot(*truth[0], "s", color="tab:green", ms=8, label="start (600, 0)")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Flower trajectory and noise-free UT solutions (Fig. 5.3)")
    rep.figure(fig, "two_bs_trajectory", "Trajectory, both noise-free solution sets, pair changes")

    # Fig. 5.6: CRLB along the path
    fig, ax = plt.subplots(figsize=(7, 6.5))
    draw_sites(ax)
    crlb = np.clip(res["crlb"], 1.0, 1e4)
    sc = ax.scatter(truth[:, 0], truth[:, 1], c=crlb, cmap="viridis", s=18,
                    norm=LogNorm(vmin=max(1.0, crlb.min()), vmax=min(1e4, crlb.max())))  # fmt: skip
    fig.colorbar(sc, ax=ax, shrink=0.8, label=r"CRLB $\sqrt{\mathrm{tr}\,J^{-1}}$ [m] (log scale)")
    ax.set_title(r"Static CRLB along the path, $\sigma_{dl}=\sigma_{ul}=8$ m (Fig. 5.6)")
    rep.figure(fig, "two_bs_crlb", "CRLB along the trajectory (capped at 10 km for display)")

    # Fig. 5.8: normalised weights of both modes for one run
    panels = [(res, f"init {res['config'].init}")]
    if variant is not None:
        panels.append((variant, f"init {variant['config'].init}"))
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 3.2 * len(panels)), squeeze=False)
    for ax, (r, lab) in zip(axes[:, 0], panels, strict=True):
        w = np.exp(r["log_weights"][0])
        modes = r["modes"][0]
        ax.plot(t, np.sum(np.where(modes == 1, w, 0), 1), "-", color="tab:blue",
                label=r"$\delta=+1$")  # fmt: skip
        ax.plot(t, np.sum(np.where(modes == -1, w, 0), 1), "--", color="black",
                label=r"$\delta=-1$")  # fmt: skip
        for c in changes:
            ax.axvline(c, color="k", ls=":", lw=1)
        ax.set_ylabel("normalised weight")
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlim(0, min(t[-1], 120))
        ax.legend(loc="center right")
        ax.set_title(f"Weights after pruning, run 0, M = 2, {lab} (Fig. 5.8)")
    axes[-1, 0].set_xlabel("time [s]; dotted lines: BS-pair changes")
    rep.figure(fig, "two_bs_weights", "Normalised mode weights of one run with handovers")

    # Fig. 5.9: RMSE vs PM bound, and the state-selection error
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    ax = axes[0]
    ax.semilogy(t, res["rmse_mmse"], label=f"RMSE of the MMSE estimate (5.19), init {cfg.init}")
    if variant is not None:
        ax.semilogy(t, variant["rmse_mmse"], color="tab:purple", lw=1,
                    label=f"RMSE, init {variant['config'].init}")  # fmt: skip
    ax.semilogy(t, res["pm_bound"], "--", label=r"$\sqrt{\mathrm{tr}\,C^{PM}_{t|t}}$ (5.24)")
    ax.set_ylabel("[m]")
    ax.legend()
    ax.set_title(f"{res['config'].runs} Monte Carlo runs (Fig. 5.9a)")
    ax = axes[1]
    ax.semilogy(t, res["rmse_sel"], color="tab:green",
                label=f"RMSE after state selection (5.18), init {cfg.init}")  # fmt: skip
    if variant is not None:
        ax.semilogy(t, variant["rmse_sel"], color="tab:purple", lw=1,
                    label=f"state selection, init {variant['config'].init}")  # fmt: skip
    ax.semilogy(t, np.median(res["err_sel"], axis=0), ":", color="tab:green",
                label=f"median error after state selection, init {cfg.init}")  # fmt: skip
    ax.semilogy(t, res["pm_bound"], "--", color="tab:orange", label="PM bound")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("[m]")
    ax.legend()
    ax.set_title("State-selection estimate (Fig. 5.9b)")
    for a in axes:
        for c in changes:
            a.axvline(c, color="k", ls=":", lw=0.7)
        a.grid(alpha=0.3, which="both")
    rep.figure(fig, "two_bs_rmse", "RMSE against the performance measure, and state selection")

    # Fig. 5.10: estimated-trajectory scatter
    fig, ax = plt.subplots(figsize=(7, 6.5))
    draw_sites(ax)
    sel = res["selected"][..., :2]
    k = min(50, sel.shape[0])
    ax.plot(sel[:k, :, 0].ravel(), sel[:k, :, 1].ravel(), ".", color="tab:gray", ms=1,
            alpha=0.4, label=f"state-selection estimates ({k} runs)")  # fmt: skip
    ax.plot(truth[:, 0], truth[:, 1], "-", color="tab:green", lw=1.5, label="truth")
    mean_sel = sel.mean(axis=0)
    ax.plot(mean_sel[:, 0], mean_sel[:, 1], "-", color="tab:blue", lw=1,
            label=f"mean over {sel.shape[0]} runs")  # fmt: skip
    ax.set_xlim(-1100, 1100)
    ax.set_ylim(-1000, 1000)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Estimated trajectory (Fig. 5.10)")
    rep.figure(fig, "two_bs_scatter", "Scatter of the estimated trajectories")

    # error CDF with the 95th percentile
    fig, ax = plt.subplots(figsize=(7, 4))
    for err, lab in ((res["err_mmse"], "MMSE (5.19)"), (res["err_sel"], "state selection (5.18)")):
        e = np.sort(err.ravel())
        p95 = np.percentile(e, 95)
        line = ax.semilogx(e, np.arange(1, e.size + 1) / e.size, label=f"{lab}: 95 % = {p95:.1f} m")
        ax.axvline(p95, color=line[0].get_color(), ls=":")
    ax.axhline(0.95, color="k", lw=0.7)
    ax.set_xlabel("horizontal error [m]")
    ax.set_ylabel("CDF")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left")
    ax.set_title("Error CDF over all runs and steps")
    rep.figure(fig, "two_bs_cdf", "Error CDF with 95th percentiles")


def variant_label(cfg: TwoBSConfig) -> str:
    """Short label of a study variant: initialisation, moments, transition matrix."""
    label = f"init {cfg.init}"
    if cfg.pseudo != "ut":
        label += f", {cfg.pseudo}"
    if cfg.stay is not None:
        label += f", sticky {cfg.stay:g}"
    return label


def write_two_bs(
    res: dict, out_dir: str | Path, variant: dict | None = None, extras: tuple = ()
) -> Path:
    """Write report.md, figures/*.png, config.json, summary.json and curves.csv into ``out_dir``.

    ``variant``: an optional second result (another initialisation) shown beside the first in
    the tables and figures; ``extras``: further results shown in the tables only.
    """
    from toapos.analysis.report import Report
    from toapos.io import write_json, write_table

    out = Path(out_dir)
    cfg = res["config"]
    summary = checks(res)
    config = dataclasses.asdict(cfg)
    write_json(out / "config.json", {"config": config, "not_from_thesis": NOT_FROM_THESIS,
                                     "sites": SITES_83B})  # fmt: skip
    vsum = checks(variant) if variant is not None else None
    others = [r for r in (variant, *extras) if r is not None]
    write_json(out / "summary.json", {
        "main": summary, "main_label": variant_label(cfg),
        "variants": [{"label": variant_label(r["config"]), "summary": checks(r),
                      "config": dataclasses.asdict(r["config"])} for r in others],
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
        f"on the 7-site layout of Table 8.3-B (ISD 1500 m). Serving = nearest, neighbour = "
        "second-nearest site. Per report: one TOF and one TDOA (5.2) with "
        f"σ_dl = {cfg.sigma_dl} m, σ_ul = {cfg.sigma_ul} m; UT pseudo-measurements of both modes "
        f"(λ = {cfg.ut_lambda}); CV model with σ_w = {cfg.sigma_w} m/s²; Kalman filter bank with "
        f"M = {cfg.num_branches}; Π {'uniform' if cfg.stay is None else f'sticky {cfg.stay}'}. "
        f"The vmapped study took {res['seconds']:.1f} s including compilation."
    )
    rep.text(
        "Flower trajectory [NIT]: r(φ) = r0 − a·cos(6φ) around BS5 with r0 = "
        f"{cfg.r0:g} m, a = {cfg.amplitude:g} m, φ(t) = ω(t − 1 s), ω = (π/6)/17.5 rad/s; speed "
        "18–27 m/s. It starts at (600, 0) on the BS5–BS1 baseline; the first pair change (BS5+BS1 "
        f"→ BS5+BS2) is at t = {summary['first_pair_change_s']} s, with the truth at "
        f"({res['truth'][17, 0]:.0f}, {res['truth'][17, 1]:.0f}) at t = 18 s. Each petal minimum "
        "lies on a BS5 baseline, where both solutions coincide and the ambiguity re-appears until "
        "the next pair change."
    )
    sums = [(variant_label(cfg), summary)] + [
        (variant_label(r["config"]), vsum if r is variant else checks(r)) for r in others
    ]

    def rows_of(items):
        return [{"quantity": label, **{name: sm[key] for name, sm in sums}} for label, key in items]

    rep.heading("SPEC 8.5 checks")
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
    rep.text(
        "With the thesis's initialisation (x0 uniform in a 50 m disc around BS5, P0 = diag(10², "
        "10², 1, 1)) each run's prior is *not* mirror-symmetric about the BS5–BS1 baseline: its "
        "random cross-baseline offset, held with σ = 10 m while the pseudo-measurements carry "
        "almost no cross-baseline information near the baseline, favours one mode long before "
        "the pair change, and with M = 2 pruning the other lineage is lost. Started exactly at "
        "the closest BS (the thesis's real-data initialisation) the two lineages are exact "
        "mirror images, the weights stay at ½ until t = 19 s and collapse there, as in Fig. 5.8."
    )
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
    _figures(rep, res, variant)
    rep.heading("Settings (values not from the thesis are marked)")
    rep.table(
        [{"setting": k, "value": str(v), "source": NOT_FROM_THESIS.get(k, "thesis")}
         for k, v in config.items()]
    )  # fmt: skip
    rep.text(
        "The initial filter state is drawn uniformly in a 50 m disc around the closest BS (BS5), "
        "600 m from the true start, with P0 = diag(10², 10², 1, 1): the first seconds are "
        "dominated by this deliberately poor initialisation (as in the thesis). The performance "
        "measure uses the same per-run initialisation; its α rule [A-15]: α = ½ from the start "
        "and from every step where the two solutions coincide in state space (positions closer "
        f"than {cfg.close_factor:g}·σ_dl = {cfg.close_factor * cfg.sigma_dl:g} m and the "
        "velocities of the truth and of its mirror image closer than "
        f"{cfg.close_speed:g} m/s), until the next change of the unordered BS pair; α = 1 "
        "otherwise. The flower crosses each baseline at 18 m/s, so a CV tracker keeps the true "
        "branch through the crossing (the mirror branch would have to reverse its cross-baseline "
        "velocity) and the ambiguity is alive only until the first pair change. The bound is "
        "a linearised, noise-free, known-mode quantity: it ignores model mismatch (the petals' "
        "accelerations, 2.5–3.8 m/s², exceed σ_w = 1 m/s²), the bias of the pseudo-measurements "
        "near the baselines, where noise makes many pairs infeasible (r1 + r2 < D) and SPEC "
        "6.3's rule puts both solutions on the baseline, and the occasional wrong lineage kept "
        "after a baseline crossing; the RMSE therefore stays above it. The last effect "
        "dominates the RMSE peaks before each pair change: the median error stays close to the "
        "bound while the few runs on the mirror solution (hundreds of metres off) set the RMSE."
    )
    return rep.write()
