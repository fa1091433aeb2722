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
    # a second call of the same shapes and options compiles nothing, the same track
    from toapos.analysis import track as tr

    link_cov, ekf = tr._ekf_programs(1, 0.99, "vector", 1, 1e-6)
    sizes = (link_cov._cache_size(), ekf._cache_size())
    again = track(meas, STATIONS, method="ekf", sigma_dl=3.0, sigma_ul=3.0)
    assert (link_cov._cache_size(), ekf._cache_size()) == sizes and min(sizes) >= 1
    pd.testing.assert_frame_equal(again, df)


def test_ekf_gate_rejects_outlier(rng):
    meas, _ = _log(rng, outlier_at=40)
    df = track(meas, STATIONS, method="ekf", sigma_dl=3.0, sigma_ul=3.0)
    assert df["num_rejected"].iloc[40] == 4  # the whole epoch (vector gate)
    assert df["error_m"].iloc[40] < 15.0
    ng = track(meas, STATIONS, method="ekf", sigma_dl=3.0, sigma_ul=3.0, gate_probability=None)
    assert ng["error_m"].iloc[40] > df["error_m"].iloc[40]


def test_filter_bank_with_two_stations_only(rng):
    """Two stations, no pair change, noise-free data on a straight constant-velocity path: the
    mirror image of the path across the baseline fits the data as well, so the bank keeps both
    (x_sel, x_alt) = {truth, mirror of truth} with equal weights."""
    meas, path = _log(rng, sigma=0.0, drop=("C",))
    df = track(meas, STATIONS, method="filter-bank", sigma_dl=3.0, sigma_ul=3.0)
    assert set(df["serving"]) | set(df["neighbour"]) <= {"A", "B"}
    a, b = STATIONS[["x_m", "y_m"]].to_numpy()[:2]
    u = (b - a) / np.linalg.norm(b - a)
    rel = path - a
    mirror = a + 2 * np.outer(rel @ u, u) - rel  # reflection across the line A-B
    sel = df[["x_sel_m", "y_sel_m"]].to_numpy()
    alt = df[["x_alt_m", "y_alt_m"]].to_numpy()
    d = lambda p, q: np.linalg.norm(p - q, axis=1)[10:]  # noqa: E731 (after the CV warm-up)
    straight = np.maximum(d(sel, path), d(alt, mirror))
    swapped = np.maximum(d(sel, mirror), d(alt, path))
    assert np.all(np.minimum(straight, swapped) < 2.0)
    np.testing.assert_allclose(df["weight_best"].to_numpy()[10:], 0.5, atol=0.02)
    np.testing.assert_allclose(df["weight_alt"].to_numpy()[10:], 0.5, atol=0.02)


def test_merged_bank_with_identical_components_is_the_one_gaussian_bank(rng):
    """A model whose components are all the same density: every combination gives the same
    pseudo-measurement, so the merged bank [T-6] equals the bank with that one Gaussian."""
    meas, _ = _log(rng, drop=("C",))
    one = {"weights": [1.0], "means": [[1.5]], "covariances": [[[9.0]]]}
    two = {"weights": [0.3, 0.7], "means": [[1.5], [1.5]], "covariances": [[[9.0]], [[9.0]]]}
    model = lambda g: {"groups": {"serving": g, "neighbour": g}}  # noqa: E731
    ref = track(meas, STATIONS, method="filter-bank", error_model=model(one))
    got = track(meas, STATIONS, method="filter-bank", error_model=model(two),
                bank_components="merged")
    cols = ["x_m", "y_m", "cov_xx", "cov_xy", "cov_yy", "weight_best"]
    np.testing.assert_allclose(got[cols].to_numpy(float), ref[cols].to_numpy(float),
                               atol=1e-6)
    # (x_sel, x_alt are not compared: with both solutions at weight 1/2 on this path, which
    # lineage state selection follows is a tie)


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


def test_cli_round_trip(rng, tmp_path, capsys, check_png):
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
    check_png(png)
    assert main(["track", str(mp), "--stations", str(sp), "--out", str(tmp_path / "x.txt")]) == 2


def test_decimate_keeps_every_kth_epoch(rng):
    from toapos.analysis.demo_sections.tracking import decimate

    meas, _ = _log(rng, T=12)
    d = decimate(meas, 5)
    assert sorted(set(d["time_s"])) == [0.0, 5.0, 10.0]
    assert len(d) == len(meas[meas["time_s"].isin([0.0, 5.0, 10.0])])


# --- issue 8: one API with locate, NLOS-aware EKF, devices, status, smoothing, bad input ---

MODEL = {"groups": {
    "serving": {"dim": 1, "weights": [0.8, 0.2], "means": [0.0, 30.0],
                "covariances": [9.0, 400.0]},
    "neighbour": {"dim": 1, "weights": [0.7, 0.3], "means": [0.0, 40.0],
                  "covariances": [9.0, 600.0]}}}


def _nlos_log(rng, T=60):
    """The _log drive with persistent NLOS on station B's links for 20 epochs."""
    meas, path = _log(rng, T=T)
    hit = (meas.station == "B") & meas.time_s.between(20, 39) & meas.kind.isin(["toa", "tdoa"])
    meas.loc[hit, "value"] += 60.0
    return meas, path


def test_track_inputs_like_locate(rng, tmp_path):
    """A FieldLog or tables; an error model as dict, path or fitted mixture: same track."""
    import json

    from toapos.io import log_from_frames
    from toapos.models.noise import MixtureParams

    meas, _ = _nlos_log(rng)
    log = log_from_frames(meas, STATIONS)
    one = {"dim": 1, "weights": [0.75, 0.25], "means": [0.0, 35.0], "covariances": [9.0, 500.0]}
    path = tmp_path / "fit.json"
    path.write_text(json.dumps(one))

    class Fit(MixtureParams):  # a fitted-mixture object with weights/means/covariances
        pass

    fit = Fit(np.array([0.75, 0.25]), np.array([[0.0], [35.0]]), np.array([[[9.0]], [[500.0]]]))
    a = track(log, error_model=one, nlos_stay=0.9)
    b = track(meas, STATIONS, error_model=str(path), nlos_stay=0.9)
    c = track(log.measurements, log.stations, error_model=fit, nlos_stay=0.9)
    cols = ["x_m", "y_m", "cov_xx"]
    np.testing.assert_allclose(a[cols], b[cols], atol=1e-9)
    np.testing.assert_allclose(a[cols], c[cols], atol=1e-9)
    sig = track(log, sigma={"toa": 3.0, "tof": 5.0})
    np.testing.assert_allclose(sig[cols], track(log, sigma_dl=3.0, sigma_ul=4.0)[cols])


def test_nlos_aware_ekf_rides_through_persistent_nlos(rng):
    meas, path = _nlos_log(rng)
    gauss = track(meas, STATIONS, sigma_dl=3.0, sigma_ul=3.0)
    nlos = track(meas, STATIONS, error_model=MODEL, smooth=True)
    seg = slice(22, 40)
    assert nlos["error_m"].iloc[seg].max() < 0.5 * gauss["error_m"].iloc[seg].max()
    assert nlos["num_nlos"].iloc[25:38].min() >= 1 and nlos["num_nlos"].iloc[45:].max() <= 1
    assert set(nlos["status"]) <= {"ok", "reseeded"} and nlos["nlos_stay"].nunique() == 1
    e, es = nlos["error_m"].to_numpy()[5:], nlos["error_smooth_m"].to_numpy()[5:]
    assert np.sqrt(np.mean(es**2)) < np.sqrt(np.mean(e**2))
    # one fixed stay is one value of the automatic grid
    fixed = track(meas, STATIONS, error_model=MODEL, nlos_stay=float(nlos["nlos_stay"].iloc[0]))
    np.testing.assert_allclose(fixed[["x_m", "y_m"]], nlos[["x_m", "y_m"]], atol=1e-9)


@pytest.mark.parametrize("kw", [
    {"error_model": MODEL, "nlos_stay": 0.9},
    pytest.param({}, marks=pytest.mark.slow),
    pytest.param({"method": "filter-bank"}, marks=pytest.mark.slow),
])
def test_devices_are_tracked_independently_in_one_call(rng, kw):
    """Two devices of different lengths in one log == each tracked alone (EKF, NLOS, bank)."""
    m1, _ = _log(rng, T=60)
    m2, _ = _nlos_log(rng, T=60)
    m2 = m2[m2.time_s < 45].assign(ue="1", time_s=lambda d: d.time_s + 0.5)
    both = pd.concat([m1, m2], ignore_index=True)
    joint = track(both, STATIONS, **kw)
    assert list(joint.groupby("ue").size()) == [60, 45]
    for ue, alone in (("0", m1), ("1", m2)):
        got = joint[joint.ue == ue].reset_index(drop=True)
        want = track(alone, STATIONS, **kw)
        np.testing.assert_allclose(got[["x_m", "y_m"]], want[["x_m", "y_m"]], atol=1e-8)


def test_status_marks_epochs_without_usable_rows(rng):
    meas, _ = _log(rng)
    meas.loc[meas.time_s == 30, "value"] = np.nan
    aoa = meas[meas.time_s == 31].iloc[:1].assign(kind="aoa", value=0.3)  # only an unused kind
    meas = pd.concat([meas[meas.time_s != 31], aoa], ignore_index=True)
    for kw in ({}, {"error_model": MODEL, "nlos_stay": 0.9}):
        df = track(meas, STATIONS, **kw)
        assert len(df) == 60
        assert df.loc[df.time_s.isin([30, 31]), "status"].tolist() == ["predicted"] * 2
        assert np.isfinite(df[["x_m", "y_m"]]).all().all()
    bank = track(meas, STATIONS, method="filter-bank")
    assert bank.loc[bank.time_s.isin([30, 31]), "status"].tolist() == ["predicted"] * 2
    assert {"x_alt_m", "y_alt_m", "weight_alt"} <= set(bank.columns)
    assert bank["weight_alt"].between(0.0, 0.5 + 1e-9).all()


def test_tracking_bad_input(rng, tmp_path, capsys):
    meas, _ = _log(rng, T=12)
    serving_only = {"groups": {"serving": MODEL["groups"]["serving"]}}
    with pytest.raises(InputError, match=r"no density for the toa \(neighbour role\) rows"):
        track(meas, STATIONS, error_model=serving_only)
    with pytest.raises(InputError, match="dim 1"):
        track(meas, STATIONS, error_model={"dim": 2, "weights": [1.0], "means": [[0, 0]],
                                           "covariances": [np.eye(2).tolist()]})
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(InputError, match="nlos_stay"):
            track(meas, STATIONS, error_model=MODEL, nlos_stay=bad)
    one = STATIONS.iloc[:1]
    with pytest.raises(InputError, match="at least two stations"):
        track(meas[meas.station == "A"].assign(ref_station=""), one, method="filter-bank")
    with pytest.raises(InputError, match="both roles"):
        track(meas, STATIONS, method="filter-bank", error_model=serving_only)
    mp, sp = tmp_path / "m.csv", tmp_path / "s.csv"
    meas.to_csv(mp, index=False)
    STATIONS.to_csv(sp, index=False)
    out = tmp_path / "t.csv"
    out.write_text("earlier\n")
    fit = tmp_path / "fit.json"
    fit.write_text(__import__("json").dumps(serving_only))
    for extra in (["--nlos-stay", "1.5"], ["--error-model", str(fit)]):
        rc = main(["track", str(mp), "--stations", str(sp), "--out", str(out), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert out.read_text() == "earlier\n"


def _nlos_files(rng, tmp_path):
    """The NLOS log, the stations and MODEL written as m.csv, s.csv and fit.json."""
    import json

    meas, _ = _nlos_log(rng)
    mp, sp, fit = tmp_path / "m.csv", tmp_path / "s.csv", tmp_path / "fit.json"
    meas.to_csv(mp, index=False)
    STATIONS.to_csv(sp, index=False)
    fit.write_text(json.dumps(MODEL))
    return mp, sp, fit


def test_cli_nlos_track_with_smoothing(rng, tmp_path, capsys):
    mp, sp, fit = _nlos_files(rng, tmp_path)
    out = tmp_path / "t.parquet"
    rc = main(["track", str(mp), "--stations", str(sp), "--error-model", str(fit), "--smooth",
               "--out", str(out)])
    assert rc == 0 and "smoothed 95 %" in capsys.readouterr().out
    table = pd.read_parquet(out)
    assert {"x_smooth_m", "y_smooth_m", "status", "num_nlos"} <= set(table.columns)


def test_cli_filter_bank_with_error_model(rng, tmp_path, capsys):
    mp, sp, fit = _nlos_files(rng, tmp_path)
    out = tmp_path / "b.csv"
    rc = main(["track", str(mp), "--stations", str(sp), "--method", "filter-bank",
               "--error-model", str(fit), "--smooth", "--out", str(out)])
    assert rc == 0 and "after state selection" in capsys.readouterr().out
    table = pd.read_csv(out)
    assert {"x_smooth_m", "x_alt_m", "weight_alt", "status"} <= set(table.columns)
    assert table["weight_alt"].between(0, 1).all()
