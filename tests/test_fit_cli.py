"""``toapos fit`` and ``toapos select``: fit.json / selection.json formats, errors, exit codes."""

import json

import numpy as np
import pandas as pd
import pytest
from test_gibbs_cli import Stop
from test_selection import N, bimodal

from toapos.cli import main

FIT_KEYS = {"method", "num_components", "dim", "weights", "means", "covariances",
            "log_likelihood", "aic", "bic", "num_iterations", "converged", "seconds"}


@pytest.fixture(scope="module")
def errors_csv(tmp_path_factory):
    d = tmp_path_factory.mktemp("fitcli")
    frame = pd.DataFrame({
        "role": ["serving"] * N + ["neighbour"] * N,
        "error_m": np.r_[bimodal(0), bimodal(1) + 1.0],
        "other": 1.0,
    })
    path = d / "errors.csv"
    frame.to_csv(path, index=False)
    return path


def test_fit_writes_design_format(errors_csv, tmp_path):
    out = tmp_path / "fit.json"
    assert main(["fit", str(errors_csv), "--columns", "error_m", "--components", "2",
                 "--group-by", "role", "--out", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert set(doc) == {"groups"} and set(doc["groups"]) == {"serving", "neighbour"}
    for rec in doc["groups"].values():
        assert set(rec) == FIT_KEYS | {"outliers"}  # the uniform background, on by default
        o = rec["outliers"]
        # a uniform over the data range also takes some tail mass of small clean samples
        assert 0 <= o["weight"] < 0.15 and o["low"] < min(np.ravel(rec["means"])) < o["high"]
        assert rec["method"] == "em" and rec["dim"] == 1 and rec["num_components"] == 2
        assert np.asarray(rec["means"]).shape == (2, 1)
        assert np.asarray(rec["covariances"]).shape == (2, 1, 1)
        assert sum(rec["weights"]) == pytest.approx(1.0)
    means = sorted(np.ravel(doc["groups"]["serving"]["means"]))
    assert means[0] == pytest.approx(0.0, abs=0.5) and means[1] == pytest.approx(8.0, abs=0.6)


def test_fit_gibbs_summary_and_idata(errors_csv, tmp_path):
    out, nc = tmp_path / "fit.json", tmp_path / "fit.nc"
    frame = pd.read_csv(errors_csv)
    one = tmp_path / "one.parquet"
    frame[frame.role == "serving"].to_parquet(one)
    assert main(["fit", str(one), "--columns", "error_m", "--components", "2", "--method",
                 "gibbs", "--warmup", "10", "--samples", "50", "--chains", "2", "--out",
                 str(out), "--idata", str(nc), "--quiet"]) == 0
    rec = json.loads(out.read_text())
    assert set(rec) == FIT_KEYS | {"summary", "outliers"}  # gibbs samples w0 too
    row = rec["summary"][0]
    assert set(row) == {"parameter", "mean", "sd", "r_hat", "ess_bulk", "ess_tail"}
    import arviz as az

    idata = az.from_netcdf(nc)
    assert "posterior" in idata.groups() and "log_likelihood" in idata.groups()


def test_select_writes_criteria_and_plot(errors_csv, tmp_path, check_png):
    out, png = tmp_path / "sel.json", tmp_path / "sel.png"
    assert main(["select", str(errors_csv), "--columns", "error_m", "--max-components", "2",
                 "--group-by", "role", "--out", str(out), "--plot", str(png), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    sel = doc["groups"]["serving"]
    assert sel["best_bic"] == 2 and len(sel["criteria"]) == 2
    assert set(sel["criteria"][0]) == {"num_components", "log_likelihood", "num_parameters",
                                       "aic", "bic"}
    check_png(png)


def test_bad_inputs_exit_2_with_one_line(errors_csv, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("error_m,role\n1.0,serving\nabc,serving\n")
    cases = [
        (["fit", str(errors_csv), "--columns", "nope", "--components", "2"], "column 'nope'"),
        (["fit", str(bad), "--columns", "error_m", "--components", "1"], "row 3, column 'error_m'"),
        (["fit", str(errors_csv), "--columns", "error_m", "--components", "0"], "--components"),
        (["fit", str(tmp_path / "missing.csv"), "--columns", "error_m", "--components", "1"],
         "no such file"),
        (["fit", str(errors_csv), "--columns", "other", "--components", "2"], "constant"),
        (["select", str(errors_csv), "--columns", "error_m", "--max-components", "2",
          "--plot", str(tmp_path / "x.jpg")], ".png"),
    ]
    out = tmp_path / "never.json"
    for argv, needle in cases:
        code = main([*argv, "--out", str(out), "--quiet"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and needle in err and "\n" not in err and "Traceback" not in err
    assert not out.exists()


def test_where_filters_rows_and_keeps_row_numbers(tmp_path):
    """--where keeps only matching rows; a bad value is still reported at its source row."""
    import numpy as np

    from toapos.cli import main

    rng = np.random.default_rng(5)
    n = 400
    kind = np.where(np.arange(n) % 2 == 0, "toa", "tof")
    err = np.where(kind == "toa", rng.normal(0.0, 1.0, n), rng.normal(50.0, 1.0, n))
    data = tmp_path / "e.csv"
    lines = ["kind,error_m"] + [f"{k},{e:.6f}" for k, e in zip(kind, err, strict=True)]
    data.write_text("\n".join(lines) + "\n")
    out = tmp_path / "fit.json"
    assert main(["fit", str(data), "--columns", "error_m", "--components", "1", "--where",
                 "kind=toa", "--out", str(out), "--quiet"]) == 0
    import json

    rec = json.loads(out.read_text())
    assert abs(rec["means"][0][0]) < 0.3  # only the toa rows (mean 0), not the tof ones (50)
    lines[6] = "toa,abc"  # spreadsheet row 7
    data.write_text("\n".join(lines) + "\n")
    assert main(["fit", str(data), "--columns", "error_m", "--components", "1", "--where",
                 "kind=toa", "--out", str(out), "--quiet"]) == 2
    assert main(["fit", str(data), "--columns", "error_m", "--components", "1", "--where",
                 "kind=aoa", "--out", str(out), "--quiet"]) == 2


def test_where_bad_row_is_named(tmp_path, capsys):
    from toapos.cli import main

    data = tmp_path / "e.csv"
    data.write_text("kind,error_m\ntof,1.0\ntoa,2.0\ntoa,x\ntoa,3.0\n")
    assert main(["fit", str(data), "--columns", "error_m", "--components", "1", "--where",
                 "kind=toa", "--out", str(tmp_path / "f.json"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "row 4" in err and "error_m" in err and len(err.strip().splitlines()) == 1


def test_weight_column_fits_like_expanded_rows_and_bad_weights(tmp_path, capsys, monkeypatch):
    """--weight-column: a weighted table fits as the expanded one; bad weights exit 2.

    EM end to end (weighted file vs expanded file); for QB and ``select`` the weights that reach
    the library are checked (their weighted fits equal the row-expanded ones in
    test_quasi_bayes.py and test_selection.py), so no further program is compiled here."""
    from toapos.inference import mixture_fit as mf
    from toapos.inference import selection

    rng = np.random.default_rng(9)
    x = bimodal(2)
    counts = rng.integers(0, 3, N)
    table, expanded = tmp_path / "w.csv", tmp_path / "x.csv"
    pd.DataFrame({"error_m": x, "n": counts}).to_csv(table, index=False)
    pd.DataFrame({"error_m": np.repeat(x, counts)}).to_csv(expanded, index=False)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["fit", str(table), "--columns", "error_m", "--components", "2",
                 "--weight-column", "n", "--tol", "1e-12", "--max-iter", "2000", "--out", str(a),
                 "--quiet"]) == 0
    assert main(["fit", str(expanded), "--columns", "error_m", "--components", "2",
                 "--tol", "1e-12", "--max-iter", "2000", "--out", str(b), "--quiet"]) == 0
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    # different starts (the seeds draw from different rows), the same maximum
    assert ra["log_likelihood"] == pytest.approx(rb["log_likelihood"], rel=1e-9)
    assert ra["bic"] == pytest.approx(rb["bic"], rel=1e-9)
    assert sorted(np.ravel(ra["means"])) == pytest.approx(sorted(np.ravel(rb["means"])),
                                                          abs=1e-5)
    seen = []

    def record(*args, **kwargs):
        seen.append((np.asarray(args[0]).ravel(), kwargs))
        raise Stop

    monkeypatch.setattr(mf, "fit_mixture", record)
    monkeypatch.setattr(selection, "select_components", record)
    with pytest.raises(Stop):
        main(["fit", str(table), "--columns", "error_m", "--components", "2",
              "--weight-column", "n", "--method", "qb", "--out", str(a), "--quiet"])
    with pytest.raises(Stop):
        main(["select", str(table), "--columns", "error_m", "--max-components", "2",
              "--weight-column", "n", "--out", str(tmp_path / "s.json"), "--quiet"])
    kept = counts > 0  # rows of weight zero are dropped before the fit
    for data, kw in seen:
        assert data == pytest.approx(x[kept]) and kw["weights"] == pytest.approx(counts[kept])
    assert seen[0][1]["method"] == "qb"
    monkeypatch.undo()
    out = tmp_path / "never.json"
    for weights, needle in (([-1] + [1] * (N - 1), "row 2, column 'n': expected a non-negative"),
                            ([1] * (N - 1) + [""], f"row {N + 1}, column 'n'"),
                            ([0] * N, "all zero"), (["x"] + [1] * (N - 1), "row 2")):
        pd.DataFrame({"error_m": x, "n": weights}).to_csv(table, index=False)
        code = main(["fit", str(table), "--columns", "error_m", "--components", "2",
                     "--weight-column", "n", "--out", str(out), "--quiet"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and needle in err and "\n" not in err, err
    code = main(["fit", str(table), "--columns", "error_m", "--components", "2",
                 "--weight-column", "n", "--method", "gibbs", "--out", str(out), "--quiet"])
    assert code == 2 and "em or qb" in capsys.readouterr().err
    assert not out.exists()


def _outlier_table(tmp_path, m=30, nan_rows=2):
    rng = np.random.default_rng(4)
    values = [f"{v:.6f}" for v in np.r_[bimodal(3), bimodal(5), rng.choice([-3e5, 3e5], m)]]
    values[5:5 + nan_rows] = ["", "nan"][:nan_rows]
    path = tmp_path / "e.csv"
    path.write_text("error_m,kind\n" + "\n".join(f"{v},toa" for v in values) + "\n")
    return path


def test_warnings_are_one_line_and_quiet_silences_them(tmp_path, capsys):
    data, out = _outlier_table(tmp_path), tmp_path / "fit.json"
    assert main(["fit", str(data), "--columns", "error_m", "--components", "2",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    warns = [line for line in err if ": warning: " in line]
    assert warns == [
        "toapos fit: warning: skipped 2 row(s) with an empty or NaN value in error_m",
        "toapos fit: warning: 30 row(s) (7.0%) beyond 50 robust sd of the median: modelled "
        "as outliers"]
    rec = json.loads(out.read_text())
    assert rec["outliers"]["weight"] == pytest.approx(30 / 428, abs=0.02)
    assert rec["outliers"]["low"] < -3e5 < 3e5 < rec["outliers"]["high"]
    # a library warning (a collapsed component) is one line too
    ties = tmp_path / "ties.csv"
    ties.write_text("e\n" + "\n".join(["0"] * 40 + [f"{v:.5f}" for v in bimodal(4)[:60]]) + "\n")
    assert main(["fit", str(ties), "--columns", "e", "--components", "3", "--restarts", "1",
                 "--outliers", "none", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if "collapsed" in x)
    assert line.startswith("toapos fit: warning: em: component(s) [")
    assert "Traceback" not in err and ".py" not in err and "warnings.warn" not in err
    assert "outliers" not in json.loads(out.read_text())
    assert main(["fit", str(data), "--columns", "error_m", "--components", "2", "--quiet",
                 "--out", str(out)]) == 0
    assert capsys.readouterr().err == ""


def test_where_value_filters(tmp_path, capsys):
    data, out = _outlier_table(tmp_path), tmp_path / "fit.json"
    assert main(["fit", str(data), "--columns", "error_m", "--components", "2", "--where",
                 "abs(error_m)<1000", "--where", "kind=toa", "--outliers", "none",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    # the two empty cells fail the numeric condition too
    assert "--where kept 398 of 430 rows" in err and "beyond 50 robust sd" not in err
    assert sorted(np.ravel(json.loads(out.read_text())["means"]))[1] == pytest.approx(8, abs=1)
    for bad in ("abs(error_m)=3", "error_m<<3", "kind>1"):
        assert main(["fit", str(data), "--columns", "error_m", "--components", "1", "--where",
                     bad, "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("toapos fit: error: ") and "\n" not in err


def test_work_options_are_checked_before_any_fit(tmp_path, capsys, monkeypatch):
    data, out = _outlier_table(tmp_path), tmp_path / "x.json"
    few = tmp_path / "few.csv"
    pd.DataFrame({"error_m": np.r_[np.random.default_rng(2).normal(size=20),
                                   [3e5, -3e5, 3e5, 3e5, -3e5]]}).to_csv(few, index=False)
    two = tmp_path / "two.csv"
    pd.DataFrame({"a": np.random.default_rng(0).normal(size=3240),
                  "b": np.random.default_rng(1).normal(size=3240)}).to_csv(two, index=False)
    cases = [
        (["select", str(data), "--columns", "error_m", "--max-components", "500"],
         "--max-components 500: at most 50 components"),
        (["select", str(few), "--columns", "error_m", "--max-components", "7"],
         "--max-components 7 cannot be fitted"),  # 20 inliers < J(7) = 21 with the background
        (["fit", str(data), "--columns", "error_m", "--components", "60"], "at most 50"),
        (["fit", str(data), "--columns", "error_m", "--components", "2", "--max-iter",
          "1000000"], "--max-iter 1000000: at most 100,000"),
        (["fit", str(two), "--columns", "a,b", "--components", "3", "--restarts", "100000"],
         "--restarts 100000: 100000 parallel restarts"),
        (["fit", str(two), "--columns", "a,b", "--components", "3", "--method", "gibbs",
          "--chains", "100", "--samples", "90000"], "the draws and the replicated data"),
        (["compare", str(data), "--columns", "error_m", "--max-components", "99"],
         "at most 50"),
    ]
    # refused before any fit: every fitter raises if it is reached
    from toapos.inference import batched, em, gibbs, mixture_fit, quasi_bayes

    def reached(*args, **kwargs):
        raise AssertionError("a fit started before the options were refused")

    for module, name in ((em, "fit_mixture_em"), (quasi_bayes, "fit_mixture_qb"),
                         (gibbs, "fit_mixture_gibbs"), (mixture_fit, "fit_mixture_nuts"),
                         (batched, "fit_em_orders_batch")):
        monkeypatch.setattr(module, name, reached)
    for argv, needle in cases:
        code = main([*argv, "--out", str(out if argv[0] != "compare" else tmp_path / "c"),
                     "--quiet"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and needle in err and "\n" not in err, (argv, err)
    assert not out.exists()


def test_spill_dir_is_checked_and_passed_to_fit_groups(errors_csv, tmp_path, capsys,
                                                        monkeypatch):
    """``--spill-dir DIR`` [N-78]: only with --engine dask; DIR must exist and be writable (one
    line naming it, exit 2, nothing written); a good DIR reaches ``fit_groups(spill_dir=)``."""
    import toapos.analysis.network as net

    out = tmp_path / "fits.json"
    base = ["fit", str(errors_csv), "--columns", "error_m", "--group-by", "role",
            "--components", "2", "--out", str(out)]
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [
        ([], str(tmp_path), "--spill-dir needs --engine dask"),
        (["--engine", "dask"], str(tmp_path / "missing"),
         f"--spill-dir {tmp_path / 'missing'}: no such directory"),
        (["--engine", "dask"], str(a_file), f"--spill-dir {a_file}: is not a directory"),
    ]
    for extra, spill, needle in cases:
        assert main([*base, *extra, "--spill-dir", spill]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and "\n" not in err and "Traceback" not in err, err
    assert not out.exists()

    seen = {}
    real = net.fit_groups

    def fit_groups(*args, engine, spill_dir, workers, **kwargs):  # the local engine instead
        seen.update(engine=engine, spill_dir=spill_dir, workers=workers)
        return real(*args, engine="local", **kwargs)

    monkeypatch.setattr(net, "fit_groups", fit_groups)
    spill = tmp_path / "spill"
    spill.mkdir()
    assert main([*base, "--engine", "dask", "--workers", "2", "--spill-dir", str(spill),
                 "--quiet"]) == 0
    assert seen == {"engine": "dask", "spill_dir": str(spill), "workers": 2}
    assert list(spill.iterdir()) == []  # the writability probe left nothing behind
    assert set(json.loads(out.read_text())["groups"]) == {"serving", "neighbour"}
