"""Benchmark of the snapshot estimators (``toapos.inference.snapshot``).

* ``locate_robust_ml`` (issue 12): robust ML through ``toapos.locate`` against Gauss-Newton on
  20,000 5-station snapshots at 20 % and 25 % NLOS: time ratio (target <= 3), RMSE ratio
  (target <= 0.8) and agreement with the exhaustive grid multi-start on a subset
  (:func:`locate_pipeline`; ``python -m benchmarks.bench_positioning --locate-only`` runs only
  this part);

* throughput [problems/s] of vmapped Gauss-Newton on 100,000 snapshot problems and of ML under a
  LOS/NLOS mixture (6 TOA stations, a different device position per problem), compile time
  apart.  ML is multi-started from the grid search (:func:`~toapos.inference.snapshot.grid_starts`,
  what ``toapos.locate`` uses) on all 100,000 problems in chunks of 1,000, and from
  :func:`~toapos.inference.snapshot.spread_starts`
  of the GN estimate (8 starts) on 10,000.  A vmapped
  ``while_loop`` runs until the slowest problem of the batch stops: the median start needs 7
  Newton iterations, 0.3 % of the starts hit the cap of 50, so ML pays ~7x for its tail;
* efficiency in LOS: RMSE of ML / sqrt(mean tr CRLB) with i.i.d. Gaussian errors (target <= 1.1),
  for ML with the true (Gaussian) density and for ML with the robust mixture (misspecified here);
* robustness under NLOS contamination (20 % of the links, bias 20 m + Exp(mean 100 m)): RMSE and
  95 % error of robust ML (mixture fitted by EM to a sample of the errors, as the pipeline does)
  against Gaussian NLS -- reported as ratios measured in the same run.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import timed, write_result
from benchmarks._synthetic import pentagon_snapshots

SIGMA = 5.0
NLOS_SHARE = 0.2


def _network():
    ang = np.deg2rad(np.arange(0, 360, 72))
    ring = 700.0 * np.stack([np.cos(ang), np.sin(ang)], 1)
    return np.r_[np.zeros((1, 2)), ring]


def _problems(key, n, stations, nlos: bool):
    from toapos.models import measurements as mm

    k1, k2, k3, k4 = jax.random.split(key, 4)
    truth = jax.random.uniform(k1, (n, 2), minval=-400.0, maxval=400.0)
    spec = mm.make_spec(["toa"] * len(stations), stations)
    h = jax.vmap(mm.predict, in_axes=(0, None))(truth, spec)
    e = SIGMA * jax.random.normal(k2, h.shape)
    if nlos:
        lab = jax.random.bernoulli(k3, NLOS_SHARE, h.shape)
        e = e + lab * (20.0 + 100.0 * jax.random.exponential(k4, h.shape))
    return truth, spec, h + e, np.asarray(e)


def _rmse(est, truth):
    d = np.asarray(est) - np.asarray(truth)
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def _p95(est, truth):
    return float(np.percentile(np.linalg.norm(np.asarray(est) - np.asarray(truth), axis=1), 95))


def locate_pipeline(quick: bool = False) -> dict:
    """``toapos.locate`` robust ML against Gauss-Newton on 20,000 5-station snapshots (issue 12).

    Time per problem of ``locate(estimator="ml", error_model=fit)`` (a K = 3 EM fit of the true
    errors) over that of ``locate(estimator="gn")``, each the fastest of three calls after a
    first (compile excluded; the same rule for both, so a busy machine disturbs either alike), at
    20 % and 25 % NLOS links; the robust-vs-Gaussian RMSE ratio; and on a subset the exhaustive
    solve (``ml_search="all"``: grid multi-start of every epoch) as the accuracy reference --
    the share of epochs whose objective is above the exhaustive one and both RMSEs.
    """
    import math
    import time

    from toapos.analysis.locate import locate
    from toapos.inference.mixture_fit import fit_mixture

    n = 2_000 if quick else 20_000
    n_ref = 500 if quick else 2_000
    out = {"num_problems": n, "num_stations": 5, "target_time_ratio": 3.0,
           "target_rmse_ratio": 0.8}
    rng = np.random.default_rng(12)

    def second(fn, repeats=3):  # the fastest of ``repeats`` calls after a first (compile)
        res = fn()
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = fn()
            best = min(best, time.perf_counter() - t0)
        return best, res

    def rmse(table):
        return float(np.sqrt(np.mean(table["error_m"].to_numpy() ** 2)))

    for share in (0.2, 0.25):
        log, _, e = pentagon_snapshots(rng, n, share, SIGMA)
        fit = fit_mixture(rng.choice(e.ravel(), 5000, replace=False), 3, method="em", seed=0)
        t_gn, gn = second(lambda log=log: locate(log, estimator="gn"))
        t_ml, ml = second(lambda log=log, fit=fit: locate(log, estimator="ml", error_model=fit))
        head = log._replace(measurements=log.measurements.iloc[:5 * n_ref])
        ref = locate(head, estimator="ml", error_model=fit, ml_search="all")
        out[f"nlos_{int(share * 100)}"] = {
            "gn_s": t_gn, "ml_s": t_ml, "time_ratio_ml_over_gn": t_ml / t_gn,
            "rmse_gn_m": rmse(gn), "rmse_ml_m": rmse(ml),
            "rmse_ratio_ml_over_gn": rmse(ml) / rmse(gn),
            "exhaustive_subset": {
                "num_problems": n_ref,
                "rmse_ml_exhaustive_m": rmse(ref),
                "rmse_ml_m": rmse(ml.iloc[:n_ref]),
                "max_position_difference_m": float(np.max(np.hypot(
                    ml["x_m"].to_numpy()[:n_ref] - ref["x_m"].to_numpy(),
                    ml["y_m"].to_numpy()[:n_ref] - ref["y_m"].to_numpy()))),
                "share_positions_within_1m": float(np.mean(np.hypot(
                    ml["x_m"].to_numpy()[:n_ref] - ref["x_m"].to_numpy(),
                    ml["y_m"].to_numpy()[:n_ref] - ref["y_m"].to_numpy()) < 1.0)),
            },
        }
    return out


def main(quick: bool = False) -> dict:
    from toapos.analysis.bounds import crlb
    from toapos.inference import snapshot as st
    from toapos.inference.mixture_fit import fit_mixture
    from toapos.models.noise import GaussianNoise, MixtureNoise, los_nlos_params, mixture_params

    jax.config.update("jax_enable_x64", True)
    n = 5_000 if quick else 100_000
    n_ml = 2_000 if quick else 10_000
    n_grid = 300 if quick else 100_000  # grid-started ML (what toapos.locate runs), chunked
    chunk = 300 if quick else 1_000  # the 31 x 31 grid search holds ~2.5 GB per 1,000
    stations = _network()
    m = len(stations)
    gauss = GaussianNoise(SIGMA**2 * jnp.eye(m))

    def rows(p):
        return MixtureNoise(jax.tree.map(lambda a: jnp.broadcast_to(a, (m,) + a.shape), p))

    start = jnp.zeros(2)
    gn = jax.jit(jax.vmap(lambda y, spec: st.gauss_newton(y, spec, gauss, start),
                          in_axes=(0, None)))

    @partial(jax.jit, static_argnames=("grid",))
    def ml(y, spec, t0, noise, grid=False):
        def one(yy, tt):
            starts = (st.grid_starts(yy, spec, noise, tt, num_grid=31, num_best=6) if grid
                      else st.spread_starts(tt, spec))
            return st.maximum_likelihood(yy, spec, noise, starts)

        return jax.vmap(one)(y, t0)

    key = jax.random.PRNGKey(0)
    k_los, k_nlos = jax.random.split(key)

    # --- LOS: throughput and efficiency ---------------------------------------------------
    truth, spec, y, _ = _problems(k_los, n, stations, nlos=False)
    t_gn = timed(gn, y, spec, repeats=2)
    r_gn = t_gn.pop("result")
    robust = rows(los_nlos_params(SIGMA, NLOS_SHARE, 70.0, 60.0))
    t_ml = timed(ml, y[:n_ml], spec, r_gn.theta[:n_ml], robust, repeats=1)
    r_ml = t_ml.pop("result")
    r_mlg = ml(y[:n_ml], spec, r_gn.theta[:n_ml],
               rows(mixture_params([1.0], [[0.0]], [[[SIGMA**2]]])))
    bound = jax.vmap(lambda t: jnp.trace(crlb(t, spec, gauss)))(truth)
    sqrt_crlb = float(np.sqrt(np.mean(np.asarray(bound))))
    sqrt_crlb_ml = float(np.sqrt(np.mean(np.asarray(bound[:n_ml]))))
    truth_ml = truth[:n_ml]
    def ml_grid_all(yy, tt):
        """All n_grid problems in chunks of ``chunk`` (one compilation; the host loops)."""
        out = [ml(yy[i:i + chunk], spec, tt[i:i + chunk], robust, grid=True)
               for i in range(0, yy.shape[0], chunk)]
        return jax.block_until_ready(out)

    t_grid = timed(ml_grid_all, y[:n_grid], r_gn.theta[:n_grid], repeats=0)
    t_grid.pop("result")  # run_s = the one pass, compilation of the chunk included

    # --- NLOS contamination: robust ML vs Gaussian NLS -------------------------------------
    truth_n, _, y_n, e_n = _problems(k_nlos, n, stations, nlos=True)
    sample = np.random.default_rng(0).choice(e_n.ravel(), 5000, replace=False)
    fit = fit_mixture(sample, 3, method="em", seed=0)
    from toapos.models.mixture import MixtureParams

    fitted = rows(MixtureParams(jnp.asarray(fit.weights), jnp.asarray(fit.means),
                                jnp.asarray(fit.covariances)))
    g_n = gn(y_n, spec)
    m_n = ml(y_n[:n_ml], spec, g_n.theta[:n_ml], fitted)
    g_ml, t_ml_n = g_n.theta[:n_ml], truth_n[:n_ml]
    n_sub = 300 if quick else 2_000  # NLOS comparison with grid starts on a subset
    m_ng = ml(y_n[:n_sub], spec, g_n.theta[:n_sub], fitted, grid=True)

    payload = {
        "locate_robust_ml": locate_pipeline(quick),
        "num_problems": n,
        "num_stations": m,
        "sigma_m": SIGMA,
        "gn": {"first_call_s": t_gn["first_call_s"], "run_s": t_gn["run_s"],
               "problems_per_s": n / t_gn["run_s"],
               "converged_share": float(np.mean(r_gn.converged))},
        "ml_mixture_spread_starts": {"num_problems": n_ml, "first_call_s": t_ml["first_call_s"],
                                     "run_s": t_ml["run_s"], "problems_per_s": n_ml / t_ml["run_s"],
                                     "num_starts": 8},
        "ml_mixture_grid_starts": {"num_problems": n_grid, "first_call_s": t_grid["first_call_s"],
                                   "run_s": t_grid["run_s"],
                                   "problems_per_s": n_grid / t_grid["run_s"]},
        "los": {
            "sqrt_mean_trace_crlb_m": sqrt_crlb,
            "rmse_gn_m": _rmse(r_gn.theta, truth),
            "sqrt_mean_trace_crlb_ml_subset_m": sqrt_crlb_ml,
            "rmse_ml_gaussian_density_m": _rmse(r_mlg.theta, truth_ml),
            "rmse_ml_robust_mixture_m": _rmse(r_ml.theta, truth_ml),
            "ratio_ml_gaussian_to_crlb": _rmse(r_mlg.theta, truth_ml) / sqrt_crlb_ml,
            "ratio_ml_robust_to_crlb": _rmse(r_ml.theta, truth_ml) / sqrt_crlb_ml,
            "ratio_gn_to_crlb": _rmse(r_gn.theta, truth) / sqrt_crlb,
            "target_ratio": 1.1,
        },
        "nlos": {
            "nlos_share": NLOS_SHARE,
            "fitted_mixture": {"weights": np.asarray(fit.weights).tolist(),
                               "means": np.asarray(fit.means).ravel().tolist(),
                               "variances": np.asarray(fit.covariances).ravel().tolist()},
            "num_problems": n_ml,
            "rmse_gn_m": _rmse(g_ml, t_ml_n),
            "rmse_ml_m": _rmse(m_n.theta, t_ml_n),
            "rmse_ratio_ml_over_gn": _rmse(m_n.theta, t_ml_n) / _rmse(g_ml, t_ml_n),
            "p95_ratio_ml_over_gn": _p95(m_n.theta, t_ml_n) / _p95(g_ml, t_ml_n),
            "grid_started_subset": {
                "num_problems": n_sub,
                "rmse_ratio_ml_over_gn": _rmse(m_ng.theta, truth_n[:n_sub])
                / _rmse(g_n.theta[:n_sub], truth_n[:n_sub]),
                "p95_ratio_ml_over_gn": _p95(m_ng.theta, truth_n[:n_sub])
                / _p95(g_n.theta[:n_sub], truth_n[:n_sub]),
            },
        },
    }
    write_result("positioning", payload)
    return payload


if __name__ == "__main__":
    import json
    import sys

    if "--locate-only" in sys.argv:
        jax.config.update("jax_enable_x64", True)
        print(json.dumps(locate_pipeline("--quick" in sys.argv), indent=2, default=float))
    else:
        print(json.dumps(main("--quick" in sys.argv), indent=2, default=float))
