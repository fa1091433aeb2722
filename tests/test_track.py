"""toapos.track and `toapos track` on small synthetic field logs with ground truth."""

import numpy as np
import pandas as pd
import pytest

from toapos.analysis.track import track
from toapos.cli import main
from toapos.io import InputError

STATIONS = pd.DataFrame(
    {"station": ["A", "B", "C"], "x_m": [0.0, 900.0, 300.0], "y_m": [0.0, 100.0, 800.0]}
)


def _log(rng, T=60, sigma=3.0, drop=(), outlier_at=None):
    xy = STATIONS[["x_m", "y_m"]].to_numpy()
    t = np.arange(T, dtype=float)
    path = np.stack([100.0 + 10.0 * t, 150.0 + 4.0 * t], axis=1)
    rows = []
    for k in range(T):
        r = np.linalg.norm(path[k] - xy, axis=1)
        e_dl = rng.normal(0, sigma, 3)
        e_ul = rng.normal(0, sigma)
        s = int(np.argmin(r))
        heard = [i for i in range(3) if STATIONS.station[i] not in drop]
        base = dict(time_s=t[k], ue="0", true_x_m=path[k, 0], true_y_m=path[k, 1])
        name = lambda i: STATIONS.station[i]  # noqa: E731
        rows.append(dict(base, kind="tof", station=name(s), ref_station="",
                         value=2 * r[s] + e_dl[s] + e_ul, snr_db=30.0))  # fmt: skip
        for i in heard:
            v = r[i] + e_dl[i] + (500.0 if (outlier_at == k and i != s) else 0.0)
            rows.append(dict(base, kind="toa", station=name(i), ref_station="", value=v,
                             snr_db=30.0 - r[i] / 50))  # fmt: skip
            if i != s:
                rows.append(dict(base, kind="tdoa", station=name(i), ref_station=name(s),
                                 value=r[i] - r[s] + e_dl[i] - e_dl[s],
                                 snr_db=30.0 - r[i] / 50))  # fmt: skip
    return pd.DataFrame(rows), path


def test_ekf_tracks_and_reports_columns(rng):
    meas, path = _log(rng)
    df = track(meas, STATIONS, method="ekf", sigma_dl=3.0, sigma_ul=3.0)
    for col in ("ue", "time_s", "x_m", "y_m", "cov_xx", "cov_xy", "cov_yy", "error_m",
                "num_measurements", "num_rejected"):  # fmt: skip
        assert col in df
    assert len(df) == len(path)
    e = df["error_m"].to_numpy()[15:]
    assert np.sqrt(np.mean(e**2)) < 10.0
    assert np.all(df["num_measurements"] + df["num_rejected"] == 4)  # tof + 3 toa
    assert df["num_rejected"].sum() <= 3 * 4  # a 0.99 gate: about 1 % false rejections


def test_ekf_gate_rejects_outlier(rng):
    meas, _ = _log(rng, outlier_at=40)
    df = track(meas, STATIONS, method="ekf", sigma_dl=3.0, sigma_ul=3.0)
    assert df["num_rejected"].iloc[40] == 4  # the whole epoch (vector gate)
    assert df["error_m"].iloc[40] < 15.0
    ng = track(meas, STATIONS, method="ekf", sigma_dl=3.0, sigma_ul=3.0, gate_probability=None)
    assert ng["error_m"].iloc[40] > df["error_m"].iloc[40]


def test_filter_bank_with_two_stations_only(rng):
    meas, path = _log(rng, drop=("C",))
    df = track(meas, STATIONS, method="filter-bank", sigma_dl=3.0, sigma_ul=3.0)
    for col in ("x_sel_m", "y_sel_m", "error_sel_m", "mode_sel", "serving", "neighbour"):
        assert col in df
    assert set(df["serving"]) | set(df["neighbour"]) <= {"A", "B"}
    assert np.all(np.isfinite(df[["x_m", "y_m", "x_sel_m", "y_sel_m"]].to_numpy()))
    # the path stays on one side of the A-B baseline: the bank may keep both mirror images
    # (no handover), but the selected estimate follows one solution consistently
    assert df["weight_best"].between(0.5 - 1e-9, 1.0 + 1e-9).all()


def test_filter_bank_with_snr_neighbour_selection(rng):
    meas, path = _log(rng)
    df = track(meas, STATIONS, method="filter-bank", sigma_dl=3.0, sigma_ul=3.0)
    assert np.median(df["error_sel_m"].to_numpy()[20:]) < 25.0


def test_bad_input():
    meas = pd.DataFrame(
        {"time_s": [0.0, 1.0], "kind": ["toa"] * 2, "station": ["Z"] * 2,
         "ref_station": [""] * 2, "value": [1.0, 1.0], "ue": ["0"] * 2}
    )  # fmt: skip
    with pytest.raises(InputError):
        track(meas, STATIONS, method="kalman")
    with pytest.raises(InputError):
        track(meas, STATIONS)  # unknown station
    with pytest.raises(InputError):
        track(meas.assign(station="A"), STATIONS, kinds=("rss",))
    with pytest.raises(InputError):
        track(meas.assign(station="A", kind="tdoa", ref_station="Q"), STATIONS)


def test_cli_round_trip(rng, tmp_path, capsys):
    meas, _ = _log(rng)  # same shapes as above: no new compilation
    mp, sp = tmp_path / "m.csv", tmp_path / "s.csv"
    meas.to_csv(mp, index=False)
    STATIONS.to_csv(sp, index=False)
    out = tmp_path / "track.csv"
    png = tmp_path / "cdf.png"
    rc = main(["track", str(mp), "--stations", str(sp), "--method", "filter-bank", "--sigma-dl",
               "3", "--sigma-ul", "3", "--out", str(out), "--cdf-plot", str(png)])  # fmt: skip
    assert rc == 0
    table = pd.read_csv(out)
    assert {"time_s", "x_m", "y_m", "x_sel_m", "y_sel_m"} <= set(table.columns)
    assert "95 %" in capsys.readouterr().out
    assert png.stat().st_size > 1000
    assert main(["track", str(mp), "--stations", str(sp), "--out", str(tmp_path / "x.txt")]) == 2


def test_decimate_keeps_every_kth_epoch(rng):
    from toapos.analysis.demo_sections.tracking import decimate

    meas, _ = _log(rng, T=12)
    d = decimate(meas, 5)
    assert sorted(set(d["time_s"])) == [0.0, 5.0, 10.0]
    assert len(d) == len(meas[meas["time_s"].isin([0.0, 5.0, 10.0])])
