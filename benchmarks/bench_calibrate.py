"""Self-calibration without ground truth against the truth-fitted model (issue 13 item 3).

Data (seeded): ``n`` 5-station TOA snapshots on a 700-m pentagon, 5 m LOS noise, NLOS (20 m +
Exp(100 m)) on 25 % of the links (the setting of tests/test_calibrate.py's slow test).
``toapos.analysis.calibrate.calibrate`` fits K = 3 from the log without ``true_x_m, true_y_m``
[N-40]; the reference is the EM fit (K = 3) to the true errors.  Reported: RMSE of robust ML
under the calibrated model over RMSE under the truth-fitted model (target <= 1.15) and over
Gaussian NLS's (target <= 0.85), and the objective per round.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from benchmarks._common import write_result

NAME = "calibrate"
_ANG = np.deg2rad(np.arange(0, 360, 72) + 18.0)
XY = 700.0 * np.stack([np.cos(_ANG), np.sin(_ANG)], 1)


def snapshots(rng, n: int, share: float, sigma: float = 5.0):
    """``(log, errors)`` of ``n`` 5-station TOA snapshots (module docstring)."""
    from toapos.io import log_from_frames

    names = list("ABCDE")
    truth = rng.uniform(-400.0, 400.0, (n, 2))
    r = np.linalg.norm(truth[:, None] - XY[None], axis=-1)
    nlos = rng.random(r.shape) < share
    e = sigma * rng.standard_normal(r.shape) + nlos * (20.0 + rng.exponential(100.0, r.shape))
    m = pd.DataFrame({"time_s": np.repeat(np.arange(n, dtype=float), 5), "kind": "toa",
                      "station": np.tile(names, n), "ref_station": "", "value": (r + e).ravel(),
                      "true_x_m": np.repeat(truth[:, 0], 5), "true_y_m": np.repeat(truth[:, 1], 5)})
    stations = pd.DataFrame({"station": names, "x_m": XY[:, 0], "y_m": XY[:, 1]})
    return log_from_frames(m, stations), e


def main(quick: bool = False) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from toapos.analysis import locate as loc
    from toapos.analysis.calibrate import calibrate
    from toapos.inference.mixture_fit import fit_mixture, fit_record

    n = 200 if quick else 1500
    log, e = snapshots(np.random.default_rng(13), n, share=0.25)
    free = log._replace(measurements=log.measurements.drop(columns=["true_x_m", "true_y_m"]))
    t0 = time.perf_counter()
    cal = calibrate(free, num_components=3)
    seconds = time.perf_counter() - t0
    truth_model = fit_record(fit_mixture(e.ravel(), 3, method="em", seed=0))

    def rmse(table) -> float:
        return float(np.sqrt(np.mean(table["error_m"].to_numpy() ** 2)))

    gn = rmse(loc.locate(log, estimator="gn"))
    ml_truth = rmse(loc.locate(log, estimator="ml", error_model=truth_model))
    ml_cal = rmse(loc.locate(log, estimator="ml", error_model=cal.model))
    res = {"epochs": n, "nlos_share": 0.25, "rmse_gn_m": gn, "rmse_ml_truth_model_m": ml_truth,
           "rmse_ml_calibrated_m": ml_cal, "calibrated_over_truth": ml_cal / ml_truth,
           "calibrated_over_gn": ml_cal / gn, "objective": [float(o) for o in cal.objective],
           "calibrate_s": seconds, "targets": {"calibrated_over_truth": 1.15,
                                               "calibrated_over_gn": 0.85}, "quick": quick}
    write_result(NAME + ("_quick" if quick else ""), res)
    return res


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(main("--quick" in sys.argv), indent=2, default=float))
