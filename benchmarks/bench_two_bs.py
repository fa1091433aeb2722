"""Benchmark of the Chapter 5 study (``toapos study two-bs``): wall time and RMSE / bound ratio.

* wall time of the vmapped 1000-run Monte Carlo (UT pseudo-measurements, Kalman filter bank with
  M = 2, state selection, performance measure), compile time apart (target: within 60 s on
  2 cores);
* reference measured in the same run: the same per-run computation jitted for ONE run and looped
  in Python over a few runs, extrapolated per run -> the speed-up of ``vmap``;
* the ratio of the filter-bank RMSE (MMSE estimate, 5.19) to the performance measure
  ``sqrt(tr C_PM)`` (5.24) over time: mean / median / max, overall and after the first pair
  change, for the symmetric start (closest BS, the default [S-4]) and the disc start.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from benchmarks._common import timed, write_result


def _ratio_stats(res) -> dict:
    from toapos.analysis.studies.two_bs import checks

    ratio = res["rmse_mmse"] / res["pm_bound"]
    first = int(np.flatnonzero(res["pair_changed"])[0])
    after = ratio[first:]
    c = checks(res)
    return {
        "rmse_over_pm_mean": float(np.mean(ratio)),
        "rmse_over_pm_median": float(np.median(ratio)),
        "rmse_over_pm_max": float(np.max(ratio)),
        "rmse_over_pm_after_first_change_mean": float(np.mean(after)),
        "rmse_over_pm_after_first_change_median": float(np.median(after)),
        "rmse_over_pm_after_first_change_max": float(np.max(after)),
        "selected_rmse_over_pm_after_first_change_median": float(
            np.median(res["rmse_sel"][first:] / res["pm_bound"][first:])
        ),
        "rmse_mmse_mean_m": c["rmse_mmse_mean_m"],
        "rmse_selected_mean_m": c["rmse_sel_mean_m"],
        "pm_bound_mean_m": c["pm_bound_mean_m"],
        "err95_selected_m": c["err95_selected_m"],
    }


def main(quick: bool = False) -> dict:
    from toapos.analysis.studies.two_bs import (
        TwoBSConfig,
        run_two_bs,
        simulate_runs,
        study_inputs,
    )

    runs = 50 if quick else 1000
    cfg = TwoBSConfig(runs=runs)
    args, kw, _ = study_inputs(cfg)
    t = timed(lambda: simulate_runs(*args, **kw), repeats=1 if quick else 3)

    # reference: one run per call, looped in Python (same jitted code path, batch of one)
    n_loop = 5 if quick else 20
    one = dataclasses.replace(cfg, runs=1)
    a1, kw1, _ = study_inputs(one)
    jax.block_until_ready(simulate_runs(*a1, **kw1))  # compile apart
    t0 = time.perf_counter()
    for i in range(n_loop):
        a_i = (jax.random.split(jax.random.PRNGKey(i), 1),) + a1[1:]
        jax.block_until_ready(simulate_runs(*a_i, **kw1))
    per_run_loop = (time.perf_counter() - t0) / n_loop

    disc = run_two_bs(dataclasses.replace(cfg, init="disc"))
    sym = run_two_bs(cfg)  # the default start: exactly at the closest BS [S-4]
    payload = {
        "runs": runs,
        "num_steps": cfg.num_steps,
        "compile_plus_first_run_s": t["first_call_s"],
        "study_run_s": t["run_s"],
        "within_60_s_target": bool(t["run_s"] < 60.0),
        "looped_reference_per_run_s": per_run_loop,
        "looped_reference_extrapolated_s": per_run_loop * runs,
        "vmap_speedup_vs_loop": per_run_loop * runs / t["run_s"],
        "ratio_init_disc": _ratio_stats(disc),
        "ratio_init_closest_bs": _ratio_stats(sym),
    }
    write_result("two_bs", payload)
    return payload


if __name__ == "__main__":  # pragma: no cover
    jax.config.update("jax_enable_x64", True)
    print(main())
