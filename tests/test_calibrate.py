"""toapos.calibrate and ``toapos calibrate``: self-calibration of the error model without truth."""

import json

import numpy as np
import pytest

from benchmarks._synthetic import pentagon_snapshots, pentagon_stations
from toapos.analysis import locate as loc
from toapos.analysis.calibrate import calibrate
from toapos.cli import main
from toapos.io import InputError

STATIONS = pentagon_stations()


def test_noise_free_log_recovers_the_positions_exactly(rng):
    # 16 epochs: every chunk of the robust-ML solves has 16 rows, here and in the CLI test below
    log, truth, _ = pentagon_snapshots(rng, 16, sigma=0.0, truth_columns=False)
    cal = calibrate(log, num_components=2, max_rounds=2)
    xy = cal.positions[["x_m", "y_m"]].to_numpy()
    np.testing.assert_allclose(xy, truth, atol=1e-6)
    assert cal.num_usable == 16 and cal.positions["converged"].all()
    # the fitted density: all mass at 0 with the documented floor of the variance [N-40]
    np.testing.assert_allclose(np.ravel(cal.model["means"]), 0.0, atol=1e-6)
    assert np.all(np.ravel(cal.model["covariances"]) <= 1e-5)
    # it plugs into locate unchanged
    out = loc.locate(log, estimator="ml", error_model=cal.model)
    np.testing.assert_allclose(out[["x_m", "y_m"]].to_numpy(), truth, atol=1e-6)


def test_unusable_epochs_and_bad_options(rng):
    log, _, _ = pentagon_snapshots(rng, 6, sigma=1.0)
    two = log.measurements.groupby("time_s").head(2)  # 2 measurements per epoch: 2 unknowns
    with pytest.raises(InputError, match="no usable epoch.*at most 2 measurement"):
        calibrate(log._replace(measurements=two), num_components=1)
    first = log.measurements[log.measurements["time_s"] < 2]  # 2 epochs: 10 rows
    with pytest.raises(InputError, match="10 usable rows cannot fit 4 components"):
        calibrate(log._replace(measurements=first), num_components=4)
    with pytest.raises(InputError, match="--group-by"):
        calibrate(log, num_components=1, group_by="station")


def test_cli_calibrate_writes_a_model_locate_reads(tmp_path, capsys, rng):
    # 16: the noise-free test's shapes; with 24 epochs the search of calibrate's rounds ran in
    # a chunk of 16 epochs and the one of locate in a chunk of 32 (two compilations)
    log, _, _ = pentagon_snapshots(rng, 16, share=0.2)
    meas, st, fit = tmp_path / "m.csv", tmp_path / "st.csv", tmp_path / "fit.json"
    log.measurements.to_csv(meas, index=False)
    STATIONS.to_csv(st, index=False)
    assert main(["calibrate", str(meas), "--stations", str(st), "--components", "2",
                 "--max-rounds", "2", "--out", str(fit)]) == 0
    err = capsys.readouterr().err
    assert "16 of 16 epochs usable" in err and "nats per row" in err
    model = json.loads(fit.read_text())
    assert model["num_components"] == 2 and np.isclose(sum(model["weights"]), 1.0)
    pos = tmp_path / "pos.csv"
    assert main(["locate", str(meas), "--stations", str(st), "--estimator", "ml",
                 "--error-model", str(fit), "--out", str(pos)]) == 0
    # bad input: one line, exit 2, earlier output kept
    two = tmp_path / "two.csv"
    log.measurements.groupby("time_s").head(2).to_csv(two, index=False)
    capsys.readouterr()
    assert main(["calibrate", str(two), "--stations", str(st), "--components", "2",
                 "--out", str(fit)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no usable epoch" in err[0] and str(two) in err[0]
    assert json.loads(fit.read_text()) == model


@pytest.mark.slow
def test_calibrated_model_positions_nearly_as_well_as_the_truth_fitted_one():
    """Issue 13 oracle: 5-station snapshots, 25 % NLOS links: robust ML with the calibrated model
    has RMSE <= 1.15x that with the model fitted to the true errors, and <= 0.85x Gaussian NLS."""
    from toapos.inference.mixture_fit import fit_mixture, fit_record

    rng = np.random.default_rng(13)
    log, _, e = pentagon_snapshots(rng, 1500, share=0.25)
    free = log._replace(measurements=log.measurements.drop(columns=["true_x_m", "true_y_m"]))
    cal = calibrate(free, num_components=3)
    truth_fit = fit_record(fit_mixture(e.ravel(), 3, method="em", seed=0))

    def rmse(table):
        return float(np.sqrt(np.mean(table["error_m"].to_numpy() ** 2)))

    gn = rmse(loc.locate(log, estimator="gn"))
    ml_truth = rmse(loc.locate(log, estimator="ml", error_model=truth_fit))
    ml_cal = rmse(loc.locate(log, estimator="ml", error_model=cal.model))
    assert ml_cal <= 1.15 * ml_truth, (ml_cal, ml_truth)
    assert ml_cal <= 0.85 * gn, (ml_cal, gn)
    assert cal.objective[-1] <= cal.objective[0]
