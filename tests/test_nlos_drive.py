"""Persistent-NLOS drives (models/nlos_drive.py) and the tracking-nlos study's log and outputs."""

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from toapos.models.nlos_drive import NlosDriveConfig, simulate_nlos_drive


def test_link_states_follow_the_two_state_chain():
    cfg = NlosDriveConfig(duration_s=4000.0, p_enter=0.05, p_exit=0.2)
    d = simulate_nlos_drive(cfg, 1)
    s = d.nlos  # (T, S)
    n = s.size
    share = cfg.p_enter / (cfg.p_enter + cfg.p_exit)
    # the chains start stationary: the NLOS share is binomial-like with correlation time
    # 1 / (p_enter + p_exit) = 4 epochs, so allow 5 sd of the effective sample
    n_eff = n / (2 / (cfg.p_enter + cfg.p_exit))
    assert abs(s.mean() - share) < 5 * np.sqrt(share * (1 - share) / n_eff)
    prev, nxt = s[:-1], s[1:]
    leave = nxt[prev].mean()  # P(NLOS -> LOS) estimate is 1 - this
    enter = nxt[~prev].mean()
    assert abs((1 - leave) - cfg.p_exit) < 5 * np.sqrt(cfg.p_exit * (1 - cfg.p_exit) / prev.sum())
    assert abs(enter - cfg.p_enter) < 5 * np.sqrt(cfg.p_enter * (1 - cfg.p_enter)
                                                  / (~prev).sum())


def test_los_and_nlos_errors_have_the_stated_laws():
    cfg = NlosDriveConfig(duration_s=3000.0, sigma_los_m=4.0, nlos_shift_m=10.0,
                          nlos_scale_m=30.0)
    d = simulate_nlos_drive(cfg, 2)
    los, nl = d.e_dl[~d.nlos], d.e_dl[d.nlos]
    assert abs(los.std() - 4.0) < 5 * 4.0 / np.sqrt(2 * los.size)
    assert abs(los.mean()) < 5 * 4.0 / np.sqrt(los.size)
    # NLOS: shift + Exp(30) + N(0, 4^2): mean 40, variance 30^2 + 4^2
    sd = np.sqrt(30.0**2 + 16.0)
    assert abs(nl.mean() - 40.0) < 5 * sd / np.sqrt(nl.size)
    # a clean LOS drive is the same route and the same LOS noise
    clean = simulate_nlos_drive(dataclasses.replace(cfg, nlos=False), 2)
    np.testing.assert_array_equal(clean.position, d.position)
    np.testing.assert_array_equal(clean.e_dl[~d.nlos], d.e_dl[~d.nlos])
    assert not clean.nlos.any()


@pytest.mark.parametrize("route", ["random", "baselines"])
def test_route_speed_heard_set_and_serving(route):
    cfg = NlosDriveConfig(route=route, duration_s=300.0, speed_mps=12.0, max_links=4)
    d = simulate_nlos_drive(cfg, 3)
    step = np.linalg.norm(np.diff(d.position, axis=0), axis=1)
    np.testing.assert_allclose(np.median(step), 12.0 * cfg.period_s, rtol=1e-6)
    assert (d.heard.sum(axis=1) == 4).all()
    np.testing.assert_array_equal(d.serving, np.argmin(d.ranges, axis=1))
    np.testing.assert_allclose(d.ranges, np.linalg.norm(
        d.position[:, None] - d.stations[None], axis=-1))


def test_drive_log_errors_are_the_simulated_ones():
    from toapos.analysis.studies.tracking_nlos import drive_log
    from toapos.io import errors_from_log

    cfg = NlosDriveConfig(duration_s=30.0)
    drives = [simulate_nlos_drive(cfg, s) for s in (4, 5)]
    err = errors_from_log(drive_log(drives))
    for u, d in enumerate(drives):
        e = err[err["ue"].astype(str) == str(u)]
        k = np.rint(e["time_s"].to_numpy(float) / cfg.period_s).astype(int)
        i = e["station"].str.slice(1).astype(int).to_numpy()  # station names S0, S1, ...
        s = d.serving[k]
        r = e["ref_station"].fillna("").astype(str)
        want = np.where(e["kind"] == "toa", d.e_dl[k, i],
                        np.where(e["kind"] == "tof", d.e_dl[k, i] + d.e_ul[k, i],
                                 d.e_dl[k, i] - d.e_dl[k, s]))
        np.testing.assert_allclose(e["error_m"].to_numpy(float), want, atol=1e-6)
        assert (r[e["kind"] == "tdoa"].str.slice(1).astype(int).to_numpy()
                == s[(e["kind"] == "tdoa").to_numpy()]).all()


@pytest.mark.slow
def test_study_writes_consistent_tables_and_figures(tmp_path, check_png):
    from toapos.analysis.studies.tracking_nlos import TrackingNlosConfig, run, write

    short = NlosDriveConfig(duration_s=40.0)
    cfg = TrackingNlosConfig(runs=1, train_duration_s=400.0, all_stations=short,
                             two_stations=dataclasses.replace(short, route="baselines"),
                             nlos_stay=0.9)
    res = run(cfg)
    out = tmp_path / "study"
    write(res, out)
    summary = pd.read_csv(out / "summary.csv")
    ekf = pd.read_csv(out / "all_nlos_aware_ekf.csv")
    row = summary[(summary["part"] == "all") & (summary["filter"] == "NLOS-aware EKF")].iloc[0]
    np.testing.assert_allclose(row["median_m"], np.median(ekf["error_m"].dropna()), rtol=1e-9)
    gauss = summary[(summary["part"] == "all") & (summary["filter"] == "Gaussian EKF")].iloc[0]
    np.testing.assert_allclose(row["p95_ratio"], row["p95_m"] / gauss["p95_m"], rtol=1e-12)
    report = (out / "report.md").read_text()
    for name in ("cdf_all", "cdf_two", "rmse_all", "rmse_two", "map_all", "map_two"):
        assert f"figures/{name}.png" in report
        check_png(out / "figures" / f"{name}.png")
    config = json.loads((out / "config.json").read_text())
    assert config["nlos_stay"] == 0.9 and config["all_stations"]["duration_s"] == 40.0
    # the bound is finite, positive and no larger than the first epoch's prior
    assert np.all(np.isfinite(res.bounds["all"])) and np.all(res.bounds["all"] > 0)
    assert res.bounds["all"][0] <= np.sqrt(2) * 10.0
