"""Demo section 3: snapshot positioning of the campaign, Gaussian NLS against robust ML.

Every epoch of the campaign (TOA to every station, TOF to the serving one) is positioned twice
with :func:`toapos.locate`: Gauss-Newton on the Gaussian NLS cost (3.6, per-kind default sigmas)
and maximum likelihood (3.2a) under the NLOS mixture fitted to this campaign's own TOA errors by
the mixtures section (``ctx.shared["error_model"]``, grouped by role; if that section did not run,
an EM fit with three components per role is made here).  The section shows the error CDFs in one
figure, the 67/90/95 % errors side by side, and a CRLB map of the network.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pandas as pd

from toapos.analysis.report import Report

__all__ = ["add_section", "fallback_error_model"]

#: Components per role of the fallback fit (used only without the mixtures section) [N-34].
FALLBACK_COMPONENTS = 3


def fallback_error_model(errors: pd.DataFrame, *, seed: int = 0) -> dict:
    """EM mixture of the one-way TOA errors per role, in the grouped fit.json layout."""
    from toapos.inference.mixture_fit import fit_mixture

    groups = {}
    for role in ("serving", "neighbour"):
        x = errors.loc[(errors["kind"] == "toa") & (errors["role"] == role), "error_m"]
        x = x.to_numpy(dtype=float)
        if x.size < 10 * FALLBACK_COMPONENTS:
            continue
        fit = fit_mixture(x, FALLBACK_COMPONENTS, method="em", seed=seed)
        groups[role] = {"dim": 1, "weights": np.asarray(fit.weights).tolist(),
                        "means": np.asarray(fit.means).tolist(),
                        "covariances": np.asarray(fit.covariances).tolist(),
                        "method": "em", "kind": "toa", "role": role}
    return {"groups": groups}


def _summary_row(label: str, table: pd.DataFrame) -> dict:
    from toapos.analysis.metrics import error_summary

    ok = table["converged"].to_numpy(bool)
    s = error_summary(table.loc[ok, "error_m"])
    return {"estimator": label, "positioned": f"{int(ok.sum())}/{len(table)}",
            "RMSE [m]": s["rmse_m"], "median [m]": s["median_m"], "67 % [m]": s["p67_m"],
            "90 % [m]": s["p90_m"], "95 % [m]": s["p95_m"]}


def add_section(report: Report, ctx) -> None:
    """Add the positioning section: GN vs robust ML on the campaign, CDFs, percentiles, CRLB map."""
    from toapos.analysis.locate import DEFAULT_SIGMA, locate
    from toapos.analysis.plots import error_cdf_figure, plot_crlb_map, plot_percentile_bars

    t0 = time.perf_counter()

    def say(msg):
        if not ctx.quiet:
            print(msg, file=sys.stderr)

    report.heading("Positioning: Gaussian NLS against robust ML")
    model = ctx.shared.get("error_model")
    source = "the QB fits of the mixtures section"
    if not model or not model.get("groups"):
        say("positioning: no error model from the mixtures section; fitting EM per role")
        model = fallback_error_model(ctx.errors, seed=ctx.seed)
        source = f"EM fits with {FALLBACK_COMPONENTS} components per role made here"
    groups = model.get("groups", {})
    report.text(
        "Every epoch (one report per second) is positioned from its TOA to every station and its "
        "TOF (round trip) to the serving station; the TDOAs are left out because in this "
        "campaign they are exact differences of the TOAs. **Gaussian NLS**: Gauss-Newton (3.6) "
        f"with sigma_toa = {DEFAULT_SIGMA['toa']:g} m, sigma_tof = {DEFAULT_SIGMA['tof']:g} m "
        "(defaults, not from the thesis), started from linear WLS (2.10). **Robust ML** (3.2a): "
        f"the likelihood of the NLOS mixtures fitted to the campaign's TOA errors ({source}; "
        f"groups: {', '.join(groups) or 'none'}): the serving-role density for the serving "
        "TOA, the neighbour-role density for the others, and for the TOF the exact density of "
        "a round trip e_dl + e_ul with both links drawn from the serving density; Newton steps "
        "with step halving, multi-started from a 31 x 31 grid search of the likelihood and the "
        "GN estimate, best optimum kept."
    )
    if not groups:
        report.text("No TOA errors to fit an error model: section skipped.")
        return
    say("positioning: Gauss-Newton")
    gn = locate(ctx.log, estimator="gn")
    say("positioning: robust ML")
    ml = locate(ctx.log, estimator="ml", error_model=model)
    ctx.shared["positions"] = {"gn": gn, "ml": ml}
    rows = [_summary_row("Gaussian NLS (gn)", gn), _summary_row("robust ML (mixture)", ml)]
    report.table(rows, floatfmt=".1f")
    r95 = rows[1]["95 % [m]"] / rows[0]["95 % [m]"]
    rr = rows[1]["RMSE [m]"] / rows[0]["RMSE [m]"]
    report.text(
        f"Robust ML against Gaussian NLS: RMSE ratio {rr:.2f}, 95 % error ratio {r95:.2f} "
        "(pooled per-epoch horizontal errors of the positioned epochs [A-10])."
    )
    errors = {
        "Gaussian NLS (gn)": gn.loc[gn["converged"], "error_m"].to_numpy(),
        "robust ML (mixture)": ml.loc[ml["converged"], "error_m"].to_numpy(),
    }
    report.figure(error_cdf_figure(errors, title="Campaign: horizontal position error CDF"),
                  "positioning_error_cdf",
                  "Empirical CDFs of the horizontal position error, both estimators.")
    report.figure(plot_percentile_bars(rows, ["67 % [m]", "90 % [m]", "95 % [m]"]),
                  "positioning_percentiles",
                  "67/90/95 % horizontal errors side by side.")
    st_xy = ctx.log.stations[["x_m", "y_m"]].to_numpy(dtype=float)
    truth = gn[["true_x_m", "true_y_m"]].to_numpy(dtype=float)
    lo, hi = np.nanmin(np.r_[st_xy, truth], axis=0), np.nanmax(np.r_[st_xy, truth], axis=0)
    pad = 0.1 * float(np.max(hi - lo)) + 50.0
    fig = plot_crlb_map(st_xy, ("toa",), sigma={"toa": 5.0}, resolution=90,
                        extent=(lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad),
                        title="CRLB of TOA positioning, sigma = 5 m (LOS)")
    fig.axes[0].plot(truth[:, 0], truth[:, 1], color="w", lw=0.6, alpha=0.7, label="drive")
    fig.axes[0].legend(loc="upper right", fontsize=8)
    report.figure(fig, "positioning_crlb_map",
                  "sqrt(tr CRLB) of TOA positioning with i.i.d. 5 m LOS errors over the campaign "
                  "area (Fig. 5.6 style), with the drive.")
    report.text(f"Section time: {time.perf_counter() - t0:.1f} s.")
