"""'toapos compare' end to end on a small file, and its one-line errors on bad input."""

import json

import arviz as az
import numpy as np
import pandas as pd
import pytest

from toapos.cli import main

N = 300  # the NUTS configuration of tests/test_nuts.py (compiled once per test session)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    rng = np.random.default_rng(11)
    s = rng.random(N) < 0.3
    e = np.where(s, rng.normal(25.0, 6.0, N), rng.normal(0.0, 2.0, N))
    path = tmp_path_factory.mktemp("cmp") / "errors.csv"
    pd.DataFrame(
        {"error_m": e, "role": np.where(rng.random(N) < 0.5, "serving", "neighbour")}
    ).to_csv(path, index=False)
    return path


@pytest.fixture(scope="module")
def compared(table, tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp_out") / "run"
    argv = [
        "compare", str(table), "--columns", "error_m", "--components", "2",
        "--warmup", "300", "--samples", "300", "--chains", "2", "--out", str(out), "--quiet",
    ]  # fmt: skip
    assert main(argv) == 0
    return out


def test_outputs_written(compared, check_png):
    assert (compared / "report.md").is_file()
    for name in ("data_hist", "data_ecdf", "data_pit"):
        check_png(compared / "figures" / f"{name}.png")
    text = (compared / "report.md").read_text()
    for word in ("em", "qb", "gibbs", "nuts", "ESS/s", "max R-hat", "KS"):
        assert word in text


def test_compare_json(compared):
    res = json.loads((compared / "compare.json").read_text())
    assert res["num_components"] == 2 and res["num_points"] == N
    methods = res["methods"]
    assert set(methods) == {"em", "qb", "gibbs", "nuts"}
    for m, rec in methods.items():
        assert rec["method"] == m and rec["dim"] == 1
        assert np.isclose(sum(rec["weights"]), 1.0)
        assert 0 <= rec["ks_statistic"] <= 1 and np.isfinite(rec["log_likelihood"])
    for m in ("gibbs", "nuts"):
        rec = methods[m]
        assert rec["ess_bulk_per_second"] > 0 and rec["r_hat_max"] < 1.05
        assert np.isfinite(rec["waic_loo"]["loo"])
        assert {"parameter", "mean", "sd", "r_hat", "ess_bulk", "ess_tail"} <= set(
            rec["summary"][0]
        )
    assert methods["nuts"]["num_divergences"] == 0
    # all four methods find the same two components on this well-separated sample
    mus = np.array([sorted(np.ravel(methods[m]["means"])) for m in methods])
    assert np.all(np.ptp(mus, axis=0) < 1.0)


def test_netcdf_files(compared, table):
    """The .nc files hold the data and the draws compare.json summarises: observed_data is the
    column, and the posterior means of the draws are the reported point estimates (posterior
    means after label alignment)."""
    data = pd.read_csv(table)["error_m"].to_numpy()
    methods = json.loads((compared / "compare.json").read_text())["methods"]
    for m in ("gibbs", "nuts"):
        idata = az.from_netcdf(compared / f"{m}.nc")
        assert {"posterior", "log_likelihood", "posterior_predictive", "observed_data"} <= set(
            idata.groups()
        )
        assert idata.posterior["means"].shape[:2] == (2, 300)  # --chains 2 --samples 300
        np.testing.assert_allclose(np.ravel(idata.observed_data["obs"]), data, rtol=1e-12)
        for name in ("weights", "means"):
            np.testing.assert_allclose(
                np.ravel(idata.posterior[name].mean(("chain", "draw"))),
                np.ravel(methods[m][name]), rtol=1e-6, atol=1e-9, err_msg=f"{m} {name}")
    assert not (compared / "em.nc").exists()


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--columns", "nope"], "no such column"),
        (["--columns", "error_m", "--components", "0"], "--components"),
        (["--columns", "error_m", "--components", "two"], "--components"),
        (["--columns", "error_m", "--chains", "0"], "--chains"),
    ],
)
def test_bad_input_exits_2_with_one_line(table, tmp_path, capsys, extra, match):
    code = main(["compare", str(table), *extra, "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and match in err and "Traceback" not in err


def test_missing_file_and_out_is_a_file(tmp_path, capsys):
    assert (
        main(["compare", str(tmp_path / "none.csv"), "--columns", "e", "--out", str(tmp_path)]) == 2
    )
    assert "no such file" in capsys.readouterr().err
    f = tmp_path / "file.txt"
    f.write_text("x")
    csv = tmp_path / "d.csv"
    csv.write_text("e\n1\n2\n")
    assert main(["compare", str(csv), "--columns", "e", "--out", str(f)]) == 2
    assert "directory" in capsys.readouterr().err


def test_degenerate_data_is_an_input_error(tmp_path, capsys):
    csv = tmp_path / "const.csv"
    csv.write_text("e\n" + "\n".join(["1.5"] * 20) + "\n")
    assert main(["compare", str(csv), "--columns", "e", "--components", "2", "--out",
                 str(tmp_path / "o"), "--quiet"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "constant" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_group_by_with_auto_components(table, tmp_path, check_png):
    out = tmp_path / "grouped"
    argv = ["compare", str(table), "--columns", "error_m", "--group-by", "role",
            "--max-components", "3", "--out", str(out), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    res = json.loads((out / "compare.json").read_text())
    assert set(res["groups"]) == {"serving", "neighbour"}
    for name, g in res["groups"].items():
        sel = g["selection"]
        assert g["num_components"] == sel["best_bic"]
        assert [r["num_components"] for r in sel["criteria"]] == [1, 2, 3]
        assert (out / f"nuts_{name}.nc").is_file() and (out / f"gibbs_{name}.nc").is_file()
        check_png(out / "figures" / f"{name}_ecdf.png")
