"""Benchmark of NLOS-aware tracking (`toapos track --error-model`): accuracy and throughput.

Accuracy (every error model fitted on an independent drive of the same statistics, as
``toapos errors`` + ``toapos fit --group-by role --components 3`` would; targets of issue 8):

* **persistent NLOS** (:mod:`toapos.models.nlos_drive`, random routes, 5 links, [T-3]): the
  NLOS-aware EKF's median and 95 % errors against the Gaussian EKF's (target <= 0.4 each);
* **baselines** (Gaussian errors, drives along the station baselines, the mirror-ambiguity
  case): the Gaussian two-station bank's online (MMSE) median (target <= 16 m) and its share of
  state-selection epochs beyond 60 m (target <= 27 %);
* **campaign** (the built-in synthetic campaign, seeds 2, 3, 4; the model fitted on seed 1): the
  NLOS-aware bank's 95 % state-selection error (target <= 40 m) and the NLOS-aware EKF's 95 %
  error against the Gaussian EKF's (target <= 0.85), at T = 1 s and at T = 5 s.  At T = 5 s the
  bank's percentiles are also put against a Bayes reference (:mod:`benchmarks._bayes_reference`:
  a particle filter that knows the campaign's true error law and NLOS probabilities, on the same
  pairs with the same motion model, its MMSE estimate): the smallest mean squared error of any
  filter with that motion model.

Throughput: 1,000 devices x 1,000 epochs x 5 TOA links + the serving TOF, K = 3, in one call of
:func:`toapos.track` (log to track table, compilation apart): the NLOS-aware EKF (fixed stay
0.95 and ``"auto"``) against the Gaussian EKF on the same log, as epochs per second.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks._common import write_result


def _q(df, col) -> dict:
    e = df[col].dropna().to_numpy(float)
    return {"median_m": float(np.median(e)), "p95_m": float(np.percentile(e, 95)),
            "share_beyond_60m": float(np.mean(e > 60.0))}


def _persistent_nlos(runs: int, duration_s: float, train_s: float) -> dict:
    from toapos.analysis.studies.tracking_nlos import TrackingNlosConfig, _fit_model, drive_log
    from toapos.analysis.track import track
    from toapos.models.nlos_drive import NlosDriveConfig, simulate_nlos_drive

    drive = NlosDriveConfig(route="random", duration_s=duration_s)
    cfg = TrackingNlosConfig(all_stations=drive, train_duration_s=train_s)
    model = _fit_model(cfg)
    log = drive_log([simulate_nlos_drive(drive, 100 + r) for r in range(runs)])
    sig = {"toa": drive.sigma_los_m, "tof": float(np.sqrt(2.0) * drive.sigma_los_m)}
    g = _q(track(log, sigma=sig), "error_m")
    n = _q(track(log, error_model=model), "error_m")
    return {"runs": runs, "duration_s": duration_s, "gaussian_ekf": g, "nlos_aware_ekf": n,
            "median_ratio": n["median_m"] / g["median_m"], "p95_ratio": n["p95_m"] / g["p95_m"],
            "targets": {"median_ratio": 0.4, "p95_ratio": 0.4}}


def _baselines(runs: int, duration_s: float) -> dict:
    from toapos.analysis.studies.tracking_nlos import drive_log
    from toapos.analysis.track import track
    from toapos.models.nlos_drive import NlosDriveConfig, simulate_nlos_drive

    drive = NlosDriveConfig(route="baselines", duration_s=duration_s, nlos=False)
    log = drive_log([simulate_nlos_drive(drive, 200 + r) for r in range(runs)])
    sig = {"toa": drive.sigma_los_m, "tof": float(np.sqrt(2.0) * drive.sigma_los_m)}
    bank = track(log, method="filter-bank", sigma=sig)
    return {"runs": runs, "duration_s": duration_s, "online": _q(bank, "error_m"),
            "selected": _q(bank, "error_sel_m"),
            "targets": {"online_median_m": 16.0, "selected_share_beyond_60m": 0.27}}


def _campaign_log(seed: int):
    from toapos.analysis.campaign import campaign_tables
    from toapos.io import log_from_frames
    from toapos.models.campaign import CampaignConfig, simulate_campaign

    meas, stations = campaign_tables(simulate_campaign(CampaignConfig(), seed=seed))
    return log_from_frames(meas, stations)


def _role_model(log, components: int = 3, seed: int = 0) -> dict:
    from toapos.inference.fit_result import fit_record
    from toapos.inference.mixture_fit import fit_mixture
    from toapos.io import errors_from_log

    err = errors_from_log(log)
    groups = {}
    for role in ("serving", "neighbour"):
        x = err.loc[(err["kind"] == "toa") & (err["role"] == role), "error_m"].to_numpy(float)
        groups[role] = fit_record(fit_mixture(x, components, method="em", seed=seed))
    return {"groups": groups}


def _campaign(seeds: tuple[int, ...], reference_periods: tuple[int, ...] = (5,),
              particles: int = 4000) -> dict:
    from toapos.analysis.demo_sections.tracking import decimate
    from toapos.analysis.track import track

    model = _role_model(_campaign_log(1))
    out = {}
    for seed in seeds:
        log = _campaign_log(seed)
        for every in (1, 5):
            meas = decimate(log.measurements, every) if every > 1 else log.measurements
            lg = log._replace(measurements=meas)
            g = _q(track(lg), "error_m")
            n = _q(track(lg, error_model=model), "error_m")
            b = track(lg, method="filter-bank", error_model=model, smooth=True)
            case = {
                "gaussian_ekf": g, "nlos_aware_ekf": n, "ekf_p95_ratio": n["p95_m"] / g["p95_m"],
                "bank_selected": _q(b, "error_sel_m"), "bank_online": _q(b, "error_m"),
                "bank_smoothed": _q(b, "error_smooth_m"),
            }
            if every in reference_periods:
                case["bayes_reference"] = _bayes_reference(lg, b, particles)
                case["bank_selected_p95_over_reference"] = (
                    case["bank_selected"]["p95_m"] / case["bayes_reference"]["p95_m"])
            out[f"seed {seed}, T = {every} s"] = case
    return {"model": "per-role K = 3 EM on campaign seed 1", "cases": out,
            "bayes_reference": {"periods_s": list(reference_periods), "particles": particles,
                                "what": "bootstrap particle filter with the campaign's true "
                                        "error law and NLOS probabilities, the bank's pairs, "
                                        "the same CV model, started at the truth "
                                        "(benchmarks/_bayes_reference.py)"},
            "targets": {"bank_selected_p95_m": 40.0, "ekf_p95_ratio": 0.85}}


def _bayes_reference(log, bank, particles: int) -> dict:
    """The true-law particle filter on the pairs the bank used (benchmarks/_bayes_reference)."""
    from benchmarks._bayes_reference import particle_filter
    from toapos.analysis.track import _cv_matrices
    from toapos.models.campaign import CampaignConfig

    m = log.measurements
    tof = m[m["kind"] == "tof"].set_index(["time_s", "station"])["value"]
    tdoa = m[m["kind"] == "tdoa"].set_index(["time_s", "station", "ref_station"])["value"]
    pairs, skipped = [], 0
    for r in bank.itertuples(index=False):
        z = (tof.get((r.time_s, r.serving)), tdoa.get((r.time_s, r.neighbour, r.serving)))
        ok = r.serving and r.neighbour and not r.tof_from_toa and None not in z
        pairs.append((r.serving, r.neighbour, float(z[0]), float(z[1])) if ok else None)
        skipped += bool(r.serving and r.neighbour) and not ok
    times = bank["time_s"].to_numpy(float)
    F, Q = _cv_matrices(times[None], 1.0)  # the trackers' default sigma_w
    truth = bank[["true_x_m", "true_y_m"]].to_numpy(float)
    stations = {str(s.station): (s.x_m, s.y_m) for s in log.stations.itertuples(index=False)}
    est = particle_filter(CampaignConfig(), stations, times, pairs, truth[0], F[0], Q[0],
                          num_particles=particles)
    e = np.linalg.norm(est - truth, axis=1)
    return {"median_m": float(np.median(e)), "p95_m": float(np.percentile(e, 95)),
            "share_beyond_60m": float(np.mean(e > 60.0)), "pairs_skipped": skipped}


def _throughput(devices: int, epochs: int, calls: int = 2) -> dict:
    from toapos.analysis.studies.tracking_nlos import TrackingNlosConfig, _fit_model, drive_log
    from toapos.analysis.track import track
    from toapos.models.nlos_drive import NlosDriveConfig, simulate_nlos_drive

    drive = NlosDriveConfig(route="random", duration_s=float(epochs - 1))
    model = _fit_model(TrackingNlosConfig(all_stations=drive, train_duration_s=1800.0))
    t0 = time.perf_counter()
    log = drive_log([simulate_nlos_drive(drive, 1000 + r) for r in range(devices)],
                    kinds=("tof", "toa"))
    build_s = time.perf_counter() - t0
    sig = {"toa": drive.sigma_los_m, "tof": float(np.sqrt(2.0) * drive.sigma_los_m)}
    rows = len(log.measurements)
    res = {"devices": devices, "epochs": epochs, "rows": rows, "log_build_s": build_s}
    for label, kw in (("gaussian_ekf", dict(sigma=sig)),
                      ("nlos_aware_ekf_stay_0.95", dict(error_model=model, nlos_stay=0.95)),
                      ("nlos_aware_ekf_stay_auto", dict(error_model=model))):
        times = []
        for _ in range(calls):  # the first call compiles; calls = 1: run_s includes compiling
            t0 = time.perf_counter()
            df = track(log, **kw)
            times.append(time.perf_counter() - t0)
        res[label] = {"first_call_s": times[0], "run_s": times[-1],
                      "run_includes_compile": calls == 1,
                      "epochs_per_s": devices * epochs / times[-1],
                      "p95_m": float(np.percentile(df["error_m"].dropna(), 95))}
    g = res["gaussian_ekf"]["run_s"]
    for label in ("nlos_aware_ekf_stay_0.95", "nlos_aware_ekf_stay_auto"):
        res[label]["time_over_gaussian"] = res[label]["run_s"] / g
    return res


def main(quick: bool = False) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    if quick:
        res = {"persistent_nlos": _persistent_nlos(2, 120.0, 600.0),
               "baselines": _baselines(2, 120.0),
               "campaign": _campaign((2,), particles=500),
               "throughput": _throughput(20, 100)}
    else:
        res = {"persistent_nlos": _persistent_nlos(10, 600.0, 3600.0),
               "baselines": _baselines(10, 600.0),
               "campaign": _campaign((2, 3, 4)),
               "throughput": _throughput(1000, 1000)}
    res["quick"] = quick
    write_result("tracking_quick" if quick else "tracking", res)
    return res


if __name__ == "__main__":
    import argparse
    import json

    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--throughput", nargs=2, type=int, metavar=("DEVICES", "EPOCHS"),
                        help="run only the throughput case at this size (the full run: 1000 1000)")
    parser.add_argument("--calls", type=int, default=2,
                        help="throughput: calls per tracker, the last one timed (1: the time "
                             "includes compiling; halves the run at 1000 x 1000)")
    parser.add_argument("--accuracy", action="store_true",
                        help="run only the accuracy cases (persistent NLOS, baselines, campaign)")
    parser.add_argument("--campaign", action="store_true",
                        help="run only the campaign case (seeds 2, 3, 4; with the Bayes reference)")
    args = parser.parse_args()
    if args.throughput or args.accuracy or args.campaign:
        import jax

        jax.config.update("jax_enable_x64", True)
    if args.throughput:
        res = {"throughput": _throughput(*args.throughput, calls=args.calls)}
        write_result(f"tracking_throughput_{args.throughput[0]}x{args.throughput[1]}", res)
        print(json.dumps(res, indent=2, default=float))
    elif args.campaign:
        res = {"campaign": _campaign((2, 3, 4))}
        write_result("tracking_campaign", res)
        print(json.dumps(res, indent=2, default=float))
    elif args.accuracy:
        res = {"persistent_nlos": _persistent_nlos(10, 600.0, 3600.0),
               "baselines": _baselines(10, 600.0), "campaign": _campaign((2, 3, 4))}
        write_result("tracking_accuracy", res)
        print(json.dumps(res, indent=2, default=float))
    else:
        print(json.dumps(main(quick=args.quick), indent=2, default=float))
