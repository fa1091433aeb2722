"""``toapos.track``: tracking of field logs with the EKF or the two-station filter bank.

The field log (DESIGN.md 4, normalised by :mod:`toapos.io`) is turned into fixed-size per-epoch
arrays here (a small conversion of our own: one epoch = one ``(ue, time_s)``), then handed to the
pure JAX filters:

* ``method="ekf"``: extended Kalman filter (Algorithm 2) with the CV model (3.22) on every
  station's measurements of each epoch.  By default the TOF to the serving station and the TOA to
  every station are used (the TDOAs of the campaign are differences of the same TOAs, so using
  both would count each link twice: ``kinds`` overrides this).  The noise covariance of each
  epoch comes from shared one-way link errors (``link_covariance``, eqs. 2.3-2.5, 5.3), and
  chi-square innovation gating (SPEC 4.7) is on by default.
* ``method="filter-bank"``: the thesis's two-station fusion (Ch. 5): per epoch the serving TOF
  and the TDOA of the strongest neighbour against it (largest ``snr_db``; without SNR, the
  smallest TDOA, i.e. the neighbour measured nearest), UT pseudo-measurements of both modes
  (Algorithm 3), the Kalman filter bank (Algorithm 4) and the delayed state selection at
  handovers (5.18).  It needs only two stations per epoch.  An epoch with no TOF but a TOA to the
  serving station uses ``TOF = 2 TOA`` [A-26] (flagged in ``tof_from_toa``); an epoch with no usable
  pair is a prediction step.

Both start at the position of the first epoch's serving station (the TOF station, else the
station with the smallest TOA), with zero velocity and ``P0 = diag(p0_pos_std^2, p0_pos_std^2,
p0_vel_std^2, p0_vel_std^2)`` (thesis Table 8.3-C: "initialised at the closest BS"; SPEC [A-25]
values by default).  Irregular epoch spacing is handled by per-step CV matrices.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from toapos.io import InputError

__all__ = ["track", "error_cdf_figure", "TRACK_METHODS"]

TRACK_METHODS = ("ekf", "filter-bank")


def _station_table(stations: pd.DataFrame) -> tuple[dict[str, int], np.ndarray]:
    ids = [str(s) for s in stations["station"]]
    xy = stations[["x_m", "y_m"]].to_numpy(dtype=np.float64)
    return {s: i for i, s in enumerate(ids)}, xy


def _cv_matrices(times: np.ndarray, sigma_w: float):
    """Per-step CV ``F, Q`` (T, 4, 4): step k predicts from epoch k to epoch k + 1."""
    from toapos.models.dynamics import constant_velocity

    dts = np.diff(times, append=times[-1] + (times[-1] - times[-2] if len(times) > 1 else 1.0))
    dts = np.where(dts > 0, dts, 1.0)
    mats = [constant_velocity(float(d), sigma_w) for d in dts]
    return np.stack([np.asarray(m.F) for m in mats]), np.stack([np.asarray(m.Q) for m in mats])


def _truth(g: pd.DataFrame, times: np.ndarray):
    if "true_x_m" not in g or g["true_x_m"].isna().all():
        return None
    t = (
        g.dropna(subset=["true_x_m", "true_y_m"])
        .groupby("time_s")[["true_x_m", "true_y_m"]]
        .first()
    )
    return t.reindex(times).to_numpy(dtype=np.float64)


def _serving_of(g: pd.DataFrame) -> str | None:
    tof = g[g["kind"] == "tof"]
    if len(tof):
        return str(tof["station"].iloc[0])
    toa = g[g["kind"] == "toa"]
    if len(toa):
        return str(toa.loc[toa["value"].idxmin(), "station"])
    return None


def _initial_state(groups, sid, st_xy, p0_pos_std, p0_vel_std):
    x0 = np.zeros(4)
    for _, g in groups:
        s = _serving_of(g)
        if s is not None:
            x0[:2] = st_xy[sid[s]]
            break
    else:
        x0[:2] = st_xy.mean(axis=0)
    P0 = np.diag([p0_pos_std**2] * 2 + [p0_vel_std**2] * 2)
    return x0, P0


def _track_ekf(m: pd.DataFrame, sid, st_xy, times, opts) -> dict:
    import jax
    import jax.numpy as jnp

    from toapos.inference.kalman import extended_kalman_filter
    from toapos.models import measurements as meas
    from toapos.models.dynamics import LinearDynamics

    kinds = opts["kinds"]
    if kinds is None:
        kinds = ("tof", "toa") if (m["kind"] == "toa").any() else ("tof", "tdoa", "toa")
    use = m[m["kind"].isin(kinds)]
    if use.empty:
        raise InputError(f"track: no measurements of kind {', '.join(kinds)} to use")
    groups = dict(list(use.groupby("time_s", sort=True)))
    T = len(times)
    width = max(len(g) for g in groups.values())
    kind = np.zeros((T, width), np.int32)
    sta = np.zeros((T, width, 2))
    ref = np.zeros((T, width, 2))
    s_id = -np.ones((T, width), np.int32)
    r_id = -np.ones((T, width), np.int32)
    y = np.zeros((T, width))
    mask = np.zeros((T, width), bool)
    for k, t in enumerate(times):
        g = groups.get(t)
        if g is None:
            continue
        n = len(g)
        kind[k, :n] = [meas.KIND_CODES[x] for x in g["kind"]]
        ids = [sid[str(s)] for s in g["station"]]
        sta[k, :n] = st_xy[ids]
        s_id[k, :n] = ids
        rs = [str(r) for r in g["ref_station"]]
        rids = [sid[r] if r else -1 for r in rs]
        ref[k, :n] = [st_xy[i] if i >= 0 else (0.0, 0.0) for i in rids]
        r_id[k, :n] = rids
        y[k, :n] = g["value"].to_numpy(dtype=np.float64)
        mask[k, :n] = np.isfinite(y[k, :n])
    y = np.where(mask, y, 0.0)
    zeros = jnp.zeros((T, width))
    specs = meas.MeasurementSpec(
        jnp.asarray(kind),
        jnp.asarray(sta),
        jnp.asarray(ref),
        jnp.asarray(mask),
        jnp.asarray(s_id),
        jnp.asarray(r_id),
        zeros,
        zeros + 3.5,
        zeros + 1.0,
    )  # fmt: skip  (per-epoch stack: leading axis T; RSS fields unused)
    S = st_xy.shape[0]
    link = jnp.full(S, opts["sigma_dl"])
    up = jnp.full(S, opts["sigma_ul"])
    Rs = jax.vmap(
        lambda sp: meas.link_covariance(sp, link, up, jnp.ones(width), jitter=opts["jitter"])
    )(specs)
    x0, P0 = _initial_state(sorted(groups.items()), sid, st_xy, opts["p0_pos_std"],
                            opts["p0_vel_std"])  # fmt: skip
    F, Q = _cv_matrices(times, opts["sigma_w"])
    res = extended_kalman_filter(
        jnp.asarray(x0), jnp.asarray(P0), LinearDynamics(jnp.asarray(F), jnp.asarray(Q)),
        meas.predict, Rs, jnp.asarray(y), specs, jnp.asarray(mask),
        num_iter=opts["num_iter"], gate_probability=opts["gate_probability"],
        gate=opts["gate"], gate_steps=jnp.arange(T) >= opts["gate_warmup"],
        gate_max_misses=opts["gate_max_misses"],
    )  # fmt: skip
    acc = np.asarray(res.accepted)
    return {
        "mean": np.asarray(res.filtered_means),
        "cov": np.asarray(res.filtered_covs),
        "num_measurements": acc.sum(axis=1),
        "num_rejected": (mask & ~acc).sum(axis=1),
    }


def _pair_epochs(m: pd.DataFrame, sid, st_xy, times):
    """Per epoch: serving TOF + strongest neighbour's TDOA -> (z, serving, neighbour, flags)."""
    T = len(times)
    z = np.zeros((T, 2))
    s_idx = -np.ones(T, np.int64)
    n_idx = -np.ones(T, np.int64)
    from_toa = np.zeros(T, bool)
    by_time = dict(list(m.groupby("time_s", sort=True)))
    for k, t in enumerate(times):
        g = by_time.get(t)
        if g is None:
            continue
        s = _serving_of(g)
        if s is None:
            continue
        tof = g[(g["kind"] == "tof") & (g["station"] == s)]
        if len(tof):
            z1 = float(tof["value"].iloc[0])
        else:
            toa = g[(g["kind"] == "toa") & (g["station"] == s)]
            if not len(toa):
                continue
            z1, from_toa[k] = 2.0 * float(toa["value"].iloc[0]), True
        td = g[(g["kind"] == "tdoa") & (g["ref_station"] == s) & np.isfinite(g["value"])]
        if not len(td):
            continue
        if "snr_db" in td and td["snr_db"].notna().any():
            best = td.loc[td["snr_db"].fillna(-np.inf).idxmax()]
        else:
            best = td.loc[td["value"].idxmin()]
        if not np.isfinite(z1):
            continue
        z[k] = (z1, float(best["value"]))
        s_idx[k], n_idx[k] = sid[s], sid[str(best["station"])]
    return z, s_idx, n_idx, from_toa


def _track_bank(m: pd.DataFrame, sid, st_xy, times, opts) -> dict:
    import jax
    import jax.numpy as jnp

    from toapos.inference import filter_bank as fb
    from toapos.models.dynamics import LinearDynamics, position_selector

    z, s_idx, n_idx, from_toa = _pair_epochs(m, sid, st_xy, times)
    valid = (s_idx >= 0) & (n_idx >= 0) & (s_idx != n_idx)
    if not valid.any():
        raise InputError("track: filter-bank needs at least one epoch with a serving TOF (or TOA) "
                         "and a TDOA against that station")  # fmt: skip
    # carry the last valid pair through invalid epochs (dummy but feasible geometry)
    first = int(np.flatnonzero(valid)[0])
    s_f, n_f, z_f = s_idx.copy(), n_idx.copy(), z.copy()
    last = first
    for k in range(len(times)):
        if valid[k]:
            last = k
        else:
            s_f[k], n_f[k] = s_idx[last], n_idx[last]
            D = np.linalg.norm(st_xy[n_idx[last]] - st_xy[s_idx[last]])
            z_f[k] = (2.0 * D, 0.0)
    prev_s = np.r_[s_f[0], s_f[:-1]]
    prev_n = np.r_[n_f[0], n_f[:-1]]
    same = (np.minimum(s_f, n_f) == np.minimum(prev_s, prev_n)) & (
        np.maximum(s_f, n_f) == np.maximum(prev_s, prev_n)
    )
    changed = ~same
    swap = same & (s_f != prev_s)
    changed[0] = swap[0] = False
    serving = jnp.asarray(st_xy[s_f])
    neighbour = jnp.asarray(st_xy[n_f])
    R = fb.tof_tdoa_covariance(opts["sigma_dl"], opts["sigma_ul"])
    pm, pc, status = jax.jit(
        jax.vmap(lambda zz, s, n: fb.pseudo_measurements(zz, R, s, n, lam=opts["ut_lambda"]))
    )(jnp.asarray(z_f), serving, neighbour)
    groups = sorted(m.groupby("time_s"), key=lambda kv: kv[0])
    x0, P0 = _initial_state(groups, sid, st_xy, opts["p0_pos_std"], opts["p0_vel_std"])
    F, Q = _cv_matrices(times, opts["sigma_w"])
    log_pi = fb.transition_matrices(jnp.asarray(changed), opts["stay"])
    res = fb.filter_bank(
        jnp.asarray(x0), jnp.asarray(P0), LinearDynamics(jnp.asarray(F), jnp.asarray(Q)),
        position_selector(4), pm, pc, log_pi, jnp.asarray(swap), jnp.asarray(valid),
        num_branches=opts["num_branches"],
    )  # fmt: skip
    sel = fb.select_states(res, jnp.asarray(changed))
    w = np.exp(np.asarray(res.log_weights))
    return {
        "mean": np.asarray(res.mmse_mean),
        "cov": np.asarray(res.mmse_cov),
        "sel": np.asarray(sel.mean),
        "sel_mode": np.asarray(sel.modes),
        "weight_best": w.max(axis=1),
        "num_measurements": np.where(valid, 2, 0),
        "serving_idx": np.where(valid, s_idx, -1),
        "neighbour_idx": np.where(valid, n_idx, -1),
        "pair_changed": changed,
        "tof_from_toa": from_toa & valid,
        "status": np.where(valid, np.asarray(status), -1),
    }


def track(
    measurements: pd.DataFrame,
    stations: pd.DataFrame,
    *,
    method: str = "ekf",
    sigma_dl: float = 8.0,
    sigma_ul: float = 8.0,
    sigma_w: float = 1.0,
    p0_pos_std: float = 10.0,
    p0_vel_std: float = 1.0,
    gate_probability: float | None = 0.99,
    gate: str = "vector",
    gate_warmup: int = 10,
    gate_max_misses: int | None = 1,
    kinds: tuple[str, ...] | None = None,
    num_iter: int = 1,
    jitter: float = 1e-6,
    num_branches: int = 2,
    ut_lambda: float = 1.0,
    stay: float | None = None,
) -> pd.DataFrame:
    """Track every device of a field log; one row per (ue, epoch).

    Args:
        measurements: normalised measurements (:func:`toapos.io.read_measurements`).
        stations: normalised stations (:func:`toapos.io.read_stations`).
        method: ``"ekf"`` or ``"filter-bank"`` (module docstring).
        sigma_dl, sigma_ul: one-way downlink / uplink error std [m] (R of eqs. 5.3 / 2.3-2.5).
        sigma_w: CV process noise [m/s^2].
        p0_pos_std, p0_vel_std: initial standard deviations [m], [m/s].
        gate_probability: EKF chi-square gate probability (SPEC 4.7); None = no gating.
        gate: ``"vector"`` (reject the epoch) or ``"component"`` (reject single rows).
        gate_warmup: epochs without gating at the start [NIT]: the filter starts at a station
            with a tight P0, so gating from the first epoch would lock every measurement out.
        gate_max_misses: after this many consecutive fully rejected epochs the next epoch is
            accepted whole (track-loss guard [NIT]); None = never.
        kinds: EKF measurement kinds (default: tof + toa, or everything when no toa).
        num_iter: EKF linearisation passes (> 1: iterated EKF, SPEC 4.4).
        jitter: EKF diagonal regularisation of R [m^2].
        num_branches: filter-bank M.
        ut_lambda: UT λ.
        stay: filter-bank sticky transition probability (None = uniform) [A-12].

    Returns:
        DataFrame with ``ue, time_s, x_m, y_m, vx_mps, vy_mps, cov_xx, cov_xy, cov_yy,
        num_measurements`` (+ ``num_rejected`` for the EKF; ``x_sel_m, y_sel_m, mode_sel,
        weight_best, serving, neighbour, pair_changed, tof_from_toa, intersection_status`` for the
        filter bank) and, when the log has ground truth, ``true_x_m, true_y_m, error_m`` (+
        ``error_sel_m``).
    """
    if method not in TRACK_METHODS:
        raise InputError(f"track: method must be one of {', '.join(TRACK_METHODS)}, got {method!r}")
    for name, v in (("sigma_dl", sigma_dl), ("sigma_ul", sigma_ul), ("sigma_w", sigma_w),
                    ("p0_pos_std", p0_pos_std), ("p0_vel_std", p0_vel_std)):  # fmt: skip
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"track: {name} must be a positive number, got {v}")
    sid, st_xy = _station_table(stations)
    m = measurements.copy()
    if "ref_station" not in m:
        m["ref_station"] = ""
    for col in ("station", "ref_station", "ue"):
        if col in m:
            m[col] = m[col].fillna("").astype(str)
    if "ue" not in m:
        m["ue"] = "0"
    unknown = (set(m["station"]) | (set(m["ref_station"]) - {""})) - set(sid)
    if kinds is not None and not set(kinds) <= {"toa", "tof", "tdoa"}:
        raise InputError(f"track: kinds must be timing kinds (toa, tof, tdoa), got {kinds}")
    if unknown:
        raise InputError(f"track: unknown station id(s) {', '.join(sorted(unknown)[:5])}")
    opts = dict(sigma_dl=sigma_dl, sigma_ul=sigma_ul, sigma_w=sigma_w, p0_pos_std=p0_pos_std,
                p0_vel_std=p0_vel_std, gate_probability=gate_probability, kinds=kinds,
                gate=gate, gate_warmup=gate_warmup, gate_max_misses=gate_max_misses,
                num_iter=num_iter, jitter=jitter, num_branches=num_branches,
                ut_lambda=ut_lambda, stay=stay)  # fmt: skip
    names = list(sid)
    frames = []
    for ue, g in m.groupby("ue", sort=True):
        times = np.unique(g["time_s"].to_numpy(dtype=np.float64))
        if len(times) < 2:
            raise InputError(f"track: device {ue!r} has fewer than 2 epochs")
        out = (_track_ekf if method == "ekf" else _track_bank)(g, sid, st_xy, times, opts)
        mean, cov = out["mean"], out["cov"]
        df = pd.DataFrame(
            {
                "ue": ue,
                "time_s": times,
                "x_m": mean[:, 0],
                "y_m": mean[:, 1],
                "vx_mps": mean[:, 2],
                "vy_mps": mean[:, 3],
                "cov_xx": cov[:, 0, 0],
                "cov_xy": cov[:, 0, 1],
                "cov_yy": cov[:, 1, 1],
                "num_measurements": out["num_measurements"].astype(np.int64),
            }
        )
        if method == "ekf":
            df["num_rejected"] = out["num_rejected"].astype(np.int64)
        else:
            df["x_sel_m"] = out["sel"][:, 0]
            df["y_sel_m"] = out["sel"][:, 1]
            df["mode_sel"] = out["sel_mode"].astype(np.int64)
            df["weight_best"] = out["weight_best"]
            df["serving"] = [names[i] if i >= 0 else "" for i in out["serving_idx"]]
            df["neighbour"] = [names[i] if i >= 0 else "" for i in out["neighbour_idx"]]
            df["pair_changed"] = out["pair_changed"]
            df["tof_from_toa"] = out["tof_from_toa"]
            df["intersection_status"] = out["status"].astype(np.int64)
        truth = _truth(g, times)
        if truth is not None:
            df["true_x_m"], df["true_y_m"] = truth[:, 0], truth[:, 1]
            df["error_m"] = np.hypot(df["x_m"] - truth[:, 0], df["y_m"] - truth[:, 1])
            if method != "ekf":
                df["error_sel_m"] = np.hypot(df["x_sel_m"] - truth[:, 0],
                                             df["y_sel_m"] - truth[:, 1])  # fmt: skip
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def error_cdf_figure(tables: dict, *, title: str = "Horizontal error CDF"):
    """Error CDFs of track tables with their 95th percentiles (one curve per label and estimate).

    Args:
        tables: ``{label: track DataFrame}``; ``error_m`` is drawn, and ``error_sel_m`` too when
            present (filter-bank state selection).

    Returns:
        a matplotlib Figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, df in tables.items():
        for col, suffix in (("error_m", ""), ("error_sel_m", ", state selection")):
            if col not in df:
                continue
            e = np.sort(df[col].dropna().to_numpy())
            if e.size == 0:
                continue
            p95 = float(np.percentile(e, 95))
            (line,) = ax.plot(e, np.arange(1, e.size + 1) / e.size,
                              label=f"{label}{suffix}: 95 % = {p95:.1f} m")  # fmt: skip
            ax.axvline(p95, color=line.get_color(), ls=":", lw=1)
    ax.axhline(0.95, color="k", lw=0.7)
    ax.set_xscale("log")
    ax.set_xlabel("horizontal error [m]")
    ax.set_ylabel("CDF")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="lower right", fontsize=7.5, framealpha=0.9)
    ax.set_title(title)
    return fig
