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

from benchmarks._common import write_result
from benchmarks._synthetic import pentagon_snapshots

NAME = "calibrate"


def main(quick: bool = False) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from toapos.analysis import locate as loc
    from toapos.analysis.calibrate import calibrate
    from toapos.inference.mixture_fit import fit_mixture, fit_record

    n = 200 if quick else 1500
    log, _, e = pentagon_snapshots(np.random.default_rng(13), n, share=0.25)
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
