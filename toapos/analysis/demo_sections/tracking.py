"""Demo section 4: tracking the campaign — Gaussian and NLOS-aware filters.

On the demo campaign (``ctx.log``): the EKF (Algorithm 2, CV model, chi-square gating) on the TOF
and every station's TOA, against the thesis's two-station fusion (serving TOF + one neighbour's
TDOA, UT pseudo-measurements, Kalman filter bank with M = 2 and state selection at handovers,
Ch. 5), each with Gaussian errors (σ_dl = σ_ul = 8 m, the Ch. 5 setting) and NLOS-aware with the
mixtures section's error model (``ctx.shared["error_model"]``; per-link sticky modes, eq. 3.23),
with the RTS-smoothed tracks, at the campaign's 1 s report period and at the thesis's T = 5 s
(every fifth epoch).  Error CDFs and 95 % errors; the thesis reports better than 40 m 95 % of
the time on its field data (Kista, filter bank, T = 5 s).
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from toapos.analysis.report import Report

__all__ = ["add_section", "decimate"]


def decimate(measurements: pd.DataFrame, every: int) -> pd.DataFrame:
    """Keep every ``every``-th epoch (per device) of a measurements table."""
    keep = []
    for _, g in measurements.groupby("ue", sort=False):
        times = np.unique(g["time_s"].to_numpy(float))
        keep.append(g[g["time_s"].isin(times[::every])])
    return pd.concat(keep)


def _stats(label, period, df, col):
    e = df[col].dropna().to_numpy(float)
    return {
        "method": label,
        "T_s": period,
        "epochs": int(len(df)),
        "rmse_m": float(np.sqrt(np.mean(e**2))),
        "median_m": float(np.median(e)),
        "p95_m": float(np.percentile(e, 95)),
        "share_below_40m": float(np.mean(e < 40.0)),
    }


def add_section(report: Report, ctx) -> None:
    """Add the tracking section to the demo report (see the module docstring)."""
    from toapos.analysis.plots import plot_track_cdfs, plot_track_panels
    from toapos.analysis.track import track

    report.heading("Tracking: Gaussian and NLOS-aware filters, all stations and two stations")
    meas, stations = ctx.log.measurements, ctx.log.stations
    times = np.unique(meas["time_s"].to_numpy(float))
    period = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
    every = max(1, int(round(5.0 / period)))
    model = ctx.shared.get("error_model")
    runs = {}
    t0 = time.perf_counter()
    for per, data in ((period, meas), (period * every, decimate(meas, every))):
        runs[("EKF, Gaussian", per)] = track(data, stations, method="ekf")
        runs[("bank, Gaussian", per)] = track(data, stations, method="filter-bank")
        if model is not None:
            runs[("EKF, NLOS-aware", per)] = track(data, stations, method="ekf",
                                                   error_model=model, smooth=True)
            runs[("bank, NLOS-aware", per)] = track(data, stations, method="filter-bank",
                                                    error_model=model, smooth=True)
    seconds = time.perf_counter() - t0
    report.text(
        f"{len(times)} epochs of {len(stations)} stations. The EKF uses the serving TOF and "
        "every station's TOA each epoch (constant-velocity model, σ_w = 1 m/s², chi-square "
        "gate, Algorithm 2); the filter bank only the serving TOF and one neighbour's TDOA "
        "(thesis Ch. 5: UT pseudo-measurements of both intersection solutions, M = 2 branches, "
        "state selection at BS-pair changes; the neighbour that separates the two solutions "
        "best, [T-5]). Both start from the data: the EKF at the first snapshot fix, the bank "
        "at both intersection solutions [T-1]. The Gaussian filters assume σ_dl = σ_ul = 8 m; "
        "the NLOS-aware ones use the error model of the mixtures section (one mixture per "
        "role, fitted on this campaign's errors, so in-sample): in the EKF every link's "
        "component is a sticky Markov mode (eq. 3.23, stay probability chosen by predictive "
        "likelihood, [T-2]); the bank's pair density comes from the same model [T-4], its "
        "component combinations merged by moments in every branch [T-6]; their RTS "
        f"smoothed tracks are shown too. Each filter also runs at T = {period * every:g} s "
        f"(every {every}th epoch), the thesis's field-data period. The runs took "
        f"{seconds:.1f} s."
    )
    if model is None:
        report.text("The mixtures section did not run, so only the Gaussian filters are shown.")
    if not all("error_m" in df for df in runs.values()):
        report.text("The log has no ground truth, so no errors can be shown.")
        return
    rows, curves = [], {}
    for (label, per), df in runs.items():
        col = "error_sel_m" if "bank" in label else "error_m"
        name = label + (" (state selection)" if "bank" in label else "")
        rows.append(_stats(name, per, df, col))
        curves[f"{name}, T = {per:g} s"] = df[[col]].rename(columns={col: "error_m"})
        if "error_smooth_m" in df:
            rows.append(_stats(label + ", smoothed", per, df, "error_smooth_m"))
            curves[f"{label}, smoothed, T = {per:g} s"] = df[["error_smooth_m"]].rename(
                columns={"error_smooth_m": "error_m"})
    report.table(pd.DataFrame(rows), floatfmt=".3g")
    coarse = period * every
    bank = [r for r in rows if r["T_s"] == coarse and r["method"].startswith("bank")]
    verdicts = ", ".join(f"{r['method']} {r['p95_m']:.1f} m" for r in bank)
    report.text(
        f"95 % errors of the two-station bank at T = {coarse:g} s: {verdicts} (the thesis "
        "reports better than 40 m on its Kista data with this bank)."
    )
    for per in sorted({p for _, p in runs}):
        ekf = {r["method"]: r for r in rows if r["T_s"] == per and r["method"].startswith("EKF")}
        if "EKF, NLOS-aware" in ekf:
            ratio = ekf["EKF, NLOS-aware"]["p95_m"] / ekf["EKF, Gaussian"]["p95_m"]
            report.text(f"T = {per:g} s: the NLOS-aware EKF's 95 % error is {ratio:.2f}x the "
                        "Gaussian EKF's.")
    alt = runs.get(("bank, NLOS-aware", period), runs[("bank, Gaussian", period)])
    if "weight_alt" in alt:
        share = float(np.mean(alt["weight_alt"].to_numpy(float) > 0.2))
        report.text(
            f"The bank also reports the other intersection solution (`x_alt_m`, `y_alt_m`, "
            f"`weight_alt`): at T = {period:g} s it keeps more than 20 % of the weight in "
            f"{100 * share:.0f} % of the epochs, the epochs whose fix is ambiguous."
        )
    fig = plot_track_cdfs(
        {k: v for k, v in curves.items() if k.endswith(f"T = {coarse:g} s")},
        title=f"Tracking error CDF on the demo campaign (T = {coarse:g} s)",
    )
    report.figure(fig, "tracking_cdf", "Tracking error CDFs with 95th percentiles (dotted)")

    # map: GPS track with the estimates (cf. Fig. 5.12)
    kind = "NLOS-aware" if model is not None else "Gaussian"
    fig = plot_track_panels({f"EKF, {kind}": runs[(f"EKF, {kind}", period)],
                             f"bank, {kind}": runs[(f"bank, {kind}", period)]},
                            stations, period_s=period)
    report.figure(fig, "tracking_map", "Estimated tracks over the true drive (cf. Fig. 5.12)")
    ctx.shared["tracking"] = {"rows": rows}
