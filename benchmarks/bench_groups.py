"""Per-cell error models over a network: batched EM, Dask, against a scikit-learn loop.

10,000 cells x 200 rows, K = 2 (``benchmarks/_synthetic.py``: every cell its own LOS/NLOS
mixture, rows shuffled over 8 Parquet partitions, as a log sorted by time is), in one process:

* ``fit_groups(engine="local")`` (groups padded to bucket sizes, one vmapped EM per batch);
* ``fit_groups(engine="dask", workers=2)`` (a LocalCluster started and closed by the call;
  partitions read on the workers) -- its numbers must equal the local engine's;
* a plain scikit-learn loop, ``GaussianMixture(2).fit`` per cell (n_init=1, its defaults);

reported as ratios against the scikit-learn loop measured in the same run (targets: dask >= 5x,
aim 20x; local faster than the loop), and the share of cells whose log-likelihood is at least
scikit-learn's (minus 1e-6 relative).  The same for the realistic case: 2,000 cells of uneven
sizes (log-normal, 20 to 5,000 rows: a few busy cells, many quiet ones), local engine against the
scikit-learn loop.

The same fits as a user runs them (``toapos fit DIR --group-by cell``, fresh processes): the
local and the dask engine, each a first run that fills a new persistent compilation cache and a
second that loads from it, and two jobs against an existing two-worker cluster
(``--scheduler``), each against the same scikit-learn loop.

Model orders (``toapos select``, k = 1..10 on one cell of 2,000 rows): every order in one
compiled call (:func:`toapos.inference.batched.fit_em_orders`) against one ``fit_mixture`` per k
(what ``select`` did before, compilation included: each k is a new shape) and against a
scikit-learn loop over k; and a grouped ``select`` over 50 cells (shared compilation).

The network-scale case (10^7-10^8 rows in Parquet partitions, Dask, memory and a 100-worker
estimate) is ``benchmarks/bench_network_scale.py``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import write_result


def _sklearn_loop(frame) -> tuple[float, dict]:
    import warnings

    from sklearn.mixture import GaussianMixture

    t0 = time.perf_counter()
    out = {}
    for name, g in frame.groupby("cell", sort=True):
        x = g[["error_m"]].to_numpy()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm = GaussianMixture(2, random_state=0).fit(x)
        out[name] = float(gm.score(x) * len(x))
    return time.perf_counter() - t0, out


def _sklearn_orders(x: np.ndarray, orders) -> float:
    import warnings

    from sklearn.mixture import GaussianMixture

    t0 = time.perf_counter()
    for k in orders:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            GaussianMixture(k, random_state=0).fit(x)
    return time.perf_counter() - t0


def _orders(quick: bool) -> dict:
    """``select`` over k: one compiled call for all k vs one fit_mixture per k vs scikit-learn."""
    from benchmarks._synthetic import cell_errors
    from toapos.inference.batched import fit_em_orders
    from toapos.inference.mixture_fit import fit_mixture
    from toapos.inference.selection import select_components

    k_max = 4 if quick else 10
    orders = tuple(range(1, k_max + 1))
    x = cell_errors(1, 2000, seed=3)[["error_m"]].to_numpy()
    t0 = time.perf_counter()
    batched = fit_em_orders(x, orders, seed=0)
    t_batched = time.perf_counter() - t0
    t0 = time.perf_counter()
    loop = [fit_mixture(x[:, 0], k, method="em", seed=0) for k in orders]
    t_loop = time.perf_counter() - t0
    t_sk = _sklearn_orders(x, orders)
    diff = max(float(np.max(np.abs(a.means - b.means))) for a, b in zip(batched, loop,
                                                                          strict=True))
    cells = cell_errors(10 if quick else 50, 300, seed=4)
    t0 = time.perf_counter()
    for _, g in cells.groupby("cell"):
        select_components(g["error_m"].to_numpy(), k_max, method="em", seed=0)
    t_groups = time.perf_counter() - t0
    t_sk_groups = sum(_sklearn_orders(g[["error_m"]].to_numpy(), orders)
                      for _, g in cells.groupby("cell"))
    return {"k_max": k_max, "rows": len(x), "one_call_s": t_batched, "per_k_loop_s": t_loop,
            "sklearn_loop_s": t_sk, "per_k_over_one_call": t_loop / t_batched,
            "sklearn_over_one_call": t_sk / t_batched, "max_abs_mean_difference": diff,
            "grouped_cells": int(cells["cell"].nunique()), "grouped_select_s": t_groups,
            "grouped_sklearn_s": t_sk_groups, "grouped_sklearn_over_select": t_sk_groups / t_groups}


def _uneven(quick: bool) -> dict:
    """The realistic case: cells of very different sizes, local engine vs the sklearn loop."""
    import pandas as pd

    from benchmarks._synthetic import cell_errors
    from toapos.analysis.network import fit_groups

    rng = np.random.default_rng(11)
    num_cells = 100 if quick else 2000
    sizes = np.clip(np.exp(rng.normal(np.log(200), 1.0, num_cells)), 20, 5000).astype(int)
    frame = cell_errors(num_cells, sizes, seed=1)
    t_sk, sk = _sklearn_loop(frame)
    t0 = time.perf_counter()
    local = fit_groups(frame, "cell", num_components=2)
    t_local = time.perf_counter() - t0
    ll = pd.Series({k: r["log_likelihood"] for k, r in local.records.items()})
    ref = pd.Series(sk).reindex(ll.index).to_numpy()
    return {"num_cells": num_cells, "rows": int(sizes.sum()), "min_rows": int(sizes.min()),
            "max_rows": int(sizes.max()), "sklearn_loop_s": t_sk, "local_batched_s": t_local,
            "sklearn_over_local": t_sk / t_local,
            "share_loglik_at_least_sklearn": float(np.mean(ll.to_numpy() >= ref - 1e-6
                                                           * np.abs(ref)))}


def main(quick: bool = False) -> dict:
    import pandas as pd

    from benchmarks._synthetic import cell_errors
    from toapos.analysis.network import fit_groups

    num_cells = 200 if quick else 10_000
    frame = cell_errors(num_cells, 200, seed=0)
    results: dict = {"num_cells": num_cells, "rows_per_cell": 200, "num_components": 2}
    with tempfile.TemporaryDirectory(prefix="toapos-bench-groups-") as tmp:
        d = Path(tmp) / "cells"
        d.mkdir()
        for p in range(8):
            frame.iloc[p::8].to_parquet(d / f"part-{p}.parquet", index=False)
        t_sk, sk = _sklearn_loop(frame)
        t0 = time.perf_counter()
        local = fit_groups(d, "cell", num_components=2)
        t_local = time.perf_counter() - t0
        t0 = time.perf_counter()
        dask = fit_groups(d, "cell", num_components=2, engine="dask", workers=2)
        t_dask = time.perf_counter() - t0
        cli = _cli_runs(d, Path(tmp))
        results["cli"] = {name: {"first_s": a, "second_s": b, "sklearn_over_second": t_sk / b}
                          for name, (a, b) in cli.items()}
    same = all(dask.records[k][f] == r[f] for k, r in local.records.items()
               for f in ("weights", "means", "covariances", "log_likelihood"))
    ll = pd.Series({k: r["log_likelihood"] for k, r in local.records.items()})
    ref = pd.Series(sk).reindex(ll.index)
    at_least = float(np.mean(ll.to_numpy() >= ref.to_numpy() - 1e-6 * np.abs(ref.to_numpy())))
    rel = (ll.to_numpy() - ref.to_numpy()) / np.abs(ref.to_numpy())
    below = {f"{t:g}": int(np.sum(rel < -t)) for t in (1e-6, 1e-9, 1e-12, 0.0)}
    results.update({
        "sklearn_loop_s": t_sk, "local_batched_s": t_local, "dask_2_workers_s": t_dask,
        "sklearn_over_local": t_sk / t_local, "sklearn_over_dask": t_sk / t_dask,
        "dask_equals_local": bool(same), "cells_fitted": len(local.records),
        "share_loglik_at_least_sklearn": at_least,
        "cells_below_sklearn_by_relative_tolerance": below,
        "worst_loglik_gap_nats": float(np.min(ll.to_numpy() - ref.to_numpy())),
        "mean_loglik_gain_per_cell": float(np.mean(ll.to_numpy() - ref.to_numpy())),
    })
    results["uneven"] = _uneven(quick)
    results["orders"] = _orders(quick)
    summary = {k: results[k] for k in ("sklearn_over_local", "sklearn_over_dask",
                                       "dask_equals_local", "share_loglik_at_least_sklearn")}
    summary["uneven_sklearn_over_local"] = results["uneven"]["sklearn_over_local"]
    summary["uneven_share_loglik_at_least_sklearn"] = \
        results["uneven"]["share_loglik_at_least_sklearn"]
    for key in ("per_k_over_one_call", "sklearn_over_one_call", "grouped_sklearn_over_select"):
        summary[f"select_{key}"] = results["orders"][key]
    for name, rec in results["cli"].items():
        summary[f"cli_{name}_sklearn_over_second_run"] = rec["sklearn_over_second"]
    summary["targets"] = ("dask >= 5x the sklearn loop (aim 20x), identical to local; local "
                          "faster than the loop; select: one call for all k")
    results["summary"] = summary
    write_result("groups", results)
    return summary


def _cli_runs(d: Path, out_dir: Path) -> dict:
    """``toapos fit DIR --group-by cell`` as a user runs it, each in a fresh process: the local
    and the dask engine (``--workers 2``), each twice with one new persistent compilation cache
    (the first run compiles and fills it, the second loads from it), and twice against an
    existing two-worker cluster (``--scheduler``; the second job finds its programs already in
    the workers).  Wall seconds, interpreter and imports included."""
    import os
    import subprocess
    import sys

    from toapos.analysis.network import dask_client

    def run(args, env):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "toapos.cli", "fit", str(d), "--columns",
                        "error_m", "--group-by", "cell", "--components", "2", "--quiet", *args],
                       check=True, env=env, stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0

    out: dict = {}
    for name, extra in (("local", []), ("dask_workers_2", ["--engine", "dask", "--workers",
                                                           "2"])):
        env = {**os.environ, "TOAPOS_CACHE_DIR": str(out_dir / f"cache-{name}")}
        out[name] = [run([*extra, "--out", str(out_dir / f"{name}-{i}.parquet")], env)
                     for i in range(2)]
    env = {**os.environ, "TOAPOS_CACHE_DIR": str(out_dir / "cache-scheduler")}
    saved = dict(os.environ)
    os.environ.update(env)  # the cluster's workers inherit the cache settings
    os.environ.update({"JAX_COMPILATION_CACHE_DIR": env["TOAPOS_CACHE_DIR"],
                       "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                       "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1",
                       "JAX_ENABLE_X64": "1"})
    try:
        with dask_client(workers=2) as client:  # spawned workers, as the CLI starts them
            address = client.scheduler.address
            out["dask_scheduler"] = [run(["--engine", "dask", "--scheduler", address, "--out",
                                          str(out_dir / f"sched-{i}.parquet")], env)
                                     for i in range(2)]
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_groups")
    parser.add_argument("--uneven", action="store_true",
                        help="only the uneven-cells case (2,000 cells of 20-5,000 rows)")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.uneven:
        out = _uneven(quick=args.quick)
        write_result("groups_uneven", out)
    else:
        out = main(quick=args.quick)
    print(json.dumps(out, indent=2, default=float))
