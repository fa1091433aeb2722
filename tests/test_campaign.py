"""Campaign simulator: determinism, geometry, exact error composition (eq. 5.2), statistical
sanity of every error component and of the NLOS frequencies, and the noise-free error path."""

import dataclasses
import json
import math

import numpy as np
import pytest

from toapos.analysis.campaign import (
    FILES,
    campaign_from_meta,
    campaign_labels,
    campaign_tables,
    write_campaign,
)
from toapos.cli import main
from toapos.models.campaign import (
    LOS,
    MULTIPATH,
    NLOS,
    CampaignConfig,
    NlosZone,
    nlos_probability,
    simulate_campaign,
)

CFG = CampaignConfig()


@pytest.fixture(scope="module")
def camp():
    return simulate_campaign(CFG, seed=0)


@pytest.fixture(scope="module")
def many():
    """Eight independent default campaigns (~26 000 link draws per direction)."""
    return [simulate_campaign(CFG, seed=s) for s in range(100, 108)]


def _bytes(d):
    return {name: (d / name).read_bytes() for name in FILES}


# ----------------------------------------------------------------------------------------------
# determinism and files
# ----------------------------------------------------------------------------------------------


def test_same_seed_same_bytes_different_seed_different(tmp_path):
    write_campaign(simulate_campaign(CFG, 5), tmp_path / "a")
    write_campaign(simulate_campaign(CFG, 5), tmp_path / "b")
    write_campaign(simulate_campaign(CFG, 6), tmp_path / "c")
    a, b, c = (_bytes(tmp_path / x) for x in "abc")
    assert a == b
    assert a["measurements.csv"] != c["measurements.csv"]
    assert a["stations.csv"] == c["stations.csv"]  # the sites do not depend on the seed
    assert json.loads(a["meta.json"])["seed"] == 5 and json.loads(c["meta.json"])["seed"] == 6


def test_cli_writes_the_library_bytes_and_meta_holds_every_parameter(tmp_path, camp):
    out = tmp_path / "new" / "dir"
    assert main(["simulate", "campaign", "--out", str(out), "--seed", "0", "--quiet"]) == 0
    write_campaign(camp, tmp_path / "lib")
    assert _bytes(out) == _bytes(tmp_path / "lib")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["seed"] == 0 and meta["toapos_version"]
    assert CampaignConfig.from_dict(meta["config"]) == CFG
    again = campaign_from_meta(meta)
    np.testing.assert_array_equal(again.link_label, camp.link_label)
    np.testing.assert_array_equal(again.measurements.value_m, camp.measurements.value_m)


def test_cli_bad_options_exit_2_and_keep_existing_outputs(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["simulate", "campaign", "--out", str(out), "--seed", "1", "--quiet"]) == 0
    before = _bytes(out)
    for argv, needle in (
        (["--duration-s", "-5"], "--duration-s"),
        (["--duration-s", "10.5"], "whole number of report periods"),
        (["--seed", "-1"], "--seed"),
        (["--duration-s", "1e9"], "at most 1 000 000 reports"),
        (["--duration-s", "nan"], "--duration-s"),
    ):
        capsys.readouterr()
        assert main(["simulate", "campaign", "--out", str(out), "--quiet", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and "\n" not in err and "Traceback" not in err
    assert _bytes(out) == before
    afile = out / "meta.json"
    assert main(["simulate", "campaign", "--out", str(afile), "--quiet"]) == 2
    assert "expected a directory" in capsys.readouterr().err
    assert _bytes(out) == before


def test_a_failed_write_leaves_the_earlier_campaign(tmp_path, camp, monkeypatch):
    write_campaign(camp, tmp_path)
    before = _bytes(tmp_path)
    other = simulate_campaign(CFG, 9)

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr("toapos.analysis.campaign.campaign_meta", boom)
    with pytest.raises(RuntimeError):
        write_campaign(other, tmp_path)
    assert _bytes(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(FILES)


def test_config_validation():
    with pytest.raises(ValueError, match="unknown stations"):
        dataclasses.replace(CFG, zones=(NlosZone("z", 0, 1, 0, 1, 0.5, ("S9",)),))
    with pytest.raises(ValueError, match="whole number"):
        dataclasses.replace(CFG, duration_s=10.5)
    with pytest.raises(ValueError, match="closed loop"):
        dataclasses.replace(CFG, route=((0.0, 0.0), (10.0, 0.0)))
    with pytest.raises(ValueError, match="probability"):
        dataclasses.replace(CFG, multipath_probability=1.5)
    with pytest.raises(ValueError, match="seed"):
        simulate_campaign(CFG, -1)


# ----------------------------------------------------------------------------------------------
# geometry and drive
# ----------------------------------------------------------------------------------------------


def test_sites_epochs_and_serving_station(camp):
    xy = camp.station_xy
    isd = [math.dist(xy[i], xy[j]) for i in range(3) for j in range(i + 1, 3)]
    assert all(350.0 <= d <= 600.0 for d in isd)
    assert max(isd) - min(isd) > 20.0  # not equilateral
    assert camp.station_ids == ("S1", "S2", "S3")
    assert len(camp.time_s) == 1080 and camp.time_s[-1] == 1079.0
    np.testing.assert_array_equal(np.diff(camp.time_s), 1.0)
    r = np.hypot(camp.position[:, None, 0] - xy[None, :, 0],
                 camp.position[:, None, 1] - xy[None, :, 1])
    np.testing.assert_allclose(camp.ranges, r, rtol=0, atol=1e-9)
    assert np.all(r[np.arange(1080), camp.serving] <= r.min(axis=1))
    assert len(set(camp.serving.tolist())) == 3  # the drive visits every cell


def test_drive_is_street_like_at_urban_speeds(camp):
    kmh = camp.speed_mps * 3.6
    assert kmh.max() <= CFG.drive.cruise_speed_kmh[1] + 1e-9
    moving = kmh > 1.0
    assert 15.0 <= kmh[moving].mean() <= 50.0
    assert 0.02 < np.mean(kmh < 0.5) < 0.4  # stops at lights, but mostly moving
    # the step length agrees with the speeds (bounded acceleration, no teleporting)
    step = np.linalg.norm(np.diff(camp.position, axis=0), axis=1)
    assert step.max() <= CFG.drive.cruise_speed_kmh[1] / 3.6 + 1e-3
    np.testing.assert_allclose(step.sum(), camp.travelled_m[-1], rtol=0.01)
    # every position lies on a street of the route
    route = np.asarray(CFG.route)
    a, b = route[:-1], route[1:]
    p = camp.position[:, None, :]
    u = np.clip(np.sum((p - a) * (b - a), -1) / np.sum((b - a) ** 2, -1), 0, 1)
    off = np.linalg.norm(p - (a + u[..., None] * (b - a)), axis=-1).min(axis=1)
    assert off.max() < 1e-3
    # it turns: the heading takes at least the four grid directions
    heading = np.degrees(np.arctan2(camp.velocity[moving, 1], camp.velocity[moving, 0]))
    assert {0, 90, 180, 270} <= set((np.round(heading).astype(int) % 360).tolist())
    # and it passes the problem area
    x, y = camp.position.T
    assert np.sum((x >= 500) & (x <= 600) & (y >= 400) & (y <= 500)) >= 20


def test_noise_free_has_the_same_drive_and_zero_errors():
    noisy = simulate_campaign(CFG, 3)
    clean = simulate_campaign(dataclasses.replace(CFG, noise_free=True), 3)
    np.testing.assert_array_equal(clean.position, noisy.position)
    assert np.all(clean.measurements.error_m == 0.0)
    assert np.all(clean.link_label == LOS)
    np.testing.assert_array_equal(clean.measurements.value_m, noisy.measurements.true_value_m)


# ----------------------------------------------------------------------------------------------
# measurement rows: exactly eqs. 2.3, 5.2a, 5.2b
# ----------------------------------------------------------------------------------------------


def test_rows_compose_link_errors_as_eq_5_2(camp):
    m = camp.measurements
    t, i, j = m.epoch, m.station, m.ref_station
    r, dl, ul, lab = camp.ranges, camp.error_dl, camp.error_ul, camp.link_label
    toa, tof, tdoa = (m.kind == k for k in ("toa", "tof", "tdoa"))
    assert (toa.sum(), tof.sum(), tdoa.sum()) == (3 * 1080, 1080, 2 * 1080)
    np.testing.assert_array_equal(i[tof], camp.serving)
    np.testing.assert_array_equal(j[tdoa], np.repeat(camp.serving, 2))
    assert np.all(i[tdoa] != j[tdoa]) and np.all(j[~tdoa] == -1)
    np.testing.assert_allclose(m.value_m[toa], r[t[toa], i[toa]] + dl[t[toa], i[toa]], atol=1e-12)
    np.testing.assert_allclose(
        m.value_m[tof], 2 * r[t[tof], i[tof]] + dl[t[tof], i[tof]] + ul[t[tof], i[tof]],
        atol=1e-12)
    np.testing.assert_allclose(
        m.value_m[tdoa], r[t[tdoa], i[tdoa]] - r[t[tdoa], j[tdoa]]
        + dl[t[tdoa], i[tdoa]] - dl[t[tdoa], j[tdoa]], atol=1e-12)
    np.testing.assert_allclose(m.value_m - m.true_value_m, m.error_m, atol=1e-12)
    np.testing.assert_array_equal(m.label[tdoa], np.maximum(lab[t[tdoa], i[tdoa]],
                                                            lab[t[tdoa], j[tdoa]]))
    np.testing.assert_array_equal(m.label[~tdoa], lab[t[~tdoa], i[~tdoa]])


def test_tables_follow_the_v1_format(camp):
    meas, st = campaign_tables(camp)
    assert list(meas.columns) == ["time_s", "kind", "station", "ref_station", "value", "unit",
                                  "ue", "snr_db", "true_x_m", "true_y_m", "los"]
    assert list(st.columns) == ["station", "x_m", "y_m", "site", "height_m"]
    assert set(meas["unit"]) == {"m"} and set(meas["kind"]) == {"toa", "tof", "tdoa"}
    assert (meas["ref_station"] != "").sum() == 2160
    np.testing.assert_array_equal(meas["los"].to_numpy(), camp.measurements.label == LOS)
    assert np.isfinite(meas["snr_db"]).all() and meas["snr_db"].max() <= CFG.snr.snr_max_db
    labels = campaign_labels(camp)
    assert set(labels["label"]) == {"los", "multipath", "nlos"}
    assert (labels["label"] == "los").to_numpy().tolist() == meas["los"].tolist()


# ----------------------------------------------------------------------------------------------
# statistics: every component against the generator (4 Monte Carlo standard errors)
# ----------------------------------------------------------------------------------------------


def _check_moments(x, mean, var, kurt_excess_cumulant):
    """Sample mean and variance within 4 standard errors of the exact values.

    se(mean) = sqrt(var / n); se(var) = sqrt((mu4 - var^2) / n), mu4 = kappa4 + 3 var^2.
    """
    n = len(x)
    assert n > 300
    assert abs(x.mean() - mean) <= 4 * math.sqrt(var / n), (x.mean(), mean)
    mu4 = kurt_excess_cumulant + 3 * var**2
    assert abs(x.var(ddof=1) - var) <= 4 * math.sqrt((mu4 - var**2) / n), (x.var(), var)


@pytest.mark.parametrize("direction", ["downlink", "uplink"])
def test_error_components_match_the_generator(many, direction):
    model = getattr(CFG, direction)
    attr = "error_dl" if direction == "downlink" else "error_ul"
    err = np.concatenate([getattr(c, attr).ravel() for c in many])
    lab = np.concatenate([c.link_label.ravel() for c in many])
    moments = model.moments()
    _check_moments(err[lab == LOS], *moments["los"], 0.0)
    _check_moments(err[lab == MULTIPATH], *moments["multipath"], 0.0)
    _check_moments(err[lab == NLOS], *moments["nlos"], 6 * model.nlos_scale_m**4)
    # the NLOS excess is positive before the Gaussian noise: few values below the shift - 4 sd
    assert np.mean(err[lab == NLOS] < model.nlos_shift_m - 4 * model.nlos_sd_m) < 1e-3


@pytest.mark.parametrize("direction", ["downlink", "uplink"])
def test_error_components_have_the_documented_distributions(many, direction):
    """KS against an independent implementation of each component's law (scipy.stats):
    los N(0, sd^2), multipath N(mu, sd^2), nlos = shift + Exp(scale) + N(0, sd^2), which is
    scipy's exponnorm(K = scale / sd, loc = shift, scale = sd)."""
    from scipy import stats

    model = getattr(CFG, direction)
    attr = "error_dl" if direction == "downlink" else "error_ul"
    err = np.concatenate([getattr(c, attr).ravel() for c in many])
    lab = np.concatenate([c.link_label.ravel() for c in many])
    laws = {
        LOS: stats.norm(0.0, model.los_sd_m),
        MULTIPATH: stats.norm(model.multipath_mean_m, model.multipath_sd_m),
        NLOS: stats.exponnorm(model.nlos_scale_m / model.nlos_sd_m, loc=model.nlos_shift_m,
                              scale=model.nlos_sd_m),
    }
    for code, law in laws.items():
        assert stats.kstest(err[lab == code], law.cdf).pvalue > 1e-3
    # and the NLOS law is not a Gaussian of the same mean and variance
    mean, var = model.moments()["nlos"]
    assert stats.kstest(err[lab == NLOS], stats.norm(mean, math.sqrt(var)).cdf).pvalue < 1e-6


def test_tof_errors_have_the_summed_moments(many):
    """TOF error = e_dl + e_ul (independent given the label): means and variances add."""
    tof = np.concatenate([c.measurements.error_m[c.measurements.kind == "tof"] for c in many])
    lab = np.concatenate([c.measurements.label[c.measurements.kind == "tof"] for c in many])
    dl, ul = CFG.downlink.moments(), CFG.uplink.moments()
    for code, name in ((LOS, "los"), (NLOS, "nlos")):
        mean = dl[name][0] + ul[name][0]
        var = dl[name][1] + ul[name][1]
        k4 = 0.0 if name == "los" else 6 * (CFG.downlink.nlos_scale_m**4
                                           + CFG.uplink.nlos_scale_m**4)
        _check_moments(tof[lab == code], mean, var, k4)


def _binomial_check(hits, p):
    """Count of a Poisson-binomial within 4 standard deviations of its mean."""
    assert len(p) > 100
    assert abs(hits.sum() - p.sum()) <= 4 * math.sqrt(np.sum(p * (1 - p))), (hits.sum(), p.sum())


def test_nlos_frequency_in_and_out_of_zones(many):
    nlos = np.concatenate([(c.link_label == NLOS).ravel() for c in many])
    p = np.concatenate([c.nlos_probability.ravel() for c in many])
    zone = np.concatenate([c.in_zone.ravel() for c in many])
    _binomial_check(nlos[zone], p[zone])
    _binomial_check(nlos[~zone], p[~zone])
    # the problem area alone, where every station is blocked with probability 0.9
    pos = np.concatenate([np.repeat(c.position, 3, axis=0) for c in many])
    area = (pos[:, 0] >= 500) & (pos[:, 0] <= 600) & (pos[:, 1] >= 400) & (pos[:, 1] <= 500)
    np.testing.assert_allclose(p[area], 0.9)
    _binomial_check(nlos[area], p[area])
    # multipath among the non-NLOS links: Binomial(n, p_mp)
    mp = np.concatenate([(c.link_label == MULTIPATH).ravel() for c in many])
    rest = ~nlos
    _binomial_check(mp[rest], np.full(rest.sum(), CFG.multipath_probability))


def test_nlos_probability_law():
    stations = np.array([[s.x_m, s.y_m] for s in CFG.stations])
    pos = np.array([[550.0, 450.0], [300.0, 150.0], [0.0, 500.0]])
    r = np.hypot(pos[:, None, 0] - stations[None, :, 0], pos[:, None, 1] - stations[None, :, 1])
    p = nlos_probability(CFG, pos, r)
    law = 0.03 + 0.37 * np.minimum(r / 800.0, 1.0)
    np.testing.assert_allclose(p[0], 0.9)                 # problem area, every station
    np.testing.assert_allclose(p[1], law[1])              # no zone
    np.testing.assert_allclose(p[2], [0.8, law[2, 1], law[2, 2]])  # west avenue blocks S1 only


# ----------------------------------------------------------------------------------------------
# the error path: noise-free campaign -> field log -> errors_from_log == 0
# ----------------------------------------------------------------------------------------------


def test_noise_free_campaign_gives_zero_errors_through_the_reader(tmp_path):
    from toapos.io import errors_from_log, read_log

    assert main(["simulate", "campaign", "--out", str(tmp_path), "--seed", "4", "--noise-free",
                 "--quiet"]) == 0
    log = read_log(tmp_path / "measurements.csv", tmp_path / "stations.csv")
    err = errors_from_log(log)
    assert len(err) == 6480
    assert np.abs(err["error_m"].to_numpy()).max() <= 1e-6
    assert err["los"].all()
    serving = err[err["kind"] == "tof"]
    assert (serving["role"] == "serving").all()


def test_read_back_log_matches_the_campaign(tmp_path, camp):
    from toapos.io import errors_from_log, read_log

    write_campaign(camp, tmp_path)
    log = read_log(tmp_path / "measurements.csv", tmp_path / "stations.csv")
    m = camp.measurements
    np.testing.assert_allclose(log.measurements["value"], m.value_m, atol=5e-7, rtol=0)
    np.testing.assert_array_equal(log.measurements[["true_x_m", "true_y_m"]].to_numpy(),
                                  camp.position[m.epoch])
    err = errors_from_log(log)
    np.testing.assert_allclose(err["error_m"], m.error_m, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(err["los"].to_numpy(dtype=bool), m.label == LOS)


# ----------------------------------------------------------------------------------------------
# the demo's errors section
# ----------------------------------------------------------------------------------------------


def test_errors_section_statistics_and_figures(tmp_path, check_png):
    from toapos.analysis.demo import DemoContext
    from toapos.analysis.demo_sections.errors import add_section, error_statistics
    from toapos.analysis.report import Report
    from toapos.io import errors_from_log, read_log

    short = simulate_campaign(dataclasses.replace(CFG, duration_s=240.0), 2)
    paths = write_campaign(short, tmp_path / "campaign")
    log = read_log(paths["measurements.csv"], paths["stations.csv"])
    meta = json.loads(paths["meta.json"].read_text())
    errors = errors_from_log(log)
    ctx = DemoContext(out_dir=tmp_path, seed=0, quiet=True, log=log, meta=meta, errors=errors)
    report = Report(tmp_path, "t")
    add_section(report, ctx)
    text = report.render()
    assert "## Measurement errors" in text and "nlos_share" in text
    for name in ("errors_histograms", "drive_map"):
        png = tmp_path / "figures" / f"{name}.png"
        check_png(png)
    # the table against a direct computation from the campaign arrays
    stats = ctx.shared["error_statistics"].set_index(["role", "kind"])
    m = short.measurements
    serving_toa = (m.kind == "toa") & (m.station == np.repeat(short.serving, 6))
    x = m.error_m[serving_toa]
    row = stats.loc[("serving", "toa")]
    assert row["count"] == serving_toa.sum()
    np.testing.assert_allclose([row["mean_m"], row["sd_m"], row["median_m"], row["p90_m"]],
                               [x.mean(), x.std(ddof=1), np.median(x), np.quantile(x, 0.9)],
                               atol=1e-6)
    np.testing.assert_allclose(row["nlos_share"], np.mean(m.label[serving_toa] == NLOS))
    np.testing.assert_allclose(row["non_los_share"], np.mean(m.label[serving_toa] != LOS))
    # without meta the section falls back to the los column
    plain = error_statistics(errors)
    assert "nlos_share" not in plain.columns
    np.testing.assert_allclose(plain["non_los_share"], ctx.shared["error_statistics"][
        "non_los_share"])


def test_los_epochs_have_the_covariance_of_eq_5_3(many):
    """All links LOS: (tof, tdoa_a, tdoa_b) ~ N(0, R) with R from eq. 5.3 extended to two
    neighbours: var tof = s_dl^2 + s_ul^2, cov(tof, tdoa) = -s_dl^2, var tdoa = 2 s_dl^2,
    cov(tdoa_a, tdoa_b) = s_dl^2 (the shared serving link)."""
    rows = []
    for c in many:
        m = c.measurements
        err = m.error_m.reshape(-1, 6)
        all_los = np.all(c.link_label == LOS, axis=1)
        rows.append(err[all_los][:, [0, 4, 5]])
    x = np.concatenate(rows)
    n = len(x)
    assert n > 500
    sdl, sul = CFG.downlink.los_sd_m ** 2, CFG.uplink.los_sd_m ** 2
    R = np.array([[sdl + sul, -sdl, -sdl], [-sdl, 2 * sdl, sdl], [-sdl, sdl, 2 * sdl]])
    S = np.cov(x, rowvar=False)
    # se of a Gaussian sample covariance: sqrt((R_ii R_jj + R_ij^2) / n)
    se = np.sqrt((np.outer(np.diag(R), np.diag(R)) + R**2) / n)
    assert np.all(np.abs(S - R) <= 4 * se), (S, R)
    assert np.all(np.abs(x.mean(axis=0)) <= 4 * np.sqrt(np.diag(R) / n))


def test_other_layouts_and_periods():
    """Two stations without zones, and the thesis's filter period T = 5 s (216 epochs)."""
    two = simulate_campaign(dataclasses.replace(CFG, stations=CFG.stations[:2], zones=(),
                                                duration_s=60.0), 1)
    assert two.measurements.kind[:4].tolist() == ["tof", "toa", "toa", "tdoa"]
    assert len(two.measurements.value_m) == 60 * 4 and not two.in_zone.any()
    slow = simulate_campaign(dataclasses.replace(CFG, report_period_s=5.0), 1)
    assert len(slow.time_s) == 216 and slow.time_s[-1] == 1075.0
    assert slow.speed_mps.max() * 3.6 <= CFG.drive.cruise_speed_kmh[1] + 1e-9
