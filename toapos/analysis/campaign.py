"""A simulated :class:`~toapos.models.campaign.Campaign` as field-log tables and files.

(docs/field-logs.md.)

:func:`campaign_tables` turns a campaign into the v1 ``measurements`` and ``stations``
DataFrames; :func:`write_campaign` writes ``measurements.csv``, ``stations.csv`` and
``meta.json`` into a directory, all three committed together (each is written to a temporary
file first; they are renamed into place only after all three were written, so a failed run
leaves an earlier campaign untouched).  :func:`campaign_from_meta` re-simulates the campaign of a
meta.json (the generator is deterministic), which gives back the latent component labels that
the field log only keeps as the ``los`` flag.

Float formatting is fixed so that the bytes depend only on (config, seed): values with 6
decimals (micrometres), coordinates with the config's ``position_decimals`` (the simulator
quantises the truth to exactly these), times with 3 decimals and SNR with 2.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from toapos.io import atomic_path
from toapos.models.campaign import (
    LABELS,
    LOS,
    Campaign,
    CampaignConfig,
    simulate_campaign,
    summary,
)

__all__ = [
    "campaign_from_meta",
    "campaign_labels",
    "campaign_meta",
    "campaign_tables",
    "write_campaign",
]

#: Files written by :func:`write_campaign`.
FILES = ("measurements.csv", "stations.csv", "meta.json")


def _fmt(values: np.ndarray, decimals: int) -> list[str]:
    """Fixed-decimal text; ``-0.000`` is written as ``0.000`` (same bytes for +-0)."""
    out = [f"{v:.{decimals}f}" for v in np.asarray(values, dtype=float)]
    zero = f"{0.0:.{decimals}f}"
    return [zero if s == "-" + zero else s for s in out]


def campaign_tables(campaign: Campaign) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The campaign as field-log v1 tables (numeric columns as float64).

    Args:
        campaign: from :func:`toapos.models.campaign.simulate_campaign`.

    Returns:
        ``(measurements, stations)``.  measurements: ``time_s, kind, station, ref_station, value,
        unit ("m"), ue ("0"), snr_db, true_x_m, true_y_m, los`` (True only for a pure-LOS row),
        in the order of :class:`~toapos.models.campaign.CampaignMeasurements`.  stations:
        ``station, x_m, y_m, site, height_m``.
    """
    m = campaign.measurements
    ids = np.asarray(campaign.station_ids, dtype=object)
    ref = np.where(m.ref_station >= 0, ids[np.maximum(m.ref_station, 0)], "")
    meas = pd.DataFrame({
        "time_s": m.time_s.astype(np.float64),
        "kind": pd.Series(m.kind.astype(str), dtype=str),
        "station": pd.Series(ids[m.station].astype(str), dtype=str),
        "ref_station": pd.Series(ref.astype(str), dtype=str),
        "value": m.value_m.astype(np.float64),
        "unit": "m",
        "ue": "0",
        "snr_db": m.snr_db.astype(np.float64),
        "true_x_m": campaign.position[m.epoch, 0],
        "true_y_m": campaign.position[m.epoch, 1],
        "los": m.label == LOS,
    })
    stations = pd.DataFrame({
        "station": pd.Series(list(campaign.station_ids), dtype=str),
        "x_m": campaign.station_xy[:, 0],
        "y_m": campaign.station_xy[:, 1],
        "site": pd.Series(list(campaign.site_names), dtype=str),
        "height_m": campaign.station_height_m,
    })
    return meas, stations


def campaign_labels(campaign: Campaign) -> pd.DataFrame:
    """The latent component label of every measurement row (same row order as the table).

    Returns:
        DataFrame ``time_s, kind, station, ref_station, label`` with ``label`` one of
        ``los | multipath | nlos``.
    """
    meas, _ = campaign_tables(campaign)
    out = meas[["time_s", "kind", "station", "ref_station"]].copy()
    out["label"] = pd.Series(np.asarray(LABELS, dtype=object)[campaign.measurements.label],
                             dtype=str)
    return out


def campaign_meta(campaign: Campaign) -> dict[str, Any]:
    """Everything that generated the campaign, as JSON-able Python (the content of meta.json)."""
    import toapos

    cfg = campaign.config
    return {
        "format": "toapos field log v1 (docs/field-logs.md)",
        "generator": "toapos.models.campaign.simulate_campaign",
        "toapos_version": toapos.__version__,
        "numpy_version": np.__version__,
        "seed": campaign.seed,
        "random_streams": "numpy.random.Generator(PCG64) per stream, from "
                          "SeedSequence(seed).spawn(5) in the order drive, labels, downlink, "
                          "uplink, shadowing",
        "not_from_thesis": "every parameter below is a toapos choice [N-31, N-32, N-33] "
                           "after the Kista campaign (Sec. 5.2); the thesis gives none of them",
        "config": cfg.to_dict(),
        "component_moments_m": {
            "downlink": cfg.downlink.moments(),
            "uplink": cfg.uplink.moments(),
        },
        "measurement_model": {
            "toa": "r_i + e_dl,i",
            "tof": "2 r_s + e_dl,s + e_ul,s (s = serving = nearest station)",
            "tdoa": "r_j - r_s + e_dl,j - e_dl,s",
            "los": "True only when every link of the row is pure LOS",
        },
        "summary": summary(campaign),
        "files": list(FILES),
    }


def write_campaign(campaign: Campaign, out_dir: str | Path) -> dict[str, Path]:
    """Write ``measurements.csv``, ``stations.csv`` and ``meta.json`` into ``out_dir``.

    The directory is created if needed.  All three files are written to temporary files and
    renamed into place together at the end; on any failure none of them replaces an earlier one.

    Returns:
        ``{file name: path}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meas, stations = campaign_tables(campaign)
    dec = campaign.config.position_decimals
    meas_txt = meas.copy()
    for col, d in (("time_s", 3), ("value", 6), ("snr_db", 2), ("true_x_m", dec),
                   ("true_y_m", dec)):
        meas_txt[col] = _fmt(meas[col].to_numpy(), d)
    meas_txt["los"] = np.where(meas["los"].to_numpy(dtype=bool), "true", "false")
    st_txt = stations.copy()
    for col, d in (("x_m", dec), ("y_m", dec), ("height_m", 3)):
        st_txt[col] = _fmt(stations[col].to_numpy(), d)
    meta_text = json.dumps(campaign_meta(campaign), indent=2, allow_nan=False) + "\n"

    paths = {name: out / name for name in FILES}
    with contextlib.ExitStack() as stack:
        tmp = {name: stack.enter_context(atomic_path(p)) for name, p in paths.items()}
        meas_txt.to_csv(tmp["measurements.csv"], index=False, lineterminator="\n")
        st_txt.to_csv(tmp["stations.csv"], index=False, lineterminator="\n")
        tmp["meta.json"].write_text(meta_text, encoding="utf-8")
    return paths


def campaign_from_meta(meta: dict[str, Any]) -> Campaign:
    """Re-simulate the campaign described by a meta.json dict (deterministic generator)."""
    return simulate_campaign(CampaignConfig.from_dict(meta["config"]), int(meta["seed"]))
