"""Demo section 4: tracking the campaign — EKF with every station vs the two-station filter bank.

On the demo campaign (``ctx.log``): the EKF (Algorithm 2, CV model, chi-square gating) on the TOF
and every station's TOA, against the thesis's two-station fusion (serving TOF + strongest
neighbour's TDOA, UT pseudo-measurements, Kalman filter bank with M = 2 and state selection at
handovers, Ch. 5), at the campaign's 1 s report period and at the thesis's T = 5 s (every fifth
epoch).  Error CDFs and 95 % errors; the thesis reports better than 40 m 95 % of the time on its
field data (Kista, filter bank, T = 5 s).  Noise levels: σ_dl = σ_ul = 8 m and σ_w = 1 m/s²
for every filter (the Ch. 5 settings, no tuning to the campaign).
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from toapos.analysis.plots import plot_track_cdfs
    from toapos.analysis.track import track

    report.heading("Tracking: EKF on every station vs the two-station filter bank")
    meas, stations = ctx.log.measurements, ctx.log.stations
    times = np.unique(meas["time_s"].to_numpy(float))
    period = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
    every = max(1, int(round(5.0 / period)))
    runs = {}
    t0 = time.perf_counter()
    coarse = decimate(meas, every)
    for label, method in (("EKF, all stations", "ekf"), ("filter bank, 2 stations", "filter-bank")):
        runs[(label, period)] = track(meas, stations, method=method)
        runs[(label, period * every)] = track(coarse, stations, method=method)
    sticky = track(coarse, stations, method="filter-bank", stay=0.9)
    seconds = time.perf_counter() - t0
    has_truth = all("error_m" in df for df in runs.values())
    n_st = len(stations)
    report.text(
        f"{len(times)} epochs of {n_st} stations. The EKF uses the TOF to the serving station "
        "and the TOA to every station each epoch (constant-velocity model, σ_w = 1 m/s², "
        "chi-square gate at 0.99 after a 10-epoch warm-up, an epoch after a fully rejected "
        "one is accepted whole); the filter bank uses only the serving TOF and the TDOA of "
        "the neighbour with the highest SNR (thesis Ch. 5: UT pseudo-measurements of both "
        "intersection modes, M = 2 branches, state selection at BS-pair changes). Both start "
        "at the first serving station with P0 = diag(10², 10², 1, 1) and assume σ_dl = σ_ul = "
        f"8 m (Gaussian, no NLOS model). Each filter also runs at T = {period * every:g} s "
        f"(every {every}th epoch), the thesis's field-data period; at that period the bank also "
        "runs with a sticky mode-transition matrix (Π stay = 0.9 while the BS pair is "
        f"unchanged, [A-12]). The five runs took {seconds:.1f} s."
    )
    if not has_truth:
        report.text("The log has no ground truth, so no errors can be shown.")
        return
    rows = []
    for (label, per), df in runs.items():
        rows.append(_stats(label + " (MMSE)" if "bank" in label else label, per, df, "error_m"))
        if "error_sel_m" in df:
            rows.append(_stats(label + " (state selection)", per, df, "error_sel_m"))
    rows.append(_stats("filter bank, sticky Π 0.9 (state selection)", period * every, sticky,
                       "error_sel_m"))  # fmt: skip
    report.table(pd.DataFrame(rows), floatfmt=".3g")
    bank5 = [r for r in rows if "state selection" in r["method"] and r["T_s"] == period * every]
    if bank5:
        r = bank5[0]
        verdict = "better" if r["p95_m"] < 40.0 else "worse"
        report.text(
            f"Filter bank at T = {r['T_s']:g} s with state selection: 95 % error "
            f"{r['p95_m']:.1f} m ({verdict} than the thesis's 40 m on its Kista data; "
            f"{100 * r['share_below_40m']:.0f} % of epochs within 40 m). The campaign's NLOS "
            "links are not modelled by these Gaussian filters; the bank uses two links only."
        )
    fig = plot_track_cdfs(
        {f"{label}, T = {per:g} s": df for (label, per), df in runs.items()},
        title="Tracking error CDF on the demo campaign",
    )
    report.figure(fig, "tracking_cdf", "Tracking error CDFs with 95th percentiles (dotted)")

    # map: GPS track with the estimates (cf. Fig. 5.12)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5), sharex=True, sharey=True)
    xy = stations[["x_m", "y_m"]].to_numpy(float)
    for ax, (label, col) in zip(axes, (("EKF, all stations", ("x_m", "y_m")),
                                       ("filter bank, 2 stations", ("x_sel_m", "y_sel_m"))),
                                strict=True):  # fmt: skip
        df = runs[(label, period)]
        ax.plot(df["true_x_m"], df["true_y_m"], "-", color="tab:green", lw=2.5, label="truth")
        ax.plot(df[col[0]], df[col[1]], ".", color="black", ms=2, label="estimate (T = 1 s)")
        ax.plot(xy[:, 0], xy[:, 1], "^", color="tab:red", ms=9, label="stations")
        for name, (x, y) in zip(stations["station"], xy, strict=True):
            ax.annotate(str(name), (x, y), textcoords="offset points", xytext=(5, 5))
        ax.set_title(label + (" (state selection)" if "bank" in label else ""))
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y [m]")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, bbox_to_anchor=(0.5, -0.02))
    report.figure(fig, "tracking_map", "Estimated tracks over the true drive (cf. Fig. 5.12)")
    ctx.shared["tracking"] = {"rows": rows}
