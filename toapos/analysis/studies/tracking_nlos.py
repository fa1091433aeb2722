"""``toapos study tracking-nlos``: Gaussian vs NLOS-aware trackers on drives with persistent NLOS.

The thesis's Ch. 7.3 suggests tracking with the NLOS error densities on all stations; this study
does it, beside the two-station bank, on the drives of :mod:`toapos.models.nlos_drive` [T-3]:

1. **Error model.**  A training drive (its own seed) gives the per-measurement errors
   (:func:`toapos.io.errors_from_log`); EM fits a K-component mixture to the TOA errors of each
   role (serving / neighbour) -- what ``toapos fit --group-by role`` writes.
2. **All stations.**  ``runs`` drives (random route, every station within reach) tracked as one
   log of ``runs`` devices (one vectorised call): the Gaussian EKF (sigma = the LOS sd), the
   NLOS-aware EKF with the fitted model ([T-2]) and its RTS-smoothed version.  The bound is the
   posterior CRLB (Tichavsky recursion) with the fitted densities' Fisher information per row at
   the true position (rows independent).
3. **Two stations.**  ``runs`` drives along the station baselines (the two solutions' mirror
   line), the serving TOF and one neighbour's TDOA: the Gaussian filter bank, the NLOS-aware bank
   and its lineage-smoothed version ([T-4], [T-5], [T-6]); the bound is the posterior CRLB of the
   (TOF, TDOA) pair.

Results: error CDFs, RMSE over time against the bound, a map of the first run, and a table of
median / 95 % errors with the NLOS-aware / Gaussian ratios.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from toapos.io import FieldLog, log_from_frames
from toapos.models.nlos_drive import NlosDrive, NlosDriveConfig, simulate_nlos_drive

__all__ = ["TrackingNlosConfig", "TrackingNlosResult", "drive_log", "run", "write"]


def _rows(d: NlosDrive, ue: str, names, kind: str, kk, ii, ref, value) -> pd.DataFrame:
    return pd.DataFrame({
        "time_s": d.time_s[kk], "kind": kind, "station": names[ii], "ref_station": ref,
        "value": value, "ue": ue, "true_x_m": d.position[kk, 0], "true_y_m": d.position[kk, 1],
        "los": ~d.nlos[kk, ii]})


def drive_log(drives: list[NlosDrive] | NlosDrive, *, kinds=("tof", "toa", "tdoa")) -> FieldLog:
    """Field log of one or several drives (device ``ue`` = the drive's index).

    Per epoch: the TOF to the serving (nearest) station, the TOA to every heard station and the
    TDOA of every other heard station against the serving one, with ground truth and ``los``.
    """
    drives = [drives] if isinstance(drives, NlosDrive) else list(drives)
    st = drives[0].stations
    names = np.array([f"S{i}" for i in range(len(st))])
    frames = []
    for u, d in enumerate(drives):
        T = d.heard.shape[0]
        k, i = np.nonzero(d.heard)
        s = d.serving
        parts = []
        if "tof" in kinds:
            kk = np.arange(T)
            parts.append(_rows(d, str(u), names, "tof", kk, s, "",
                               2 * d.ranges[kk, s] + d.e_dl[kk, s] + d.e_ul[kk, s]))
        if "toa" in kinds:
            parts.append(_rows(d, str(u), names, "toa", k, i, "", d.ranges[k, i] + d.e_dl[k, i]))
        if "tdoa" in kinds:
            nb = i != s[k]
            kk, ii = k[nb], i[nb]
            ss = s[kk]
            parts.append(_rows(d, str(u), names, "tdoa", kk, ii, names[ss],
                               d.ranges[kk, ii] - d.ranges[kk, ss] + d.e_dl[kk, ii]
                               - d.e_dl[kk, ss]))
        frames.append(pd.concat(parts).sort_values(["time_s", "kind"], kind="stable"))
    stations = pd.DataFrame({"station": names, "x_m": st[:, 0], "y_m": st[:, 1]})
    return log_from_frames(pd.concat(frames, ignore_index=True), stations)


def _default_all() -> NlosDriveConfig:
    return NlosDriveConfig(route="random")


def _default_two() -> NlosDriveConfig:
    return NlosDriveConfig(route="baselines")


@dataclass(frozen=True)
class TrackingNlosConfig:
    """Settings of the study (every value is written to config.json; none from the thesis).

    Attributes:
        runs: drives per part (tracked as that many devices in one call).
        seed: seed of everything (training drive: ``seed``; test drive r: ``seed + 1 + r``).
        components: K of the fitted per-role mixtures.
        train_duration_s: length of the training drive [s].
        all_stations, two_stations: the drives of the two parts ([T-3]).
        nlos_stay: the NLOS-aware filters' stay probability, or ``"auto"`` ([T-2]).
        sigma_w: CV process noise of every filter [m/s^2].
    """

    runs: int = 10
    seed: int = 0
    components: int = 3
    train_duration_s: float = 3600.0
    all_stations: NlosDriveConfig = field(default_factory=_default_all)
    two_stations: NlosDriveConfig = field(default_factory=_default_two)
    nlos_stay: float | str = "auto"
    sigma_w: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class TrackingNlosResult(NamedTuple):
    """Everything :func:`write` needs (no I/O in :func:`run`).

    Attributes:
        config: the :class:`TrackingNlosConfig`.
        model: the fitted per-role error model (fit.json form).
        tracks: ``{part: {label: track table}}`` for ``all`` and ``two``.
        bounds: ``{part: (T,) RMS bound over the runs}``.
        logs: ``{part: FieldLog}`` of the test drives.
        summary: table rows (part, filter, median, p95, rmse, ratios).
        seconds: wall time of the study.
    """

    config: TrackingNlosConfig
    model: dict
    tracks: dict
    bounds: dict
    logs: dict
    summary: list
    seconds: float


def _fit_model(config: TrackingNlosConfig) -> dict:
    from toapos.inference.mixture_fit import fit_mixture
    from toapos.io import errors_from_log

    train = simulate_nlos_drive(dataclasses.replace(config.all_stations,
                                                    duration_s=config.train_duration_s),
                                config.seed)
    err = errors_from_log(drive_log(train))
    groups = {}
    for role in ("serving", "neighbour"):
        x = err.loc[(err["kind"] == "toa") & (err["role"] == role), "error_m"].to_numpy(float)
        f = fit_mixture(x, config.components, method="em", seed=config.seed)
        groups[role] = {"dim": 1, "weights": np.asarray(f.weights).tolist(),
                        "means": np.asarray(f.means).tolist(),
                        "covariances": np.asarray(f.covariances).tolist()}
    return {"groups": groups}


def _bound(log: FieldLog, model: dict, kinds, sigma_w: float, p0_pos_std: float) -> np.ndarray:
    """RMS over devices of the posterior CRLB with the model's per-row Fisher information."""
    import jax
    import jax.numpy as jnp

    from toapos.analysis.bounds import (
        fisher_information_rows,
        mixture_fisher_information,
        posterior_crlb,
    )
    from toapos.analysis.error_models import load_error_model, row_densities, row_noise
    from toapos.analysis.locate import DEFAULT_SIGMA, epochs_from_log
    from toapos.analysis.track import _cv_matrices

    ep = epochs_from_log(log, kinds=list(kinds))
    table, idx = row_densities(ep, load_error_model(model), DEFAULT_SIGMA)
    # the location information once per distinct density, then per row by index
    per_density = jax.vmap(mixture_fisher_information)(
        row_noise(table, np.arange(len(table.weights))).params)
    info = np.asarray(jax.vmap(fisher_information_rows)(
        jnp.asarray(ep.truth), ep.spec, per_density[jnp.asarray(idx)]))
    out = []
    for ue in np.unique(ep.ue):
        sel = ep.ue == ue
        F, Q = _cv_matrices(ep.time_s[sel][None], sigma_w)
        P0 = np.diag([p0_pos_std**2] * 2 + [1.0, 1.0])
        out.append(np.asarray(posterior_crlb(jnp.asarray(info[sel]), jnp.asarray(F[0]),
                                             jnp.asarray(Q[0]), jnp.asarray(P0))))
    T = min(len(b) for b in out)
    return np.sqrt(np.mean(np.stack([b[:T] for b in out]) ** 2, axis=0))


def _stats(part: str, label: str, df: pd.DataFrame, col: str) -> dict:
    e = df[col].dropna().to_numpy(float)
    return {"part": part, "filter": label, "median_m": float(np.median(e)),
            "p95_m": float(np.percentile(e, 95)), "rmse_m": float(np.sqrt(np.mean(e**2))),
            "share_beyond_60m": float(np.mean(e > 60.0))}


def run(config: TrackingNlosConfig, *, quiet: bool = True) -> TrackingNlosResult:
    """Run the study (module docstring); returns tables and numbers, writes nothing."""
    from toapos._progress import progress
    from toapos.analysis.track import track

    t0 = time.perf_counter()
    steps = progress(range(5), total=5, desc="tracking-nlos", quiet=quiet)
    it = iter(steps)
    next(it, None)
    model = _fit_model(config)
    sd = config.all_stations.sigma_los_m
    sig = {"toa": sd, "tof": float(np.sqrt(2.0) * sd)}
    logs, tracks, bounds = {}, {}, {}
    for part, drive_cfg in (("all", config.all_stations), ("two", config.two_stations)):
        drives = [simulate_nlos_drive(drive_cfg, config.seed + 1 + r) for r in range(config.runs)]
        logs[part] = drive_log(drives)
    next(it, None)
    kw = dict(sigma_w=config.sigma_w)
    tracks["all"] = {
        "Gaussian EKF": track(logs["all"], sigma=sig, **kw),
        "NLOS-aware EKF": track(logs["all"], error_model=model, nlos_stay=config.nlos_stay,
                                smooth=True, **kw),
    }
    next(it, None)
    tracks["two"] = {
        "Gaussian bank": track(logs["two"], method="filter-bank", sigma=sig, **kw),
        "NLOS-aware bank": track(logs["two"], method="filter-bank", error_model=model,
                                 nlos_stay=config.nlos_stay, smooth=True, **kw),
    }
    next(it, None)
    bounds["all"] = _bound(logs["all"], model, ("tof", "toa"), config.sigma_w, 10.0)
    bounds["two"] = _bound(_pair_log(logs["two"], tracks["two"]["NLOS-aware bank"]), model,
                           ("tof", "tdoa"), config.sigma_w, 10.0)
    next(it, None)
    rows = []
    for part, cols in (("all", ("error_m",)), ("two", ("error_m", "error_sel_m"))):
        for label, df in tracks[part].items():
            for col in cols:
                suffix = {"error_m": "", "error_sel_m": ", state selection"}[col]
                rows.append(_stats(part, label + suffix, df, col))
            if "error_smooth_m" in df:
                rows.append(_stats(part, label + ", smoothed", df, "error_smooth_m"))
    base = {"all": "Gaussian EKF", "two": "Gaussian bank, state selection"}
    for r in rows:
        ref = next(x for x in rows if x["part"] == r["part"] and x["filter"] == base[r["part"]])
        r["median_ratio"] = r["median_m"] / ref["median_m"]
        r["p95_ratio"] = r["p95_m"] / ref["p95_m"]
    return TrackingNlosResult(config, model, tracks, bounds, logs, rows,
                              time.perf_counter() - t0)


def _pair_log(log: FieldLog, bank: pd.DataFrame) -> FieldLog:
    """The TOF and the TDOA of the pair the bank used at each epoch (for the two-station bound)."""
    m = log.measurements
    pairs = bank[["ue", "time_s", "serving", "neighbour"]]
    j = m.merge(pairs, on=["ue", "time_s"])
    tof = (j["kind"] == "tof") & (j["station"] == j["serving"])
    tdoa = (j["kind"] == "tdoa") & (j["station"] == j["neighbour"]) & (
        j["ref_station"] == j["serving"])
    keep = tof | tdoa
    cols = [c for c in m.columns if c != "row"]
    return log_from_frames(j.loc[keep, cols], log.stations)


def write(result: TrackingNlosResult, out_dir: str | Path) -> Path:
    """Write report.md, figures, config.json, summary.csv and the track tables."""
    from toapos.analysis.plots import plot_rmse_over_time, plot_track_cdfs, plot_track_map
    from toapos.analysis.report import Report
    from toapos.io import write_json, write_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = result.config
    write_json(out / "config.json", {"study": "tracking-nlos", **cfg.to_dict(),
                                     "error_model": result.model})
    summary = pd.DataFrame(result.summary)
    write_table(out / "summary.csv", summary)
    for part, per in result.tracks.items():
        for label, df in per.items():
            write_table(out / f"{part}_{label.replace(' ', '_').replace('-', '_').lower()}.csv",
                        df)
    rep = Report(out, "Gaussian vs NLOS-aware tracking on drives with persistent NLOS")
    ac = cfg.all_stations
    rep.text(
        f"{cfg.runs} drives per part, {ac.duration_s:g} s each at {ac.speed_mps:g} m/s, reports "
        f"every {ac.period_s:g} s, a {1 + 3 * ac.num_rings * (ac.num_rings + 1)}-site "
        f"hexagonal network (ISD {ac.isd_m:g} m). Every link's state is a two-state Markov chain "
        f"(P(LOS->NLOS) = {ac.p_enter:g}, P(NLOS->LOS) = {ac.p_exit:g} per epoch, [T-3]); LOS "
        f"errors N(0, {ac.sigma_los_m:g}^2) m, NLOS {ac.nlos_shift_m:g} m + Exp(mean "
        f"{ac.nlos_scale_m:g} m) + the LOS noise. The error model (K = {cfg.components} per "
        f"role, EM) is fitted on an independent {cfg.train_duration_s:g}-s drive, as "
        "`toapos fit --group-by role` would. The Gaussian filters assume the LOS sd; the "
        f"NLOS-aware ones use the model with stay = {cfg.nlos_stay} ([T-2]; under 'auto' the "
        "bank draws the components afresh each epoch, [T-6]). The study took "
        f"{result.seconds:.1f} s.")
    rep.heading("Results")
    rep.table(summary, floatfmt=".3g")
    a = {r["filter"]: r for r in result.summary if r["part"] == "all"}
    g, nl = a["Gaussian EKF"], a["NLOS-aware EKF"]
    rep.text(
        f"All stations: the NLOS-aware EKF's median error is {nl['median_ratio']:.2f}x and its "
        f"95 % error {nl['p95_ratio']:.2f}x the Gaussian EKF's ({nl['median_m']:.1f} / "
        f"{nl['p95_m']:.1f} m against {g['median_m']:.1f} / {g['p95_m']:.1f} m); smoothing "
        f"takes it to {a['NLOS-aware EKF, smoothed']['p95_m']:.1f} m (95 %). These ratios are "
        "driven by the persistence of NLOS ([T-3]) and by the stay probability ([T-2]).")
    b = {r["filter"]: r for r in result.summary if r["part"] == "two"}
    rep.text(
        "Two stations (drives along the baselines, the hard case for the mirror ambiguity): "
        + "; ".join(f"{k}: median {v['median_m']:.1f} m, {100 * v['share_beyond_60m']:.0f} % "
                    "of epochs beyond 60 m" for k, v in b.items())
        + ". The bank's neighbour choice and per-solution pruning are [T-5], its pair density "
        "[T-4], whose component combinations are merged per branch [T-6].")
    rep.figure(plot_track_cdfs({k: v for k, v in result.tracks["all"].items()},
                               title="All stations: horizontal error CDF"),
               "cdf_all", "Error CDFs, all stations (95th percentiles dotted)")
    rep.figure(plot_track_cdfs({k: v for k, v in result.tracks["two"].items()},
                               title="Two stations: horizontal error CDF"),
               "cdf_two", "Error CDFs, two-station filter bank")
    rep.text(
        "The bound below is the filtering posterior CRLB (Tichavsky recursion over the CV "
        "model) with every row's Fisher information under the fitted mixture, i.e. for "
        "errors independent over time. It does not know that NLOS persists, so the smoothed "
        "tracks (which also use later epochs) and at times the filters go below it; with few "
        "runs the RMSE over the runs is itself noisy.")
    rep.figure(plot_rmse_over_time(result.tracks["all"], result.bounds["all"],
                                   title="All stations: RMSE over the runs vs the bound"),
               "rmse_all", "RMSE over time (over the runs) against the posterior CRLB")
    rep.figure(plot_rmse_over_time(result.tracks["two"], result.bounds["two"],
                                   title="Two stations: RMSE over the runs vs the bound"),
               "rmse_two", "RMSE over time against the posterior CRLB of the (TOF, TDOA) pair")
    st = result.logs["all"].stations
    rep.figure(plot_track_map(result.tracks["all"], st, ue="0",
                              title="All stations, run 0"), "map_all", "Run 0: truth and "
               "estimates (all stations)")
    rep.figure(plot_track_map(result.tracks["two"], st, ue="0",
                              title="Two stations, run 0"), "map_two", "Run 0: truth and "
               "estimates (two-station bank)")
    return rep.write()
