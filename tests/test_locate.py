"""toapos.locate and epochs_from_log on small synthetic field logs; the CLI verb."""

import json

import jax
import numpy as np
import pandas as pd
import pytest

from toapos.analysis import locate as loc
from toapos.analysis.error_models import row_densities
from toapos.cli import main
from toapos.io import InputError, log_from_frames
from toapos.models import measurements as mm

ST = pd.DataFrame({"station": ["A", "B", "C", "D"], "x_m": [0.0, 900.0, 400.0, -300.0],
                   "y_m": [0.0, 100.0, 800.0, 600.0]})
TRUTHS = np.array([[100.0, 150.0], [300.0, 300.0], [500.0, 200.0], [0.0, 400.0], [200.0, 600.0]])


def _log(truths=TRUTHS, noise=None, rng=None, collinear_epoch=False):
    """Noise-free (or noisy) toa to every station, tof to the nearest, tdoa vs the nearest."""
    xy = ST[["x_m", "y_m"]].to_numpy()
    rows = []
    for t, p in enumerate(truths):
        r = np.hypot(*(p - xy).T)
        s = int(np.argmin(r))
        e = (lambda: 0.0) if noise is None else (lambda: float(noise * rng.standard_normal()))
        rows.append(("tof", ST.station[s], "", 2 * r[s] + e(), t, p))
        for i in range(4):
            rows.append(("toa", ST.station[i], "", r[i] + e(), t, p))
        for i in range(4):
            if i != s:
                rows.append(("tdoa", ST.station[i], ST.station[s], r[i] - r[s] + e(), t, p))
    if collinear_epoch:  # only two stations: mirror-ambiguous
        p = np.array([200.0, 300.0])
        r = np.hypot(*(p - xy).T)
        rows += [("toa", "A", "", r[0], 99, p), ("toa", "B", "", r[1], 99, p)]
    m = pd.DataFrame({
        "time_s": [float(r[4]) for r in rows], "kind": [r[0] for r in rows],
        "station": [r[1] for r in rows], "ref_station": [r[2] for r in rows],
        "value": [r[3] for r in rows], "true_x_m": [r[5][0] for r in rows],
        "true_y_m": [r[5][1] for r in rows],
    })
    return log_from_frames(m, ST)


def test_epochs_from_log_arrays_and_exact_model():
    log = _log(collinear_epoch=True)
    ep = loc.epochs_from_log(log, kinds=["toa", "tof", "tdoa"])
    assert ep.y.shape == (6, 8) and ep.spec.kind.shape == (6, 8)
    np.testing.assert_array_equal(ep.num_measurements, [8, 8, 8, 8, 8, 2])
    assert not bool(ep.spec.mask[5, 2:].any())
    # noise-free values equal the stacked model at the truth
    h = jax.vmap(mm.predict)(np.asarray(ep.truth), ep.spec)
    np.testing.assert_allclose(np.where(ep.spec.mask, h, 0.0), ep.y, atol=1e-9)
    # serving = tof station; role of rows
    xy = ST[["x_m", "y_m"]].to_numpy()
    near = [int(np.argmin(np.hypot(*(p - xy).T))) for p in TRUTHS]
    np.testing.assert_array_equal(ep.serving[:5], near)
    assert ep.serving[5] == 0  # no tof/tdoa: nearest to the truth (A)
    assert ep.serving_row[0].sum() == 2  # the tof and the serving toa
    np.testing.assert_array_equal(ep.station_ids, ["A", "B", "C", "D"])


def test_default_kinds_skip_tdoa_when_toa_present():
    ep = loc.epochs_from_log(_log())
    kinds = set(np.asarray(ep.spec.kind)[np.asarray(ep.spec.mask)].tolist())
    assert kinds == {mm.TOA, mm.TOF}
    ep2 = loc.epochs_from_log(_log(), kinds=["tdoa"])
    assert set(np.asarray(ep2.spec.kind)[np.asarray(ep2.spec.mask)].tolist()) == {mm.TDOA}


@pytest.mark.parametrize("estimator", [
    "wls", "gn", "ml",
    pytest.param("dgn", marks=pytest.mark.slow), pytest.param("sd", marks=pytest.mark.slow),
])
def test_locate_noise_free_exact(estimator):
    out = loc.locate(_log(collinear_epoch=True), estimator=estimator)
    assert list(out.columns[:11]) == ["ue", "time_s", "x_m", "y_m", "cov_xx", "cov_xy", "cov_yy",
                                      "converged", "status", "iterations", "num_measurements"]
    good = out.iloc[:5]
    assert good.converged.all()
    np.testing.assert_allclose(good[["x_m", "y_m"]], TRUTHS, atol=1e-3)
    assert (good.error_m < 1e-3).all()
    assert out.status.iloc[5] in ("collinear", "too_few") and not out.converged.iloc[5]
    assert (good.cov_xx > 0).all() and (good.cov_yy > 0).all()


def test_locate_tdoa_only():
    out = loc.locate(_log(), estimator="gn", kinds=["tdoa"])
    np.testing.assert_allclose(out[["x_m", "y_m"]], TRUTHS, atol=1e-3)


@pytest.mark.slow
def test_locate_ml_with_grouped_error_model():
    model = {"groups": {
        "serving": {"dim": 1, "weights": [0.7, 0.3], "means": [[0.0], [0.0]],
                    "covariances": [[[25.0]]] * 2},
        "neighbour": {"dim": 1, "weights": [0.6, 0.4], "means": [[0.0], [0.0]],
                      "covariances": [[[16.0]], [[400.0]]]},
    }}
    ml = loc.locate(_log(), estimator="ml", error_model=model)
    assert ml.converged.all()
    np.testing.assert_allclose(ml[["x_m", "y_m"]], TRUTHS, atol=1e-3)


def test_row_densities_roles_kinds_and_tdoa_difference():
    ep = loc.epochs_from_log(_log(), kinds=["toa", "tof", "tdoa"])
    g = loc.load_error_model({"groups": {
        "serving": {"weights": [1.0], "means": [2.0], "covariances": [4.0]},
        "neighbour": {"weights": [0.5, 0.5], "means": [0.0, 10.0], "covariances": [1.0, 9.0]}}})
    table, idx = row_densities(ep, g, loc.DEFAULT_SIGMA)
    w, mu, var = table.weights, table.means, table.variances
    kind = np.asarray(ep.spec.kind)
    tof_rows = idx[kind == mm.TOF]
    serving_toa = idx[(kind == mm.TOA) & ep.serving_row]
    assert np.all(mu[serving_toa, 0] == 2.0) and np.all(var[serving_toa, 0] == 4.0)
    # tof: round trip e_dl + e_ul, both from the serving density
    assert np.all(mu[tof_rows, 0] == 4.0) and np.all(var[tof_rows, 0] == 8.0)
    tdoa = idx[(kind == mm.TDOA) & np.asarray(ep.spec.mask)][0]
    # difference neighbour - serving: means {-2, 8}, variances {5, 13}
    live = w[tdoa] > 0
    np.testing.assert_allclose(np.sort(mu[tdoa][live]), [-2.0, 8.0])
    np.testing.assert_allclose(np.sort(var[tdoa][live]), [5.0, 13.0])
    np.testing.assert_allclose(w[tdoa].sum(), 1.0)


def test_error_model_and_option_errors(tmp_path):
    log = _log()
    with pytest.raises(InputError, match="needs --estimator ml"):
        loc.locate(log, estimator="gn", error_model={"weights": [1]})
    with pytest.raises(InputError, match="dim 1"):
        loc.load_error_model({"dim": 2, "weights": [1.0], "means": [[0, 0]],
                              "covariances": [np.eye(2).tolist()]})
    with pytest.raises(InputError, match="sum to 1"):
        loc.load_error_model({"dim": 1, "weights": [0.5], "means": [0.0], "covariances": [1.0]})
    with pytest.raises(InputError, match="missing key"):
        loc.load_error_model({"groups": {"serving": {"weights": [1.0]}}})
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(InputError, match="not valid JSON"):
        loc.load_error_model(bad)
    with pytest.raises(InputError, match="unknown estimator"):
        loc.locate(log, estimator="kalman")
    with pytest.raises(InputError, match="positive"):
        loc.locate(log, sigma={"toa": -1.0})
    with pytest.raises(InputError, match="neither kinds"):
        loc.locate(log, estimator="ml", error_model={"groups": {"x": {
            "dim": 1, "weights": [1.0], "means": [0.0], "covariances": [1.0]}}})


def test_cli_locate(tmp_path, capsys, rng, check_png):
    log = _log(noise=3.0, rng=rng)
    meas, sta = tmp_path / "m.csv", tmp_path / "s.csv"
    log.measurements.drop(columns=["row"]).to_csv(meas, index=False)
    ST.to_csv(sta, index=False)
    out = tmp_path / "pos.csv"
    png = tmp_path / "cdf.png"
    rc = main(["locate", str(meas), "--stations", str(sta), "--estimator", "gn",
               "--out", str(out), "--cdf-plot", str(png)])
    assert rc == 0
    err = capsys.readouterr().err
    assert "RMSE" in err and "95 %" in err
    table = pd.read_csv(out)
    assert len(table) == 5 and "error_m" in table.columns and table.converged.all()
    check_png(png)
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"dim": 2, "weights": [1.0], "means": [[0, 0]],
                               "covariances": [[[1, 0], [0, 1]]]}))
    rc = main(["locate", str(meas), "--stations", str(sta), "--estimator", "ml",
               "--error-model", str(fit), "--out", str(tmp_path / "p2.csv")])
    assert rc == 2 and "dim 1" in capsys.readouterr().err
    rc = main(["locate", str(meas), "--stations", str(sta), "--sigma", "toa:3",
               "--out", str(tmp_path / "p3.csv"), "--quiet"])
    assert rc == 2 and not (tmp_path / "p3.csv").exists()


def test_outlier_background_keeps_a_gross_outlier_from_dragging_the_fix(rng):
    """One TOA per epoch 3 km off: the background's tiny density makes ML ignore it.  (TOA and
    TOF rows: the shapes of the station-model test below, compiled once.)"""
    log = _log(noise=1.0, rng=rng)
    m = log.measurements.copy()
    first_toa = m[m.kind == "toa"].groupby("time_s").head(1).index
    m.loc[first_toa, "value"] += 3000.0
    log = log_from_frames(m.drop(columns=["row"]), ST)
    gauss = {"dim": 1, "weights": [0.7, 0.3], "means": [0.0, 5.0], "covariances": [1.0, 100.0]}
    robust = {**gauss, "outliers": {"weight": 0.02, "low": -5000.0, "high": 5000.0}}
    kinds = ["toa", "tof"]
    plain = loc.locate(log, estimator="ml", error_model=gauss, kinds=kinds)
    back = loc.locate(log, estimator="ml", error_model=robust, kinds=kinds)
    assert back.converged.all() and back.error_m.max() < 5.0
    assert plain.error_m.median() > 10 * back.error_m.median()
    # zero background weight is the plain mixture, exactly
    zero = {**gauss, "outliers": {"weight": 0.0, "low": -5000.0, "high": 5000.0}}
    np.testing.assert_allclose(loc.locate(log, estimator="ml", error_model=zero, kinds=kinds)
                               [["x_m", "y_m"]], plain[["x_m", "y_m"]], atol=1e-9)


def test_error_model_forms_and_bad_outliers():
    """fit.json dict == fitted-mixture object; malformed outlier entries are one-line errors."""
    from types import SimpleNamespace

    from toapos.models.noise import UniformBackground

    obj = SimpleNamespace(weights=np.array([0.6, 0.4]), means=np.array([[0.0], [9.0]]),
                          covariances=np.array([[[4.0]], [[50.0]]]),
                          background=UniformBackground(0.05, -100.0, 300.0))
    a = loc.load_error_model(obj)["all"]
    b = loc.load_error_model({"dim": 1, "weights": [0.6, 0.4], "means": [0.0, 9.0],
                              "covariances": [4.0, 50.0],
                              "outliers": {"weight": 0.05, "low": -100, "high": 300}})["all"]
    for key in ("weights", "means", "variances"):
        np.testing.assert_array_equal(a[key], b[key])
    assert a["outliers"] == b["outliers"] == (0.05, -100.0, 300.0)
    base = {"dim": 1, "weights": [1.0], "means": [0.0], "covariances": [1.0]}
    for bad in ({"weight": 1.0, "low": 0, "high": 1}, {"weight": 0.1, "low": 5, "high": 1},
                {"weight": 0.1, "low": 0}):
        with pytest.raises(InputError, match="outliers"):
            loc.load_error_model({**base, "outliers": bad})
    with pytest.raises(InputError, match="fitted mixture"):
        loc.load_error_model(42)


def test_combined_rows_carry_the_boxed_background():
    """TOF = e_dl + e_ul and TDOA = e_nb - e_sv: w0 = 1 - (1 - w_a)(1 - w_b), range of the sum."""
    ep = loc.epochs_from_log(_log(), kinds=["toa", "tof", "tdoa"])
    g = loc.load_error_model({"groups": {
        "serving": {"weights": [1.0], "means": [2.0], "covariances": [4.0],
                    "outliers": {"weight": 0.1, "low": -50.0, "high": 150.0}},
        "neighbour": {"weights": [1.0], "means": [0.0], "covariances": [1.0],
                      "outliers": {"weight": 0.2, "low": -20.0, "high": 400.0}}}})
    table, idx = row_densities(ep, g, loc.DEFAULT_SIGMA)
    names = list(table.names)
    tof, diff = names.index("tof-round-trip"), names.index("tdoa-diff")
    np.testing.assert_allclose(table.outlier_weight[tof], 1 - 0.9 * 0.9)
    np.testing.assert_allclose([table.outlier_low[tof], table.outlier_high[tof]], [-100, 300])
    np.testing.assert_allclose(table.outlier_weight[diff], 1 - 0.9 * 0.8)
    np.testing.assert_allclose([table.outlier_low[diff], table.outlier_high[diff]], [-170, 450])
    assert set(np.unique(idx[np.asarray(ep.spec.kind) == mm.TOF])) == {tof}


@pytest.mark.slow
def test_robust_ml_search_finds_the_exhaustive_optimum():
    """Issue 12 oracle: the per-epoch start search [N-39] reaches the objective of the exhaustive
    grid multi-start (``ml_search="all"``) to 1e-6 on >= 97 % of random 5-station epochs with
    20 % NLOS links, is lower on average, and its RMSE is no worse; robust/Gaussian RMSE <= 0.8."""
    from toapos.analysis.error_models import load_error_model
    from toapos.inference import snapshot as st
    from toapos.inference.mixture_fit import fit_mixture

    rng = np.random.default_rng(12)
    n = 600
    ang = np.deg2rad(np.arange(0, 360, 72) + 18.0)
    xy = 700.0 * np.stack([np.cos(ang), np.sin(ang)], 1)
    names = list("ABCDE")
    stations = pd.DataFrame({"station": names, "x_m": xy[:, 0], "y_m": xy[:, 1]})
    truth = rng.uniform(-400.0, 400.0, (n, 2))
    r = np.linalg.norm(truth[:, None] - xy[None], axis=-1)
    e = 5.0 * rng.standard_normal(r.shape) + (rng.random(r.shape) < 0.2) * (
        20.0 + rng.exponential(100.0, r.shape))
    m = pd.DataFrame({"time_s": np.repeat(np.arange(n, dtype=float), 5), "kind": "toa",
                      "station": np.tile(names, n), "ref_station": "", "value": (r + e).ravel()})
    ep = loc.epochs_from_log(log_from_frames(m, stations))
    model = load_error_model(fit_mixture(e.ravel(), 3, method="em", seed=0))
    gn = loc.estimate(ep, estimator="gn")
    auto = loc.estimate(ep, estimator="ml", model=model)
    full = loc.estimate(ep, estimator="ml", model=model, ml_search="all")
    worse = auto.cost > full.cost + 1e-6
    assert np.mean(worse) <= 0.03 and np.mean(auto.cost - full.cost) <= 0.0

    def rmse(res):
        return float(np.sqrt(np.mean(np.sum((res.theta - truth) ** 2, axis=1))))

    assert rmse(auto) <= rmse(full) * 1.001 and rmse(auto) <= 0.8 * rmse(gn)
    assert np.all(np.isin(auto.status, [st.OK, st.MAX_ITER]))


# --- per-station (per-cell) error models -------------------------------------------------------


def _station_model():
    return {"groups": {
        "A": {"dim": 1, "weights": [1.0], "means": [1.0], "covariances": [4.0]},
        "B": {"dim": 1, "weights": [0.7, 0.3], "means": [0.0, 12.0], "covariances": [2.0, 30.0]},
        "C": {"dim": 1, "weights": [0.5, 0.5], "means": [-1.0, 6.0], "covariances": [1.0, 9.0]},
    }}  # no model for D


def test_station_row_densities_against_the_exact_sum_and_difference():
    """toa: the station's density; tof: mixture_sum_1d of it with itself; tdoa:
    mixture_difference_1d of station and reference; no model: Gaussian sigma, reported."""
    from toapos.analysis.error_models import unmodelled_stations
    from toapos.models.noise import MixtureParams, mixture_difference_1d, mixture_sum_1d

    ep = loc.epochs_from_log(_log(), kinds=["toa", "tof", "tdoa"])
    model = loc.load_error_model(_station_model())
    table, idx = row_densities(ep, model, loc.DEFAULT_SIGMA, group_by="cell")
    ids = list(ep.station_ids)
    raw = _station_model()["groups"]

    def params(s):
        g = raw[s]
        return MixtureParams(np.array(g["weights"]), np.array(g["means"])[:, None],
                             np.array(g["covariances"])[:, None, None])

    def components(i):
        live = table.weights[i] > 0
        return sorted(zip(table.weights[i][live], table.means[i][live], table.variances[i][live],
                          strict=True))

    def expected(p):
        return sorted(zip(np.asarray(p.weights), np.asarray(p.means)[:, 0],
                          np.asarray(p.covariances)[:, 0, 0], strict=True))

    kind, sid, rid = (np.asarray(a) for a in (ep.spec.kind, ep.spec.station_id, ep.spec.ref_id))
    mask = np.asarray(ep.spec.mask)
    checked = 0
    for e, m in zip(*np.nonzero(mask), strict=True):
        s, r = ids[sid[e, m]], ids[rid[e, m]] if rid[e, m] >= 0 else None
        if s == "D" or r == "D":
            sd = loc.DEFAULT_SIGMA[mm.KIND_NAMES[int(kind[e, m])]]
            assert components(idx[e, m]) == [(1.0, 0.0, sd ** 2)]
            continue
        want = {mm.TOA: lambda s=s: params(s), mm.TOF: lambda s=s: mixture_sum_1d(params(s),
                                                                                   params(s)),
                mm.TDOA: lambda s=s, r=r: mixture_difference_1d(params(s), params(r))}
        np.testing.assert_allclose(components(idx[e, m]), expected(want[int(kind[e, m])]()),
                                   rtol=1e-12)
        checked += 1
    assert checked > 20
    frame = _log().measurements
    d_rows = int(((frame.station == "D") | (frame.ref_station == "D")).sum())
    assert unmodelled_stations(ep, model) == (["D"], d_rows)


def test_station_model_with_one_density_everywhere_is_the_ungrouped_model(rng):
    """The exact special case: every station has the ungrouped density -> the same positions."""
    log = _log(noise=2.0, rng=rng)
    one = {"dim": 1, "weights": [0.7, 0.3], "means": [0.0, 5.0], "covariances": [4.0, 100.0]}
    per_station = {"groups": {s: one for s in ST.station}}
    plain = loc.locate(log, estimator="ml", error_model=one, kinds=["toa", "tof"])
    cells = loc.locate(log, estimator="ml", error_model=per_station, group_by="station",
                       kinds=["toa", "tof"])
    np.testing.assert_allclose(cells[["x_m", "y_m"]], plain[["x_m", "y_m"]], atol=1e-9)
    assert cells.attrs["unmodelled_stations"] == ([], 0)


def test_cli_locate_with_fits_parquet_per_station(tmp_path, capsys, rng):
    """errors -> fit --group-by station --out fits.parquet -> locate --group-by cell: the same
    positions as with the same fits as fit.json; bad combinations are one line, exit 2."""
    from toapos.analysis import network as net

    log = _log(noise=3.0, rng=rng)
    meas, sta = tmp_path / "m.csv", tmp_path / "s.csv"
    log.measurements.drop(columns=["row"]).to_csv(meas, index=False)
    ST.to_csv(sta, index=False)
    errors = tmp_path / "errors.csv"
    assert main(["errors", str(meas), "--stations", str(sta), "--out", str(errors),
                 "--quiet"]) == 0
    # 5 rows per station: too few for the outlier background (it would take them) [N-36]
    fits = net.fit_groups(errors, "station", where="kind=toa", num_components=1, outliers=None)
    assert set(fits.records) == {"A", "B", "C", "D"}
    parquet, fit_json = tmp_path / "fits.parquet", tmp_path / "fit.json"
    assert main(["fit", str(errors), "--columns", "error_m", "--where", "kind=toa",
                 "--group-by", "station", "--components", "1", "--outliers", "none", "--out",
                 str(parquet), "--quiet"]) == 0
    net.write_fits(fit_json, fits)
    common = ["locate", str(meas), "--stations", str(sta), "--estimator", "ml", "--kinds",
              "toa", "--group-by"]
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main([*common, "cell", "--error-model", str(parquet), "--out", str(a)]) == 0
    assert main([*common, "station", "--error-model", str(fit_json), "--out", str(b),
                 "--quiet"]) == 0
    pa, pb = pd.read_csv(a), pd.read_csv(b)
    np.testing.assert_allclose(pa[["x_m", "y_m"]], pb[["x_m", "y_m"]], atol=1e-9)
    assert pa.converged.all()
    capsys.readouterr()
    # a model of kind groups is not a per-station model; --group-by needs a model
    kinds_model = tmp_path / "kinds.json"
    kinds_model.write_text(json.dumps({"groups": {"toa": {
        "dim": 1, "weights": [1.0], "means": [0.0], "covariances": [1.0]}}}))
    for extra, text in ((["--error-model", str(kinds_model)], "is a station of the log"),
                        ([], "--group-by goes with --error-model")):
        out = tmp_path / "bad.csv"
        assert main([*common, "station", *extra, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert text in err and len(err.strip().splitlines()) == 1 and not out.exists()
