"""Figures, one function per kind (matplotlib, Agg, PNG via :meth:`Report.figure`).

Each function takes tables (pandas) or arrays and returns a :class:`matplotlib.figure.Figure`;
saving is the caller's job (``report.figure(fig, name, caption)``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

__all__ = [
    "COMPONENT_COLOURS",
    "METHOD_COLOURS",
    "ecdf_figure",
    "histogram_figure",
    "pit_figure",
    "plot_bank_weights",
    "plot_cdf_panels",
    "error_cdf_figure",
    "plot_crlb_map",
    "plot_drive_map",
    "plot_error_band",
    "plot_error_cdfs",
    "plot_error_histograms",
    "plot_estimate_trajectories",
    "plot_link_curves",
    "plot_mixture_samples",
    "plot_nbiot_layout",
    "plot_objective_traces",
    "plot_percentile_bars",
    "plot_rmse_against_bound",
    "plot_rmse_over_time",
    "plot_selection",
    "plot_track_cdfs",
    "plot_track_map",
    "plot_track_panels",
    "plot_trajectory_scatter",
    "plot_two_bs_crlb",
    "plot_two_bs_geometry",
]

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


# ---------------------------------------------------------------------------------------------
# The thesis's studies (toapos.analysis.studies): each function takes arrays, returns a Figure
# ---------------------------------------------------------------------------------------------


def plot_mixture_samples(examples: dict) -> plt.Figure:
    """Fig. 6.2: one sample of each scenario; component 1 blue, component 2 red.

    Args:
        examples: ``{scenario: (x (N, 2), labels (N,))}``.
    """
    fig, axes = plt.subplots(1, len(examples), figsize=(4.2 * len(examples), 3.8), squeeze=False)
    for ax, (s, (x, z)) in zip(axes[0], sorted(examples.items()), strict=True):
        for k, colour in ((0, "tab:blue"), (1, "tab:red")):
            sel = z == k
            ax.scatter(x[sel, 0], x[sel, 1], s=4, alpha=0.6, color=colour,
                       label=f"component {k + 1} ({int(sel.sum())})")
        ax.set_title(f"scenario {s}")
        ax.set_xlabel("e_1")
        ax.set_ylabel("e_2")
        ax.legend(loc="upper right", fontsize=8, markerscale=3)
    fig.tight_layout()
    return fig


def plot_estimate_trajectories(tr: dict, true_means: np.ndarray) -> plt.Figure:
    """Fig. 6.3: mu^(k)_d against iteration for QB, EM, Gibbs; truth green; stops dashed.

    Args:
        tr: ``em``, ``qb``, ``gibbs`` -> ``(iterations + 1, K, D)`` aligned means; ``em_stop``,
            ``qb_stop`` termination iterations.
        true_means: ``(K, D)``.
    """
    k_num, d_num = np.asarray(true_means).shape
    fig, axes = plt.subplots(k_num, d_num, figsize=(10, 3.25 * k_num), sharex=True,
                             squeeze=False)
    styles = {"qb": ("QB", "tab:red", 3.0), "em": ("EM", "black", 1.2),
              "gibbs": ("Gibbs", "tab:blue", 1.2)}
    for k in range(k_num):
        for d in range(d_num):
            ax = axes[k, d]
            for name, (label, colour, lw) in styles.items():
                ax.plot(np.arange(tr[name].shape[0]), tr[name][:, k, d], color=colour, lw=lw,
                        label=label, alpha=0.8)
            ax.axhline(float(true_means[k, d]), color="green", lw=2, label="true value")
            ax.axvline(tr["qb_stop"], color="tab:red", ls="--", lw=1, label="QB stops")
            ax.axvline(tr["em_stop"], color="black", ls="--", lw=1, label="EM stops")
            ax.set_ylabel(f"μ^({k + 1})_{d + 1}")
            ax.set_title(f"component {k + 1}, dimension {d + 1}", fontsize=10)
    for ax in axes[-1]:
        ax.set_xlabel("iteration")
    axes[0, 0].legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig


def plot_objective_traces(tr: dict) -> plt.Figure:
    """Fig. 6.4: EM log-likelihood and QB penalised log-likelihood (6.23) against iteration.

    Args:
        tr: ``em_objective``, ``qb_objective`` traces ``(iterations + 1,)`` and ``em_stop``,
            ``qb_stop``.
    """
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, label, colour, stop in (("em_objective", "EM: log-likelihood (6.11)", "black",
                                      tr["em_stop"]),
                                     ("qb_objective", "QB: penalised log-likelihood (6.23)",
                                      "tab:red", tr["qb_stop"])):
        y = tr[key][: stop + 1]
        ax.plot(np.arange(len(y)), y, color=colour, marker=".", ms=4, label=label)
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective [nats]")
    ax.set_title("scenario 1, first data set, until each method's stopping rule")
    lo = min(tr["em_objective"][min(2, tr["em_stop"])], tr["qb_objective"][min(2, tr["qb_stop"])])
    hi = max(np.nanmax(tr["em_objective"]), np.nanmax(tr["qb_objective"]))
    ax.set_ylim(lo - 0.05 * (hi - lo + 1), hi + 0.05 * (hi - lo + 1))
    ax.legend()
    fig.tight_layout()
    return fig


def plot_selection(selections, title: str = "") -> plt.Figure:
    """AIC and BIC against k (thesis Fig. 6.5), one panel per group; best k marked.

    Args:
        selections: a :class:`~toapos.inference.selection.Selection` or ``{name: Selection}``.
    """
    if not isinstance(selections, dict):
        selections = {"": selections}
    n = len(selections)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 3.8), squeeze=False)
    for ax, (name, sel) in zip(axes[0], selections.items(), strict=True):
        ks = [r["num_components"] for r in sel.criteria]
        for crit, colour, best in (("aic", "tab:blue", sel.best_aic),
                                   ("bic", "tab:red", sel.best_bic)):
            ax.plot(ks, [r[crit] for r in sel.criteria], marker="o", color=colour,
                    label=f"{crit.upper()} (best k = {best})")
            ax.plot([best], [next(r[crit] for r in sel.criteria if r["num_components"] == best)],
                    marker="*", ms=14, color=colour)
        ax.set_xlabel("number of components k")
        ax.set_ylabel("criterion (lower is better)")
        ax.set_xticks(ks)
        ax.set_title(name if name and name != "all" else title, fontsize=10)
        ax.legend(fontsize=8)
    if title and n > 1:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def _draw_sites(ax, sites: np.ndarray, names: Sequence[str], lim=((-1800, 1800), (-1600, 1600))):
    ax.plot(sites[:, 0], sites[:, 1], "o", color="tab:red", ms=7, label="BS sites")
    for nme, (x, y) in zip(names, sites, strict=True):
        ax.annotate(nme, (x, y), textcoords="offset points", xytext=(6, 6), fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_xlim(*lim[0])
    ax.set_ylim(*lim[1])
    ax.grid(alpha=0.3)


def plot_two_bs_geometry(sites: np.ndarray, names: Sequence[str], truth: np.ndarray,
                         solutions: np.ndarray, pair_changed: np.ndarray) -> plt.Figure:
    """Fig. 5.3: sites, true trajectory, noise-free solutions of both modes, pair changes.

    Args:
        sites: ``(S, 2)`` [m]; names: ``S`` labels; truth: ``(T, 2)`` [m];
        solutions: ``(T, 2, 2)`` noise-free solutions of delta = +1, -1; pair_changed: ``(T,)``.
    """
    fig, ax = plt.subplots(figsize=(7, 6.5))
    _draw_sites(ax, sites, names)
    ax.plot(solutions[:, 0, 0], solutions[:, 0, 1], ".", color="tab:blue", ms=3,
            label=r"solution $\delta=+1$")
    ax.plot(solutions[:, 1, 0], solutions[:, 1, 1], ".", color="black", ms=3,
            label=r"solution $\delta=-1$")
    ax.plot(truth[:, 0], truth[:, 1], "-", color="tab:green", lw=2, label="true trajectory")
    pc = truth[np.asarray(pair_changed, bool)]
    ax.plot(pc[:, 0], pc[:, 1], "x", color="red", ms=10, mew=2, label="BS-pair change")
    ax.plot(*truth[0], "s", color="tab:green", ms=8,
            label=f"start ({truth[0, 0]:.0f}, {truth[0, 1]:.0f})")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Flower trajectory and noise-free UT solutions (Fig. 5.3)")
    return fig


def plot_two_bs_crlb(sites: np.ndarray, names: Sequence[str], truth: np.ndarray,
                     crlb: np.ndarray, sigma_text: str = "") -> plt.Figure:
    """Fig. 5.6: the snapshot CRLB sqrt(tr J^-1) (5.20)-(5.22) along the path, log colour scale.

    Args:
        crlb: ``(T,)`` [m] (capped at 10 km for display).
    """
    from matplotlib.colors import LogNorm

    fig, ax = plt.subplots(figsize=(7, 6.5))
    _draw_sites(ax, sites, names)
    c = np.clip(crlb, 1.0, 1e4)
    sc = ax.scatter(truth[:, 0], truth[:, 1], c=c, cmap="viridis", s=18,
                    norm=LogNorm(vmin=max(1.0, c.min()), vmax=min(1e4, c.max())))
    fig.colorbar(sc, ax=ax, shrink=0.8, label=r"CRLB $\sqrt{\mathrm{tr}\,J^{-1}}$ [m] (log scale)")
    ax.set_title(f"Static CRLB along the path{', ' + sigma_text if sigma_text else ''} (Fig. 5.6)")
    return fig


def plot_bank_weights(times: np.ndarray, panels: Sequence[tuple[np.ndarray, np.ndarray, str]],
                      changes: np.ndarray, t_max: float = 120.0) -> plt.Figure:
    """Fig. 5.8: normalised weights of both modes against time for one run, per panel.

    Args:
        times: ``(T,)`` [s].
        panels: ``(log_weights (T, M), modes (T, M), title)`` per panel.
        changes: times of the BS-pair changes [s] (dotted lines).
    """
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 3.0 * len(panels)), squeeze=False)
    for ax, (log_w, modes, title) in zip(axes[:, 0], panels, strict=True):
        w = np.exp(log_w)
        ax.plot(times, np.sum(np.where(modes == 1, w, 0), 1), "-", color="tab:blue",
                label=r"$\delta=+1$")
        ax.plot(times, np.sum(np.where(modes == -1, w, 0), 1), "--", color="black",
                label=r"$\delta=-1$")
        for c in changes:
            ax.axvline(c, color="k", ls=":", lw=1)
        ax.set_ylabel("normalised weight")
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlim(0, min(times[-1], t_max))
        ax.legend(loc="center right")
        ax.set_title(title, fontsize=10)
    axes[-1, 0].set_xlabel("time [s]; dotted lines: BS-pair changes")
    fig.tight_layout()
    return fig


def plot_rmse_against_bound(times: np.ndarray, curves: Sequence[tuple[np.ndarray, str]],
                            selected: Sequence[tuple[np.ndarray, str]], bound: np.ndarray,
                            changes: np.ndarray, title: str = "") -> plt.Figure:
    """Fig. 5.9: (a) RMSE of the MMSE estimate (5.19) against the bound sqrt(tr C_PM) (5.24);
    (b) the state-selection estimate (5.18).

    Args:
        curves, selected: ``(values (T,), label)`` for panels (a) and (b).
        bound: ``(T,)`` [m]; changes: pair-change times [s].
    """
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for ax, group in zip(axes, (curves, selected), strict=True):
        for i, (v, label) in enumerate(group):
            colour = ("tab:blue", "tab:green", "tab:purple", "tab:brown")[i % 4]
            ax.semilogy(times, v, color=colour,
                        lw=1.5 if i == 0 else 1, label=label)
        ax.semilogy(times, bound, "--", color="black",
                    label=r"$\sqrt{\mathrm{tr}\,C^{PM}_{t|t}}$ (5.24)")
        ax.set_ylabel("[m]")
        ax.legend(fontsize=8)
        for c in changes:
            ax.axvline(c, color="k", ls=":", lw=0.7)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_title(f"{title} (Fig. 5.9a)")
    axes[1].set_title("State-selection estimate (Fig. 5.9b)")
    axes[1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def plot_trajectory_scatter(sites: np.ndarray, names: Sequence[str], truth: np.ndarray,
                            estimates: np.ndarray, max_runs: int = 50) -> plt.Figure:
    """Fig. 5.10: scatter of the estimated trajectories and their mean over runs.

    Args:
        estimates: ``(runs, T, 2)`` [m].
    """
    fig, ax = plt.subplots(figsize=(7, 6.5))
    _draw_sites(ax, sites, names, lim=((-1100, 1100), (-1000, 1000)))
    k = min(max_runs, estimates.shape[0])
    ax.plot(estimates[:k, :, 0].ravel(), estimates[:k, :, 1].ravel(), ".", color="tab:gray",
            ms=1, alpha=0.4, label=f"state-selection estimates ({k} runs)")
    ax.plot(truth[:, 0], truth[:, 1], "-", color="tab:green", lw=1.5, label="truth")
    mean = estimates.mean(axis=0)
    ax.plot(mean[:, 0], mean[:, 1], "-", color="tab:blue", lw=1,
            label=f"mean over {estimates.shape[0]} runs")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Estimated trajectory (Fig. 5.10)")
    return fig


def plot_error_cdfs(series: Sequence[tuple[np.ndarray, str]], *, percentile: float = 95.0,
                    title: str = "Error CDF over all runs and steps",
                    figsize: tuple[float, float] = (7, 4), legend: dict | None = None,
                    marker_lw: float | None = None) -> plt.Figure:
    """Empirical CDFs of pooled horizontal errors (log x), with a marked percentile each.

    The one CDF-with-percentile figure: the studies call it with their error arrays,
    :func:`plot_track_cdfs` with the error columns of track tables.

    Args:
        series: ``(errors (any shape) [m], label)``; non-finite errors count as beyond the axis.
        percentile: the percentile marked on every curve (dotted line, value in the legend) [%].
        figsize: figure size [in].
        legend: keyword arguments of the legend (default upper left, font size 8).
        marker_lw: line width of the percentile markers (None: matplotlib's default).
    """
    fig, ax = plt.subplots(figsize=figsize)
    marker = {} if marker_lw is None else {"lw": marker_lw}
    for err, label in series:
        e = np.sort(np.asarray(err, float).ravel())
        p = float(np.percentile(e, percentile))
        (line,) = ax.plot(e, np.arange(1, e.size + 1) / e.size,
                          label=f"{label}: {percentile:g} % = {p:.1f} m")
        ax.axvline(p, color=line.get_color(), ls=":", **marker)
    ax.axhline(percentile / 100.0, color="k", lw=0.7)
    ax.set_xscale("log")
    ax.set_xlabel("horizontal error [m]")
    ax.set_ylabel("CDF")
    ax.grid(alpha=0.3, which="both")
    ax.legend(**({"loc": "upper left", "fontsize": 8} if legend is None else legend))
    ax.set_title(title)
    return fig


_TRACK_ESTIMATES = (("error_m", ""), ("error_sel_m", ", state selection"),
                    ("error_smooth_m", ", smoothed"))


def plot_track_cdfs(tables: dict, *, title: str = "Horizontal error CDF"):
    """Error CDFs of track tables with their 95th percentiles (one curve per label and estimate).

    Args:
        tables: ``{label: track table}``; ``error_m`` is drawn, and ``error_sel_m`` /
            ``error_smooth_m`` too when present (state selection, smoothing); missing errors
            (NaN) are left out, and an estimate without any is not drawn.

    Returns:
        a matplotlib Figure (:func:`plot_error_cdfs`).
    """
    series = [(e, f"{label}{suffix}") for label, df in tables.items()
              for col, suffix in _TRACK_ESTIMATES if col in df
              for e in [df[col].dropna().to_numpy()] if e.size]
    return plot_error_cdfs(series, title=title, figsize=(8, 4.5), marker_lw=1,
                           legend={"loc": "lower right", "fontsize": 7.5, "framealpha": 0.9})


def plot_nbiot_layout(sites: np.ndarray, wrap: np.ndarray, azimuths_deg: Sequence[float],
                      path: np.ndarray) -> plt.Figure:
    """Fig. 4.2: the sites (red, sector azimuths as ticks), the wrap-around torus, a trajectory.

    Args:
        sites: ``(S, 2)`` [m]; wrap: ``(2, 2)`` wrap vectors (rows) [m]; path: ``(T, 2)`` [m].
    """
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    corners = np.array([[0, 0], wrap[0], wrap[0] + wrap[1], wrap[1], [0, 0]])
    ax.plot(corners[:, 0], corners[:, 1], "k--", lw=0.8, label="wrap-around torus")
    ax.plot(sites[:, 0], sites[:, 1], "o", color="red", label="sites (3 cells each)")
    for s in sites:
        for az in azimuths_deg:
            a = np.radians(az)
            ax.plot([s[0], s[0] + 120 * np.cos(a)], [s[1], s[1] + 120 * np.sin(a)], "r-", lw=0.6)
    ax.plot(path[:, 0], path[:, 1], "b-", lw=1.2, label="UE trajectory (10 km/h)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{len(sites)} sites with radio-distance wrap-around")
    return fig


def plot_link_curves(snr_db: np.ndarray, curves: dict) -> plt.Figure:
    """Link level: TOA error statistics and the detection rate against the mean SINR.

    Args:
        snr_db: ``(G,)`` grid [dB].
        curves: ``{label: {"mean": (G,), "sigma": (G,), "p90": (G,), "detected": (G,)}}`` with
            errors in metres over the detected occasions.
    """
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4))
    for i, (label, c) in enumerate(curves.items()):
        col = f"C{i}"
        ax.plot(snr_db, c["mean"], "-", color=col, label=f"{label} mean")
        ax.plot(snr_db, c["sigma"], ":", color=col, label=f"{label} sd (R)")
        ax.plot(snr_db, c["p90"], "--", color=col, label=f"{label} |e| p90")
        ax2.plot(snr_db, c["detected"], "-", color=col, label=label)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("mean per-sample SINR [dB]")
    ax.set_ylabel("TOA error of detected occasions [m]")
    ax.set_yscale("symlog", linthresh=10.0)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax2.set_xlabel("mean per-sample SINR [dB]")
    ax2.set_ylabel("share of occasions detected")
    ax2.set_ylim(-0.02, 1.02)
    ax2.legend(fontsize=7)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_cdf_panels(panels: Sequence[tuple[str, Sequence[tuple[np.ndarray, str, dict]]]], *,
                    xlabel: str = "horizontal error [m]", xlim=(1.0, 1e4),
                    legend_size: int = 7) -> plt.Figure:
    """Empirical CDFs, one panel per group, log x axis (Figs. 4.3, 4.5, 4.6).

    Args:
        panels: ``(title, [(values, label, line style kwargs), ...])``; non-finite values count
            as beyond the axis (they keep the CDF below 1).
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(5.6 * len(panels), 4.2), sharey=True,
                             squeeze=False)
    for ax, (title, series) in zip(axes[0], panels, strict=True):
        for values, label, style in series:
            v = np.sort(np.asarray(values, float).ravel())
            ax.plot(v, np.arange(1, v.size + 1) / v.size, label=label, **style)
        ax.set_xscale("log")
        ax.set_xlim(*xlim)
        ax.set_xlabel(xlabel)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=legend_size)
    axes[0, 0].set_ylabel("CDF")
    fig.tight_layout()
    return fig


def plot_error_band(panels: Sequence[tuple[str, np.ndarray, np.ndarray]]) -> plt.Figure:
    """Fig. 4.4: error over time, min-max over runs (band) and the mean (line), per panel.

    Args:
        panels: ``(title, times (T,) [s], errors (runs, T) [m])``.
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(5.6 * len(panels), 3.8), squeeze=False)
    for ax, (title, t, e) in zip(axes[0], panels, strict=True):
        ax.fill_between(t, e.min(axis=0), e.max(axis=0), alpha=0.3, label="min-max")
        ax.plot(t, e.mean(axis=0), "b-", lw=1, label="mean")
        ax.plot(t, np.median(e, axis=0), "k:", lw=1, label="median")
        ax.set_yscale("log")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("horizontal error [m]")
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_rmse_over_time(tables: dict, bound: np.ndarray | None = None, *,
                        title: str = "RMSE over time"):
    """RMSE over the devices (runs) at each epoch index, per label and estimate, and a bound.

    Args:
        tables: ``{label: track table}`` with ``ue`` and error columns; epoch k of every
            device is averaged.
        bound: ``(T,)`` RMSE bound [m] (e.g. a posterior CRLB), or None.
    """
    fig, ax = plt.subplots(figsize=(8, 4.2))
    for label, df in tables.items():
        k = df.groupby("ue").cumcount().to_numpy()
        for col, suffix in _TRACK_ESTIMATES:
            if col not in df:
                continue
            e2 = pd.Series(df[col].to_numpy(float) ** 2).groupby(k).mean()
            ax.plot(e2.index, np.sqrt(e2.to_numpy()), lw=1, label=f"{label}{suffix}")
    if bound is not None:
        ax.plot(np.arange(len(bound)), bound, "k--", lw=1.2, label="bound (posterior CRLB)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("RMSE over the runs [m]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7.5, ncol=2)
    ax.set_title(title)
    return fig


def plot_track_map(tables: dict, stations: pd.DataFrame, *, ue: str = "0",
                   title: str = "Tracks"):
    """Truth and the estimates of one device over the stations (first table's truth)."""
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    first = next(iter(tables.values()))
    one = first[first["ue"].astype(str) == str(ue)]
    ax.plot(one["true_x_m"], one["true_y_m"], "-", color="tab:green", lw=2.5, label="truth")
    for (label, df), colour in zip(tables.items(), ("tab:blue", "tab:red", "tab:purple",
                                                     "tab:orange"), strict=False):
        d = df[df["ue"].astype(str) == str(ue)]
        col = ("x_sel_m", "y_sel_m") if "x_sel_m" in d else ("x_m", "y_m")
        ax.plot(d[col[0]], d[col[1]], ".", ms=2.5, color=colour, label=label)
    xy = stations[["x_m", "y_m"]].to_numpy(float)
    ax.plot(xy[:, 0], xy[:, 1], "^", color="k", ms=8, label="stations")
    for name, (x, y) in zip(stations["station"], xy, strict=True):
        ax.annotate(str(name), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title)
    return fig


def plot_track_panels(tables: dict, stations: pd.DataFrame, *, period_s: float):
    """One panel per track table: its truth, its estimates and the stations (cf. Fig. 5.12).

    Args:
        tables: ``{panel title: track table}``; a bank's table is drawn by its state selection
            (``x_sel_m``, ``y_sel_m``), any other by ``x_m``, ``y_m``.
        stations: the log's stations (``station``, ``x_m``, ``y_m``).
        period_s: the report period of the estimates [s] (legend).
    """
    fig, axes = plt.subplots(1, len(tables), figsize=(6 * len(tables), 5.5), sharex=True,
                             sharey=True, squeeze=False)
    axes = axes[0]
    xy = stations[["x_m", "y_m"]].to_numpy(float)
    for ax, (label, df) in zip(axes, tables.items(), strict=True):
        bank = "x_sel_m" in df
        col = ("x_sel_m", "y_sel_m") if bank else ("x_m", "y_m")
        ax.plot(df["true_x_m"], df["true_y_m"], "-", color="tab:green", lw=2.5, label="truth")
        ax.plot(df[col[0]], df[col[1]], ".", color="black", ms=2,
                label=f"estimate (T = {period_s:g} s)")
        ax.plot(xy[:, 0], xy[:, 1], "^", color="tab:red", ms=9, label="stations")
        for name, (x, y) in zip(stations["station"], xy, strict=True):
            ax.annotate(str(name), (x, y), textcoords="offset points", xytext=(5, 5))
        ax.set_title(label + (" (state selection)" if bank else ""))
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y [m]")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, bbox_to_anchor=(0.5, -0.02))
    return fig


def plot_percentile_bars(rows: Sequence[dict], levels: Sequence[str], *,
                         title: str = "Position error percentiles"):
    """Grouped bars: one group per percentile column ``levels`` (e.g. ``"95 % [m]"``), one bar
    per row (labelled by its ``"estimator"``), each bar with its value."""
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    width = 0.8 / len(rows)
    x = np.arange(len(levels))
    for i, r in enumerate(rows):
        vals = [r[k] for k in levels]
        bars = ax.bar(x + (i - (len(rows) - 1) / 2) * width, vals, width, label=r["estimator"])
        ax.bar_label(bars, fmt="%.1f", fontsize=8)
    ax.set_xticks(x, [lv.replace(" [m]", "") for lv in levels])
    ax.set_xlabel("error percentile")
    ax.set_ylabel("horizontal error [m]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.margins(y=0.15)
    fig.tight_layout()
    return fig


def error_cdf_figure(errors_by_label: dict, *, title: str = "Horizontal position error CDF",
                     xmax: float | None = None):
    """One figure with the empirical error CDF of each labelled error set; returns the Figure.

    Args:
        errors_by_label: ``{label: errors (N,) [m]}``.
        xmax: x-axis limit [m] (default: the largest 99th percentile).
    """
    from toapos.analysis.metrics import error_cdf

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    tops = []
    for label, errors in errors_by_label.items():
        x, f = error_cdf(errors)
        p95 = float(np.percentile(x, 95))
        ax.step(x, f, where="post", label=f"{label} (95 %: {p95:.1f} m)")
        tops.append(float(np.percentile(x, 99)))
    for level in (0.67, 0.90, 0.95):
        ax.axhline(level, color="0.7", lw=0.6, ls=":")
    ax.set_xlim(0, xmax or max(tops))
    ax.set_ylim(0, 1.0)
    ax.set_xlabel("horizontal error [m]")
    ax.set_ylabel("empirical CDF")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def plot_crlb_map(
    stations: np.ndarray,
    kinds=("tof", "tdoa"),
    *,
    serving: int = 0,
    sigma: dict | None = None,
    extent: tuple[float, float, float, float] | None = None,
    resolution: int = 150,
    vmax: float | None = None,
    title: str | None = None,
):
    """Figure of sqrt(tr CRLB) [m] over an area (thesis Fig. 5.6 style); returns the Figure.

    Args:
        stations: ``(N, 2)`` station positions [m].
        kinds, serving, sigma: the measurement set, see :func:`toapos.analysis.bounds.network_spec`.
        extent: ``(xmin, xmax, ymin, ymax)`` [m] (default: the stations' box plus a margin).
        resolution: grid points per axis.
        vmax: colour-scale cap [m] (default: the 95th percentile of the map).
    """
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import FuncFormatter

    from toapos.analysis.bounds import crlb_map, network_spec

    st = np.asarray(stations, float)
    if extent is None:
        lo, hi = st.min(axis=0), st.max(axis=0)
        pad = max(0.5 * float(np.max(hi - lo)), 200.0)
        extent = (lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad)
    xs = np.linspace(extent[0], extent[1], resolution)
    ys = np.linspace(extent[2], extent[3], resolution)
    spec, noise = network_spec(st, kinds, serving=serving, sigma=sigma)
    z = crlb_map((spec, noise), xs, ys)
    finite = z[np.isfinite(z)]
    vmax = vmax or float(np.percentile(finite, 95))
    vmin = max(float(finite.min()), 1e-3)
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    im = ax.pcolormesh(xs, ys, np.clip(np.where(np.isfinite(z), z, vmax), vmin, vmax),
                       norm=LogNorm(vmin=vmin, vmax=vmax), cmap="viridis", shading="auto")
    levels = [v for v in (10, 20, 50, 100, 200, 500) if vmin < v < vmax]
    if levels:
        cs = ax.contour(xs, ys, z, levels=levels, colors="white", linewidths=0.7)
        ax.clabel(cs, fmt="%g m", fontsize=7)
    ax.plot(st[:, 0], st[:, 1], "r^", ms=9, label="stations")
    if {"tof", "tdoa"} & set(kinds):
        ax.plot(st[serving, 0], st[serving, 1], "r*", ms=14, label="serving")
    cb = fig.colorbar(im, ax=ax, label="sqrt(tr CRLB) [m]")
    plain = FuncFormatter(lambda v, _: f"{v:g}")
    cb.ax.yaxis.set_major_formatter(plain)
    cb.ax.yaxis.set_minor_formatter(plain)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    sig = {"toa": 8.0} | (sigma or {})
    ax.set_title(title or f"CRLB map: {'+'.join(kinds)}, sigma = {sig['toa']:g} m")
    fig.tight_layout()
    return fig


# ---- mixture fit checks (thesis Figs 6.6, 6.7) ----
# the numbers come from toapos.analysis.checks, imported on use (it imports the JAX densities)

#: Thesis colours of Fig. 6.7 (QB red, EM blue, Gibbs black), NUTS added in green-free purple.
METHOD_COLOURS = {"qb": "tab:red", "em": "tab:blue", "gibbs": "black", "nuts": "tab:purple"}


def _label(name: str, fit_or_params) -> str:  # noqa: ARG001
    return name.upper() if name in METHOD_COLOURS else name


def histogram_figure(
    data,
    fits: Mapping[str, object],
    *,
    dim: int = 0,
    binwidth: float | None = 1.0,
    unit: str = "m",
    title: str = "",
    limits: tuple[float, float] | None = None,
):
    """Density histogram of the data with each fit's mixture pdf (thesis Fig. 6.6, [A-31]).

    Args:
        data: ``(N,)`` or ``(N, D)``; the histogram shows coordinate ``dim``.
        fits: method name -> :class:`MixtureFit` or ``MixtureParams``.
        binwidth: bin width [unit] (1 m in the thesis); see :func:`histogram_bins`.
        limits: ``(low, high)``: show only this range (e.g. without gross outliers); the bars
            stay densities of all N rows, as the pdfs.

    Returns:
        a matplotlib Figure.
    """
    from toapos.analysis.checks import as_columns, histogram_bins, marginal_pdf

    x_all = as_columns(data)[:, dim]
    x = x_all if limits is None else x_all[(x_all >= limits[0]) & (x_all <= limits[1])]
    edges = histogram_bins(x, binwidth)
    fig, ax = plt.subplots(figsize=(7, 4))
    scale = np.full(x.size, 1.0 / (x_all.size * np.diff(edges).mean()))
    ax.hist(x, bins=edges, weights=scale, color="0.8", edgecolor="0.6",
            label=f"data (N={x_all.size}" + ("" if x.size == x_all.size
                                               else f", {x.size} shown") + ")")
    grid = np.linspace(edges[0], edges[-1], 800)
    for name, f in fits.items():
        ax.plot(grid, marginal_pdf(f, dim, grid), color=METHOD_COLOURS.get(name), lw=1.6,
                label=_label(name, f))
    ax.set_xlabel(f"error [{unit}]")
    ax.set_ylabel(f"density [1/{unit}]")
    ax.set_title(title or "Histogram and fitted mixture densities")
    ax.legend(frameon=False)
    fig.tight_layout()
    return fig


def ecdf_figure(
    data,
    fits: Mapping[str, object],
    *,
    dim: int = 0,
    bands: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
    unit: str = "m",
    title: str = "",
    limits: tuple[float, float] | None = None,
):
    """Empirical CDF against each fit's CDF, with predictive bands (thesis Fig. 6.7).

    Args:
        data: ``(N,)`` or ``(N, D)``.
        fits: method name -> fit or params.
        bands: method name -> ``(grid, lower, upper)`` from :func:`ecdf_band`.
        limits: ``(low, high)``: show only this range; the ECDF is still that of all rows.

    Returns:
        a matplotlib Figure.
    """
    from toapos.analysis.checks import as_columns, marginal_cdf

    x = np.sort(as_columns(data)[:, dim])
    fig, ax = plt.subplots(figsize=(7, 4))
    lo, hi = (x[0], x[-1]) if limits is None else limits
    grid = np.linspace(lo, hi, 800)
    for name, (g, band_lo, band_hi) in (bands or {}).items():
        ax.fill_between(
            g,
            band_lo,
            band_hi,
            step="post",
            color=METHOD_COLOURS.get(name, "0.5"),
            alpha=0.15,
            label=f"{_label(name, None)} 90% predictive band",
        )
    ax.step(
        x,
        np.arange(1, x.size + 1) / x.size,
        where="post",
        color="tab:green",
        lw=2,
        label="empirical CDF",
    )
    for name, f in fits.items():
        ax.plot(
            grid,
            marginal_cdf(f, dim, grid),
            color=METHOD_COLOURS.get(name),
            lw=1.2,
            ls="--",
            label=_label(name, f),
        )
    ax.set_xlabel(f"error [{unit}]")
    ax.set_ylabel("cumulative probability")
    ax.set_ylim(0, 1)
    ax.set_xlim(lo, hi)
    ax.set_title(title or "Empirical CDF and fitted mixture CDFs")
    ax.legend(frameon=False, loc="lower right")
    fig.tight_layout()
    return fig


def pit_figure(pits: Mapping[str, np.ndarray], *, num_bins: int = 10, title: str = ""):
    """PIT histograms, one panel per method, with the uniform level and its 95% binomial band.

    Args:
        pits: method name -> PIT values ``(N,)`` or ``(N, D)`` (all marginals pooled).

    Returns:
        a matplotlib Figure.
    """
    from toapos.analysis.checks import pit_histogram

    names = list(pits)
    fig, axes = plt.subplots(
        1, len(names), figsize=(3.2 * len(names), 3), squeeze=False, sharey=True
    )
    for ax, name in zip(axes[0], names, strict=True):
        counts, edges = pit_histogram(pits[name], num_bins)
        n = counts.sum()
        p = 1.0 / num_bins
        ax.bar(
            edges[:-1],
            counts / n * num_bins,
            width=np.diff(edges),
            align="edge",
            color=METHOD_COLOURS.get(name, "0.5"),
            alpha=0.6,
            edgecolor="white",
        )
        half = 1.96 * np.sqrt(p * (1 - p) / n) * num_bins
        ax.axhspan(1 - half, 1 + half, color="0.85", zorder=0)
        ax.axhline(1.0, color="0.3", lw=1)
        ax.set_title(_label(name, None))
        ax.set_xlabel("PIT  F(e)")
    axes[0][0].set_ylabel("density")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
