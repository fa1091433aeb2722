"""Figures, one function per kind (matplotlib, Agg, PNG via :meth:`Report.figure`).

Each function takes tables (pandas) and returns a :class:`matplotlib.figure.Figure`; saving is
the caller's job (``report.figure(fig, name, caption)``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

__all__ = ["COMPONENT_COLOURS", "plot_drive_map", "plot_error_histograms"]

#: Colours of the latent components (and of the LOS / non-LOS split of the ``los`` column).
COMPONENT_COLOURS = {
    "los": "#4c9a2a",
    "multipath": "#f0a030",
    "nlos": "#c0392b",
    "non-los": "#c0392b",
}
_STATION_COLOURS = ("#1f77b4", "#9467bd", "#17becf", "#8c564b", "#e377c2", "#7f7f7f")


def _component_column(frame: pd.DataFrame, labels: pd.Series | None) -> np.ndarray:
    """Per row: ``los | multipath | nlos`` from ``labels``, else ``los | non-los`` from ``los``."""
    if labels is not None:
        return np.asarray(labels, dtype=object)
    if "los" not in frame.columns or frame["los"].isna().all():
        raise ValueError("no component labels: pass labels= or a table with a 'los' column")
    los = frame["los"].astype("boolean").fillna(False).to_numpy(dtype=bool)
    return np.where(los, "los", "non-los").astype(object)


def _zone_applies(zone: dict, station: str) -> bool:
    return not zone.get("stations") or station in zone["stations"]


def _draw_zones(ax, zones: Sequence[dict], station: str | None) -> None:
    for z in zones:
        if station is not None and not _zone_applies(z, station):
            continue
        ax.add_patch(Rectangle((z["x_min_m"], z["y_min_m"]), z["x_max_m"] - z["x_min_m"],
                               z["y_max_m"] - z["y_min_m"], facecolor="#c0392b", alpha=0.12,
                               edgecolor="#c0392b", lw=1.0, ls="--", zorder=1))


def plot_drive_map(
    measurements: pd.DataFrame,
    stations: pd.DataFrame,
    *,
    zones: Sequence[dict[str, Any]] = (),
    labels: pd.Series | None = None,
    title: str | None = None,
):
    """Map of the drive: serving cells, stations, blocked zones, and per station the NLOS links.

    Panel 1 shows the true track coloured by the serving station (the station of each epoch's
    ``tof`` row), the stations and every blocked zone.  One more panel per station shows the
    track coloured by the component of that station's ``toa`` rows (latent ``labels`` if given:
    los / multipath / nlos; otherwise the ``los`` column: los / non-los) with the zones that
    block that station shaded.

    Args:
        measurements: field-log measurements with ``true_x_m``, ``true_y_m`` (normalised, as
            :func:`toapos.io.read_log` gives them, or :func:`campaign_tables`).
        stations: ``station, x_m, y_m`` (``site`` optional).
        zones: dicts with ``name, x_min_m, x_max_m, y_min_m, y_max_m, stations`` (meta.json's
            ``config.zones``); an empty ``stations`` list means every station.
        labels: optional per-row component names, aligned with ``measurements``.
        title: optional figure title.

    Returns:
        the Figure.
    """
    m = measurements.reset_index(drop=True)
    comp = _component_column(m, None if labels is None else pd.Series(labels).reset_index(
        drop=True))
    st = stations.reset_index(drop=True)
    ids = [str(s) for s in st["station"]]
    colour = {sid: _STATION_COLOURS[k % len(_STATION_COLOURS)] for k, sid in enumerate(ids)}
    panels = 1 + len(ids)
    ncols = 2
    nrows = math.ceil(panels / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(11, 5.4 * nrows), squeeze=False,
                             sharex=True, sharey=True)
    axes = axes.ravel()
    xs = np.concatenate([m["true_x_m"].to_numpy(float), st["x_m"].to_numpy(float)])
    ys = np.concatenate([m["true_y_m"].to_numpy(float), st["y_m"].to_numpy(float)])
    pad = 60.0
    lim_x = (np.nanmin(xs) - pad, np.nanmax(xs) + pad)
    lim_y = (np.nanmin(ys) - pad, np.nanmax(ys) + pad)

    def stations_on(ax, highlight=None):
        for _, row in st.iterrows():
            sid = str(row["station"])
            big = highlight is None or sid == highlight
            ax.plot(row["x_m"], row["y_m"], "^", ms=12 if big else 8, mec="k",
                    mfc=colour[sid] if big else "white", zorder=5)
            name = f"{sid}" + (f" ({row['site']})" if "site" in st and row.get("site") else "")
            ax.annotate(name, (row["x_m"], row["y_m"]), xytext=(6, 6),
                        textcoords="offset points", fontsize=8, zorder=6)

    ax = axes[0]
    tof = m[m["kind"] == "tof"]
    epochs = m.drop_duplicates("time_s")
    ax.plot(epochs["true_x_m"], epochs["true_y_m"], "-", color="0.75", lw=0.8, zorder=2)
    if len(tof):
        for sid in ids:
            sel = tof[tof["station"] == sid]
            ax.scatter(sel["true_x_m"], sel["true_y_m"], s=5, color=colour[sid], zorder=3,
                       label=f"served by {sid} ({len(sel)} s)")
    _draw_zones(ax, zones, None)
    for z in zones:
        ax.annotate(z["name"], (z["x_min_m"], z["y_max_m"]), xytext=(0, 2),
                    textcoords="offset points", fontsize=7, color="#c0392b")
    ax.plot(epochs["true_x_m"].iloc[:1], epochs["true_y_m"].iloc[:1], "ko", ms=6, zorder=4,
            label="start")
    stations_on(ax)
    ax.set_title("drive, serving station and blocked zones (dashed)", fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=4, fontsize=7,
              frameon=False)

    toa = m["kind"].to_numpy() == "toa"
    present = [c for c in ("los", "multipath", "nlos", "non-los") if np.any(comp[toa] == c)]
    for k, sid in enumerate(ids, start=1):
        ax = axes[k]
        sel = toa & (m["station"].to_numpy() == sid)
        ax.plot(epochs["true_x_m"], epochs["true_y_m"], "-", color="0.85", lw=0.8, zorder=2)
        _draw_zones(ax, zones, sid)
        for c in present:
            cs = sel & (comp == c)
            share = cs.sum() / max(sel.sum(), 1)
            ax.scatter(m["true_x_m"][cs], m["true_y_m"][cs], s=6 if c == "los" else 9,
                       color=COMPONENT_COLOURS[c], zorder=3 if c == "los" else 4,
                       label=f"{c} ({100 * share:.0f}%)")
        stations_on(ax, highlight=sid)
        ax.set_title(f"link to {sid}: component of its TOA", fontsize=10)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=4, fontsize=7,
                  frameon=False, markerscale=2)
    for ax in axes[panels:]:
        ax.set_visible(False)
    for ax in axes[:panels]:
        ax.set_xlim(*lim_x)
        ax.set_ylim(*lim_y)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x (east) [m]")
        ax.set_ylabel("y (north) [m]")
        ax.tick_params(labelbottom=True, labelleft=True)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_error_histograms(
    errors: pd.DataFrame,
    *,
    labels: pd.Series | None = None,
    bin_width: float = 1.0,
    quantile_range: tuple[float, float] = (0.005, 0.995),
):
    """Density histograms of ``error_m`` per (role, kind), stacked by component.

    1 m bins and density normalisation as in the thesis's Fig. 6.6; each panel's stacked bars
    integrate to one.  The x range is the pooled ``quantile_range`` of the panel (the tails
    outside are counted in the panel title).

    Args:
        errors: :func:`toapos.io.errors_from_log` output (``role``, ``kind``, ``error_m``,
            ``los``); aoa rows are ignored (radians).
        labels: optional per-row latent component names aligned with ``errors``; without them
            the ``los`` column splits los / non-los.
        bin_width: [m].
        quantile_range: the plotted range of each panel, as quantiles.

    Returns:
        the Figure.
    """
    e = errors.reset_index(drop=True)
    comp = _component_column(e, None if labels is None else pd.Series(labels).reset_index(
        drop=True))
    keep = (e["kind"] != "aoa").to_numpy()
    e, comp = e[keep].reset_index(drop=True), comp[keep]
    groups = sorted({(r, k) for r, k in zip(e["role"], e["kind"], strict=True)},
                    key=lambda g: (g[0] != "serving", g[1]))
    if not groups:
        raise ValueError("no timing errors to plot")
    ncols = 2
    nrows = math.ceil(len(groups) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(11, 3.6 * nrows), squeeze=False)
    axes = axes.ravel()
    order = [c for c in ("los", "multipath", "nlos", "non-los") if np.any(comp == c)]
    for ax, (role, kind) in zip(axes, groups, strict=False):
        sel = ((e["role"] == role) & (e["kind"] == kind)).to_numpy()
        x = e["error_m"].to_numpy(float)[sel]
        c = comp[sel]
        lo, hi = np.quantile(x, quantile_range)
        lo = bin_width * math.floor(lo / bin_width)
        hi = bin_width * math.ceil(hi / bin_width)
        bins = np.arange(lo, hi + bin_width, bin_width)
        inside = (x >= lo) & (x <= hi)
        data = [x[inside & (c == k)] for k in order]
        weights = [np.full(len(d), 1.0 / (len(x) * bin_width)) for d in data]
        ax.hist(data, bins=bins, weights=weights, stacked=True,
                color=[COMPONENT_COLOURS[k] for k in order],
                label=[f"{k} ({100 * np.mean(c == k):.0f}%)" for k in order])
        ax.axvline(0.0, color="k", lw=0.8)
        unit = "round-trip m" if kind == "tof" else "m"
        ax.set_xlabel(f"error [{unit}]")
        ax.set_ylabel("density [1/m]")
        out = int((~inside).sum())
        ax.set_title(f"{role} {kind}: n = {len(x)}, mean {x.mean():.1f} m, sd {x.std():.1f} m"
                     + (f" ({out} outside)" if out else ""), fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[len(groups):]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig
