"""Demo section 1: the campaign and its measurement errors.

Per-role (serving / neighbour) and per-kind error statistics as the thesis prepares its Chapter 6
data (measured minus geometric value, thesis Sec. 6.2.2), density histograms with 1 m bins
(Fig. 6.6) split by the latent component, and a map of the drive with the blocked (NLOS) zones and
the NLOS links per station (cf. Fig. 5.11).

The latent component labels (los / multipath / nlos) are not in the field log, which keeps only
the ``los`` flag; the section recovers them by re-simulating the campaign from its meta.json (the
generator is deterministic) and uses them only after checking that the re-simulation reproduces
the log's values.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from toapos.analysis.report import Report

__all__ = ["add_section", "error_statistics", "generator_check"]


def error_statistics(errors: pd.DataFrame, labels: pd.Series | None = None) -> pd.DataFrame:
    """Per ``role`` and ``kind``: count, mean, sd, median, p90 of ``error_m`` and NLOS shares.

    Args:
        errors: :func:`toapos.io.errors_from_log` output.
        labels: optional latent component per row (``los | multipath | nlos``), aligned.

    Returns:
        one row per (role, kind), serving first: ``role, kind, count, mean_m, sd_m, median_m,
        p90_m, non_los_share`` (share of rows with ``los`` False; NaN without a ``los`` column)
        and, with ``labels``, ``multipath_share`` and ``nlos_share``.  ``sd_m`` uses ddof=1.
    """
    e = errors.reset_index(drop=True)
    e = e[e["kind"] != "aoa"]
    rows = []
    for (role, kind), g in sorted(e.groupby(["role", "kind"]),
                                  key=lambda kv: (kv[0][0] != "serving", kv[0][1])):
        x = g["error_m"].to_numpy(float)
        row = {"role": role, "kind": kind, "count": len(x), "mean_m": x.mean(),
               "sd_m": x.std(ddof=1) if len(x) > 1 else float("nan"),
               "median_m": float(np.median(x)), "p90_m": float(np.quantile(x, 0.9))}
        if "los" in g.columns and not g["los"].isna().all():
            row["non_los_share"] = float(1.0 - g["los"].astype(float).mean())
        else:
            row["non_los_share"] = float("nan")
        if labels is not None:
            lab = np.asarray(labels, dtype=object)[g.index.to_numpy()]
            row["multipath_share"] = float(np.mean(lab == "multipath"))
            row["nlos_share"] = float(np.mean(lab == "nlos"))
        rows.append(row)
    return pd.DataFrame(rows)


def generator_check(campaign) -> pd.DataFrame:
    """Configured against observed moments of every component and direction of a campaign.

    Returns:
        rows ``direction, component, links, mean_m (config), mean_obs_m, sd_m (config),
        sd_obs_m``.
    """
    from toapos.models.campaign import LABELS

    rows = []
    for direction, attr in (("downlink", "error_dl"), ("uplink", "error_ul")):
        moments = getattr(campaign.config, direction).moments()
        err = getattr(campaign, attr)
        for code, name in enumerate(LABELS):
            x = err[campaign.link_label == code]
            mean, var = moments[name]
            rows.append({"direction": direction, "component": name, "links": int(x.size),
                         "mean_m": mean, "mean_obs_m": float(x.mean()) if x.size else np.nan,
                         "sd_m": float(np.sqrt(var)),
                         "sd_obs_m": float(x.std(ddof=1)) if x.size > 1 else np.nan})
    return pd.DataFrame(rows)


def _campaign_and_labels(ctx, errors: pd.DataFrame):
    """Re-simulate the campaign of ``ctx.meta``; labels aligned with ``errors``, or (None, None)."""
    from toapos.analysis.campaign import campaign_from_meta, campaign_labels

    meta = ctx.meta or {}
    if "config" not in meta or "seed" not in meta:
        return None, None
    try:
        campaign = campaign_from_meta(meta)
    except (TypeError, ValueError, KeyError):
        return None, None
    m = campaign.measurements
    meas = ctx.log.measurements
    if len(meas) != len(m.value_m) or not np.allclose(
            meas["value"].to_numpy(float), m.value_m, atol=1e-5, rtol=0):
        return None, None
    labels = campaign_labels(campaign)["label"].to_numpy(dtype=object)
    # errors_from_log keeps file order; source_row k + 2 is measurement k
    idx = errors["source_row"].to_numpy(int) - 2
    return campaign, pd.Series(labels[idx], index=errors.index)


def add_section(report: Report, ctx) -> None:
    """Add the errors section: campaign summary, generator, statistics, histograms, drive map."""
    from toapos.analysis.plots import plot_drive_map, plot_error_histograms

    errors = ctx.errors
    meta = ctx.meta or {}
    campaign, labels = _campaign_and_labels(ctx, errors)
    summary = meta.get("summary", {})
    cfg = meta.get("config", {})

    report.heading("Measurement errors")
    stations = ctx.log.stations
    if summary:
        nan = float("nan")
        isd = ", ".join(f"{d:.0f}" for d in summary.get("inter_site_distances_m", []))
        minutes = cfg.get("duration_s", nan) / 60
        km = summary.get("distance_driven_m", nan) / 1000
        mean_kmh = summary.get("mean_speed_kmh", nan)
        max_kmh = summary.get("max_speed_kmh", nan)
        stopped = 100 * summary.get("stopped_share", nan)
        report.text(
            f"The campaign: {summary.get('num_stations', len(stations))} sites (inter-site "
            f"distances {isd} m), a drive of {minutes:.0f} minutes and {km:.1f} km on a street "
            f"grid at {mean_kmh:.0f} km/h on average (max {max_kmh:.0f} km/h, stopped "
            f"{stopped:.0f}% of the time), one report per second: TOF (round trip) to the "
            "serving = nearest station, TOA to every station, TDOA of each neighbour against "
            "the serving station (as in the thesis's Kista campaign, Sec. 5.2; every parameter is "
            "a documented choice, not from the thesis [N-31])."
        )
    if cfg:
        dl, ul = cfg["downlink"], cfg["uplink"]
        report.text(
            "Error generator, per link and epoch (thesis Sec. 1.2; [N-32]): a latent state los / "
            "multipath / nlos shared by the downlink and uplink of the link; P(nlos) = max of "
            f"{cfg['nlos_probability_near']:.2f} + ({cfg['nlos_probability_far']:.2f} - "
            f"{cfg['nlos_probability_near']:.2f}) min(r / {cfg['nlos_far_distance_m']:.0f} m, 1) "
            "and the probability of every blocked zone that contains the device; "
            f"P(multipath | not nlos) = {cfg['multipath_probability']:.2f}. Given the state, "
            "los ~ N(0, sd^2), multipath ~ N(mu_mp, sd_mp^2), nlos = shift + Exponential(scale) "
            "+ N(0, sd_nlos^2). TOA = r + e_dl, TOF = 2r + e_dl + e_ul, TDOA = r_j - r_s + "
            "e_dl,j - e_dl,s (eq. 5.2)."
        )
        report.table([
            {"direction": name, "los sd": d["los_sd_m"], "multipath mean": d["multipath_mean_m"],
             "multipath sd": d["multipath_sd_m"], "nlos shift": d["nlos_shift_m"],
             "nlos exp. scale": d["nlos_scale_m"], "nlos noise sd": d["nlos_sd_m"]}
            for name, d in (("downlink", dl), ("uplink", ul))
        ], floatfmt=".1f")
        report.text("Blocked zones (dashed in the map):")
        report.table([
            {"zone": z["name"], "x [m]": f"{z['x_min_m']:.0f} .. {z['x_max_m']:.0f}",
             "y [m]": f"{z['y_min_m']:.0f} .. {z['y_max_m']:.0f}",
             "blocks": ", ".join(z["stations"]) or "every station",
             "P(nlos)": z["probability"]}
            for z in cfg.get("zones", [])
        ], floatfmt=".2f")

    stats = error_statistics(errors, labels)
    ctx.shared["error_statistics"] = stats
    if labels is not None:
        ctx.shared["error_labels"] = labels
    report.text(
        "Per-role error statistics, error = measured minus geometric value from the ground "
        "truth (`toapos errors`; metres, TOF in round-trip metres). `role` is serving for the "
        "serving station's TOA and TOF and neighbour for the other stations' TOA and for the "
        "TDOAs (which also carry the serving link's error)."
        + (" Shares of the latent components come from re-simulating the campaign from "
           "meta.json." if labels is not None else "")
    )
    report.table(stats, floatfmt=".2f")
    if campaign is not None:
        report.text("The generator checked on this campaign: configured against observed "
                    "moments of every component (one-way link errors).")
        report.table(generator_check(campaign), floatfmt=".2f")

    fig = plot_error_histograms(errors, labels=labels)
    report.figure(fig, "errors_histograms",
                  "Density histograms (1 m bins) of the errors per role and kind, stacked by "
                  "component; the tails beyond the 0.5% / 99.5% quantiles are left out.")
    fig = plot_drive_map(ctx.log.measurements, stations, zones=cfg.get("zones", []),
                         labels=None if campaign is None else pd.Series(
                             campaign_component_names(campaign)))
    report.figure(fig, "drive_map",
                  "The drive (true track) coloured by serving station, and per station the "
                  "component of its TOA along the track; dashed rectangles are the blocked zones.")


def campaign_component_names(campaign) -> np.ndarray:
    """Per measurement row of ``campaign``: its component name (los | multipath | nlos)."""
    from toapos.models.campaign import LABELS

    return np.asarray(LABELS, dtype=object)[campaign.measurements.label]
