"""Synthetic network-scale data for the I/O and grouped-fit benchmarks (seeded, vectorised NumPy).

* :func:`network` -- a hexagonal network: ``num_sites`` sites on a hexagonal lattice, 3 sectors
  (cells) each, 500 m inter-site distance;
* :func:`field_log` -- a drive-test/MDT measurements table in the field-log v1 format: devices
  report every second a tof to the serving (nearest) cell, toas to the 6 nearest cells, tdoas of
  the 5 neighbours against the serving cell, an aoa and an rss; errors are LOS Gaussian (sd 3 m)
  or, with a per-cell NLOS probability, a shifted exponential (bias 5 m + Exp(mean 25 m));
* :func:`cell_errors` -- a per-cell error table (``cell, kind, error_m``): each cell has its own
  two-component LOS/NLOS mixture, as the per-cell error models of a network look;
* :func:`network_log` -- a network-scale error log for the scale benchmark: cells of uneven
  sizes (log-normal), each with its own LOS/NLOS mixture and a share of gross outliers, written
  as time-ordered Parquet partitions one at a time (:func:`network_log_truth` gives the truth);
* :func:`pentagon_snapshots` -- 5-station TOA snapshots inside a 700-m pentagon with NLOS links
  (the positioning and self-calibration benchmarks and their tests).

Everything is from an explicit seed; the same arguments give the same tables bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

ISD_M = 500.0


def network(num_sites: int) -> pd.DataFrame:
    """Stations table of ``3 * num_sites`` cells (``station, x_m, y_m, site, azimuth_deg``)."""
    q, r = np.meshgrid(np.arange(-40, 41), np.arange(-40, 41))
    x = ISD_M * (q + 0.5 * r).ravel()
    y = ISD_M * (np.sqrt(3) / 2 * r).ravel()
    order = np.argsort(np.hypot(x, y), kind="stable")[:num_sites]
    x, y = np.round(x[order], 3), np.round(y[order], 3)
    site = np.repeat(np.arange(num_sites), 3)
    return pd.DataFrame({
        "station": [f"C{s:05d}-{k}" for s in range(num_sites) for k in range(3)],
        "x_m": np.repeat(x, 3),
        "y_m": np.repeat(y, 3),
        "site": [f"S{s:05d}" for s in site],
        "azimuth_deg": np.tile([0.0, 120.0, 240.0], num_sites),
    })


def _errors(rng: np.random.Generator, p_nlos: np.ndarray) -> np.ndarray:
    nlos = rng.random(p_nlos.shape) < p_nlos
    los = 3.0 * rng.standard_normal(p_nlos.shape)
    return np.where(nlos, 5.0 + rng.exponential(25.0, p_nlos.shape) + los, los)


def field_log(num_rows: int, seed: int = 0, num_sites: int = 19):
    """``(measurements, stations)`` with about ``num_rows`` measurement rows (field-log v1)."""
    rng = np.random.default_rng(seed)
    stations = network(num_sites)
    sxy = stations[["x_m", "y_m"]].to_numpy()
    p_cell = rng.uniform(0.05, 0.4, len(stations))
    per_epoch = 1 + 6 + 5 + 1 + 1
    num_epochs = -(-num_rows // per_epoch)
    num_ue = max(1, num_epochs // 600)
    radius = ISD_M * (np.sqrt(num_sites / 3.0) + 0.5)
    ue = np.arange(num_epochs) % num_ue  # each device reports once a second
    time_s = (np.arange(num_epochs) // num_ue).astype(np.float64)
    truth = rng.uniform(-radius, radius, (num_epochs, 2)).round(3)
    d = np.hypot(truth[:, None, 0] - sxy[None, :, 0], truth[:, None, 1] - sxy[None, :, 1])
    near = np.argsort(d, axis=1)[:, :7]  # serving + 6 neighbours
    r = np.take_along_axis(d, near, axis=1)
    e = _errors(rng, p_cell[near])
    cols = {k: [] for k in ("time_s", "kind", "station", "ref_station", "value", "snr_db")}

    def add(kind, station, ref, value, snr):
        cols["time_s"].append(time_s)
        cols["kind"].append(np.full(num_epochs, kind))
        cols["station"].append(station)
        cols["ref_station"].append(ref)
        cols["value"].append(value)
        cols["snr_db"].append(snr)

    ids = stations["station"].to_numpy()
    snr = np.round(30.0 - 20.0 * np.log10(np.maximum(r, 10.0) / 100.0), 1)
    empty = np.full(num_epochs, "")
    add("tof", ids[near[:, 0]], empty, 2 * r[:, 0] + e[:, 0] + 3.0 * rng.standard_normal(
        num_epochs), snr[:, 0])
    for j in range(7):
        add("toa", ids[near[:, j]], empty, r[:, j] + e[:, j], snr[:, j])
    for j in range(1, 6):
        add("tdoa", ids[near[:, j]], ids[near[:, 0]], r[:, j] - r[:, 0] + e[:, j] - e[:, 0],
            snr[:, j])
    delta = truth - sxy[near[:, 0]]
    add("aoa", ids[near[:, 0]], empty, np.arctan2(delta[:, 1], delta[:, 0])
        + 0.05 * rng.standard_normal(num_epochs), snr[:, 0])
    add("rss", ids[near[:, 0]], empty, np.round(-60.0 - 30.0 * np.log10(np.maximum(
        r[:, 0], 10.0) / 100.0), 1), snr[:, 0])
    blocks = len(cols["time_s"])
    order = np.argsort(np.tile(np.arange(num_epochs), blocks), kind="stable")
    frame = pd.DataFrame({k: np.concatenate(v)[order] for k, v in cols.items()})
    frame.insert(5, "ue", np.tile([f"ue-{u:05d}" for u in range(num_ue)], 1)[
        np.tile(ue, blocks)[order]])
    frame["true_x_m"] = np.tile(truth[:, 0], blocks)[order]
    frame["true_y_m"] = np.tile(truth[:, 1], blocks)[order]
    frame["los"] = rng.random(len(frame)) < 0.7
    frame.insert(5, "unit", "")
    return frame.iloc[:num_rows].reset_index(drop=True), stations


def cell_params(num_cells: int, seed: int):
    """Per-cell true mixture: LOS ``N(mu0, s0^2)`` and NLOS ``N(mu1, s1^2)`` with weight ``w1``."""
    rng = np.random.default_rng([seed, 7])
    return {"mu0": rng.normal(0.0, 1.0, num_cells), "s0": rng.uniform(2.0, 5.0, num_cells),
            "mu1": rng.uniform(15.0, 40.0, num_cells), "s1": rng.uniform(6.0, 15.0, num_cells),
            "w1": rng.uniform(0.15, 0.45, num_cells)}


def cell_errors(num_cells: int, rows_per_cell, seed: int = 0, *, first_cell: int = 0,
                total_cells: int | None = None, part: int = 0,
                shuffle: bool = True) -> pd.DataFrame:
    """Errors of ``num_cells`` cells (``cell`` ids from ``first_cell``), LOS/NLOS per cell.

    ``rows_per_cell`` is an int or an array (different sizes per cell).  ``total_cells`` fixes
    the parameter table and ``part`` the noise stream, so partitions of one network share the
    cells' densities and draw independent errors.
    """
    params = cell_params(total_cells or first_cell + num_cells, seed)
    rng = np.random.default_rng([seed, first_cell, part])
    sizes = np.broadcast_to(np.asarray(rows_per_cell), (num_cells,))
    cell = np.repeat(np.arange(first_cell, first_cell + num_cells), sizes)
    nlos = rng.random(cell.size) < params["w1"][cell]
    z = rng.standard_normal(cell.size)
    err = np.where(nlos, params["mu1"][cell] + params["s1"][cell] * z,
                   params["mu0"][cell] + params["s0"][cell] * z)
    names = np.array([f"cell-{c:06d}" for c in range(first_cell, first_cell + num_cells)])
    frame = pd.DataFrame({
        "cell": np.repeat(names, sizes),
        "kind": "toa",
        "error_m": err,
    })
    if shuffle:
        frame = frame.iloc[rng.permutation(len(frame))].reset_index(drop=True)
    return frame


def network_log_truth(num_cells: int, num_rows: int, seed: int = 0,
                      size_sigma: float = 1.0, max_share: float = 12.0) -> pd.DataFrame:
    """The per-cell truth of :func:`network_log`: one row per cell (``cell``, expected rows
    ``rows``, LOS ``mu0, s0``, NLOS ``mu1, s1``, the NLOS share ``w1`` of the inliers and the
    gross-outlier share ``p_out``).

    Cell sizes: ``num_rows`` times shares proportional to log-normal draws (sd ``size_sigma``),
    each at most ``max_share`` times the mean share and at least 1/100 of it (a few busy
    cells, many quiet ones)."""
    params = cell_params(num_cells, seed)
    rng = np.random.default_rng([seed, 11])
    share = np.exp(size_sigma * rng.standard_normal(num_cells))
    share = np.clip(share / share.mean(), 0.01, max_share)
    share /= share.sum()
    return pd.DataFrame({"cell": [f"cell-{c:06d}" for c in range(num_cells)],
                         "rows": num_rows * share, **params,
                         "p_out": rng.uniform(0.0, 0.01, num_cells)})


OUTLIER_RANGE_M = (-1000.0, 3000.0)
"""Gross outliers of :func:`network_log`: uniform over this range [m]."""


def network_log(out: Path, num_rows: int, rows_per_partition: int, *, num_cells: int = 20_000,
                seed: int = 0) -> tuple[list[Path], pd.DataFrame]:
    """Write a network's error log of ``num_rows`` rows as Parquet partitions, one at a time.

    Partition p (a stretch of time) holds ``rows_per_partition`` rows (the last one the rest),
    their cells drawn from the cells' shares (:func:`network_log_truth`), in a random order;
    a row is a gross outlier (uniform over :data:`OUTLIER_RANGE_M`) with its cell's ``p_out``,
    else NLOS ``N(mu1, s1^2)`` with probability ``w1`` or LOS ``N(mu0, s0^2)``.  Columns:
    ``cell`` (dictionary-encoded), ``kind`` (``toa``), ``error_m``.  Never more than one
    partition in memory; every partition from its own seed ``[seed, 13, p]``.

    Returns:
        ``(paths, truth)``.
    """
    out.mkdir(parents=True, exist_ok=True)
    truth = network_log_truth(num_cells, num_rows, seed)
    share = truth["rows"].to_numpy() / num_rows
    names = pd.Categorical(truth["cell"])
    cols = {k: truth[k].to_numpy() for k in ("mu0", "s0", "mu1", "s1", "w1", "p_out")}
    lo, hi = OUTLIER_RANGE_M
    paths = []
    num_parts = -(-num_rows // rows_per_partition)
    for p in range(num_parts):
        n = min(rows_per_partition, num_rows - p * rows_per_partition)
        rng = np.random.default_rng([seed, 13, p])
        cell = rng.choice(num_cells, size=n, p=share)
        u = rng.random(n)
        z = rng.standard_normal(n)
        out_row = u < cols["p_out"][cell]
        nlos = rng.random(n) < cols["w1"][cell]
        err = np.where(nlos, cols["mu1"][cell] + cols["s1"][cell] * z,
                       cols["mu0"][cell] + cols["s0"][cell] * z)
        err = np.where(out_row, rng.uniform(lo, hi, n), err)
        frame = pd.DataFrame({"cell": pd.Categorical.from_codes(cell, dtype=names.dtype),
                              "kind": pd.Categorical.from_codes(np.zeros(n, dtype=np.int8),
                                                                ["toa"]),
                              "error_m": err})
        path = out / f"part-{p:05d}.parquet"
        frame.to_parquet(path, index=False)
        paths.append(path)
        del frame, cell, u, z, out_row, nlos, err
    return paths, truth


#: Station ids of :func:`pentagon_stations`.
PENTAGON_NAMES = list("ABCDE")


def pentagon_stations(radius_m: float = 700.0) -> pd.DataFrame:
    """Stations table of 5 stations on a regular pentagon of circumradius ``radius_m`` [m]
    around the origin, at the angles 18, 90, 162, 234 and 306 degrees."""
    ang = np.deg2rad(np.arange(0, 360, 72) + 18.0)
    return pd.DataFrame({"station": PENTAGON_NAMES, "x_m": radius_m * np.cos(ang),
                         "y_m": radius_m * np.sin(ang)})


def pentagon_snapshots(rng: np.random.Generator, n: int, share: float = 0.0,
                       sigma: float = 5.0, *, truth_columns: bool = True):
    """``(log, truth, errors)``: a field log of ``n`` TOA snapshots of :func:`pentagon_stations`.

    One epoch per second (``time_s`` 0, 1, ...), the device uniform in [-400, 400]^2 m
    (``truth (n, 2)``); every link's error (``errors (n, 5)`` [m]) is ``sigma`` x N(0, 1) plus,
    on a ``share`` of the links (Bernoulli), an NLOS excess of 20 m + Exp(mean 100 m).  With
    ``truth_columns`` the log carries ``true_x_m, true_y_m``.  The draws, in this order, from
    ``rng``: truth, NLOS flags, Gaussian noise, exponential excess.
    """
    from toapos.io import log_from_frames

    stations = pentagon_stations()
    xy = stations[["x_m", "y_m"]].to_numpy()
    truth = rng.uniform(-400.0, 400.0, (n, 2))
    r = np.linalg.norm(truth[:, None] - xy[None], axis=-1)
    nlos = rng.random(r.shape) < share
    e = sigma * rng.standard_normal(r.shape) + nlos * (20.0 + rng.exponential(100.0, r.shape))
    m = pd.DataFrame({"time_s": np.repeat(np.arange(n, dtype=float), 5), "kind": "toa",
                      "station": np.tile(PENTAGON_NAMES, n), "ref_station": "",
                      "value": (r + e).ravel()})
    if truth_columns:
        m["true_x_m"] = np.repeat(truth[:, 0], 5)
        m["true_y_m"] = np.repeat(truth[:, 1], 5)
    return log_from_frames(m, stations), truth, e
