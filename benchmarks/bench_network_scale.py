"""Network scale (issue 9): a synthetic network log fitted per cell, end to end, on Dask.

The log (``benchmarks/_synthetic.py``, :func:`~benchmarks._synthetic.network_log`) is written
as time-ordered Parquet partitions, one at a time, under the system temporary directory (never
the whole log in memory; removed afterwards): ``num_cells`` cells of uneven sizes (log-normal
shares, at most 12x the mean), each its own LOS/NLOS mixture of 2 components and a share of
gross outliers (up to 1 %).  It is fitted through the public route,
``fit_groups(DIR, "cell", num_components=2, engine="dask", client=...)`` on a two-worker
``LocalCluster`` (what ``toapos fit DIR --group-by cell --components 2 --engine dask --workers 2
--out fits.parquet`` runs), with a fresh persistent compilation cache shared by the workers.

Reported: the time of each phase, the peak resident memory of the client and of each worker
(sampled every 0.2 s; against the partition size and the log size), the per-partition costs
from Dask's task stream (read + validate + split into buckets, the transfer of the pieces, the
fit per bucket and per row, the compile time per worker from JAX's monitoring events), and a
paper estimate of the same log on a 100-worker cluster from those costs (the model is in
:func:`estimate`).  The fits are checked against the generator's truth per cell (the LOS
component's mean within its standard error) and a few cells against scikit-learn.

``python -m benchmarks bench_network_scale`` (``make bench``) runs 10^6 rows (``--quick``:
2 x 10^5); ``python -m benchmarks.bench_network_scale --rows 100000000`` the full size.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks._common import write_result

# The paper cluster (estimate): workers, and the network bandwidth per worker assumed for the
# shuffle of the pieces [bytes/s].
CLUSTER_WORKERS = 100
CLUSTER_BANDWIDTH = 1e9 / 8 * 10 * 0.5  # 10 Gbit/s links at half their rate


class _PeakRSS:
    """Peak resident memory [MiB] of this process and of its descendants, sampled."""

    def __init__(self, period: float = 0.2):
        import psutil

        self._me = psutil.Process()
        self.period = period
        self.peak: dict[int, float] = {}
        self.samples: list[tuple[float, int, float]] = []  # (time.time(), pid, MiB)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _sample(self) -> None:
        import psutil

        procs = [self._me]
        try:
            procs += self._me.children(recursive=True)
        except psutil.Error:
            pass
        for p in procs:
            try:
                mb = p.memory_info().rss / 2**20
            except psutil.Error:
                continue
            self.peak[p.pid] = max(self.peak.get(p.pid, 0.0), mb)
            self.samples.append((time.time(), p.pid, mb))

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(self.period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._sample()


def _compile_listener():
    """On a worker: sum JAX's trace, lowering and compile durations into a module global."""
    import jax.monitoring

    import benchmarks.bench_network_scale as me

    me._COMPILE_S = {"trace": 0.0, "lower": 0.0, "compile": 0.0, "count": 0, "programs": {}}
    events = {"/jax/core/compile/jaxpr_trace_duration": "trace",
              "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
              "/jax/core/compile/backend_compile_duration": "compile"}

    def listen(event, seconds, **kw):
        name = events.get(event)
        if name:
            me._COMPILE_S[name] += seconds
            if name == "compile":
                me._COMPILE_S["count"] += 1
                fun = str(kw.get("fun_name", "?"))
                me._COMPILE_S["programs"][fun] = me._COMPILE_S["programs"].get(fun, 0.0) \
                    + seconds

    jax.monitoring.register_event_duration_secs_listener(listen)


def _compile_seconds():
    import benchmarks.bench_network_scale as me

    return dict(getattr(me, "_COMPILE_S", {}))


def _task_costs(stream: list[dict]) -> dict:
    """Per task kind (the function's name): count, total compute seconds, mean, max, and the
    seconds spent transferring its inputs."""
    out: dict[str, dict] = {}
    for t in stream:
        key = t["key"]
        key = key[0] if isinstance(key, tuple) else key
        name = str(key).split("-", 1)[0]
        rec = out.setdefault(name, {"count": 0, "compute_s": 0.0, "max_s": 0.0,
                                    "transfer_s": 0.0})
        for ss in t.get("startstops", ()):
            d = ss["stop"] - ss["start"]
            if ss["action"] == "compute":
                rec["compute_s"] += d
                rec["max_s"] = max(rec["max_s"], d)
            elif ss["action"] == "transfer":
                rec["transfer_s"] += d
        rec["count"] += 1
    for rec in out.values():
        rec["mean_s"] = rec["compute_s"] / max(1, rec["count"])
    return out


def estimate(costs: dict, compile_s: dict, *, num_rows: int, num_partitions: int,
             num_programs: int, serial_s: float, workers: int = CLUSTER_WORKERS,
             bandwidth: float = CLUSTER_BANDWIDTH) -> dict:
    """Paper estimate of the same log on ``workers`` workers from the measured costs.

    Model (seconds; P partitions, W workers): ``T = serial + read + shuffle + compile + fit``:

    * serial: what the client does alone, measured here -- the first partition read before the
      others (its columns are the reference), the group counts, the plan (``serial_s``);
    * read: ``ceil(P / W)`` rounds of the mean measured read + validate task and of the mean
      split task (each worker reads and splits its own partitions);
    * shuffle: every row's value and group code (12 bytes) leaves its reading worker with
      probability ``1 - 1/W``; each worker sends and receives ``12 N / W`` bytes at
      ``bandwidth``;
    * compile: each program (padded size) is compiled once on the cluster (the shared
      persistent cache) and traced on every worker that runs it: the critical path is one
      program's compilation (measured: all workers' compile seconds / programs) plus the
      tracing of every program on one worker (measured per program);
    * fit: the measured EM worker-seconds (fit tasks minus compilation and tracing) / W.

    Gathering and writing the records is in ``serial`` only as far as it was measured (the
    write of fits.parquet); it does not shrink with W.
    """
    read = costs["read"]
    split = costs.get("split", {"mean_s": 0.0})
    fit = costs["fit"]
    compile_total = sum(c.get("compile", 0.0) for c in compile_s.values())
    trace_total = sum(c.get("trace", 0.0) + c.get("lower", 0.0) for c in compile_s.values())
    n_workers_measured = max(1, len(compile_s))
    per_program = compile_total / max(1, num_programs)
    trace_per_program = trace_total / n_workers_measured / max(1, num_programs)
    em_s = max(0.0, fit["compute_s"] - compile_total - trace_total)
    rounds = -(-max(0, num_partitions - 1) // workers)
    t_read = rounds * read["mean_s"] + -(-num_partitions // workers) * split["mean_s"]
    t_shuffle = 12.0 * num_rows * (1 - 1 / workers) / workers / bandwidth
    t_compile = per_program + num_programs * trace_per_program
    t_fit = em_s / workers
    total = serial_s + read["mean_s"] + t_read + t_shuffle + t_compile + t_fit
    return {"workers": workers, "bandwidth_bytes_s": bandwidth, "serial_s": serial_s,
            "first_read_s": read["mean_s"], "read_split_s": t_read, "shuffle_s": t_shuffle,
            "compile_s": t_compile, "compile_per_program_s": per_program,
            "trace_per_program_s": trace_per_program, "em_worker_s": em_s, "fit_s": t_fit,
            "total_s": total}


def _classify(costs: dict) -> dict:
    """Task kinds grouped into the phases of :func:`estimate`."""
    kinds = {"read": ("_read_compact",), "split": ("_split_tasks",),
             "fit": ("_fit_task", "_fit_task_shipped", "_compile_task")}
    out = {}
    for phase, names in kinds.items():
        recs = [costs[n] for n in names if n in costs]
        out[phase] = {"count": sum(r["count"] for r in recs),
                      "compute_s": sum(r["compute_s"] for r in recs),
                      "transfer_s": sum(r["transfer_s"] for r in recs),
                      "max_s": max((r["max_s"] for r in recs), default=0.0)}
        out[phase]["mean_s"] = out[phase]["compute_s"] / max(1, out[phase]["count"])
    known = {n for names in kinds.values() for n in names}
    rest = [r for n, r in costs.items() if n not in known]
    out["small"] = {"count": sum(r["count"] for r in rest),
                    "compute_s": sum(r["compute_s"] for r in rest),
                    "transfer_s": sum(r["transfer_s"] for r in rest)}
    return out


def _truth_check(fits, truth, min_rows: int = 500) -> dict:
    """Each fitted cell's LOS component (the lower mean) against the generator's: the error in
    units of its standard error ``s0 / sqrt(n_LOS)``; the NLOS weight against ``w1``."""
    t = truth.set_index("cell")
    z, dw, n_cells = [], [], 0
    for name, rec in fits.records.items():
        if rec["n"] < min_rows:
            continue
        n_cells += 1
        m = np.asarray(rec["means"])[:, 0]
        w = np.asarray(rec["weights"])
        lo = int(np.argmin(m))
        row = t.loc[name]
        n_los = rec["n"] * (1 - row["p_out"]) * (1 - row["w1"])
        z.append((m[lo] - row["mu0"]) / (row["s0"] / np.sqrt(n_los)))
        dw.append(w[1 - lo] - row["w1"])
    z, dw = np.abs(np.asarray(z)), np.abs(np.asarray(dw))
    return {"cells_checked": n_cells, "min_rows": min_rows,
            "los_mean_abs_z_median": float(np.median(z)) if n_cells else float("nan"),
            "los_mean_within_4_se": float(np.mean(z < 4)) if n_cells else float("nan"),
            "nlos_weight_abs_error_median": float(np.median(dw)) if n_cells else float("nan"),
            "nlos_weight_within_0.05": float(np.mean(dw < 0.05)) if n_cells else float("nan")}


def _sklearn_check(fits, directory: Path, names: list[str], truth) -> list[dict]:
    """A few cells against scikit-learn ``GaussianMixture(2, n_init=4)`` on the same cell's
    inliers (the rows within 8 robust sd of the median, the gross-outlier rule of N-36): the
    largest difference of the sorted means [m] and weights, each fit's LOS mean against the
    truth, and the inliers' log-likelihood under each fit's two Gaussians (toapos's weights
    renormalised without the background)."""
    import warnings

    import pandas as pd
    from scipy.special import logsumexp
    from scipy.stats import norm
    from sklearn.mixture import GaussianMixture

    from toapos.inference.em import GROSS_OUTLIER_SDS

    t = truth.set_index("cell")
    frame = pd.read_parquet(directory, columns=["cell", "error_m"],
                            filters=[("cell", "in", names)])
    out = []
    for name in names:
        x = frame.loc[frame["cell"].astype(str) == name, "error_m"].to_numpy()
        med = np.median(x)
        s = 1.4826 * np.median(np.abs(x - med))
        inl = x[np.abs(x - med) <= GROSS_OUTLIER_SDS * s][:, None]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm = GaussianMixture(2, n_init=4, random_state=0, tol=1e-6, max_iter=500).fit(inl)
        rec = fits.records[name]
        order_t = np.argsort(np.asarray(rec["means"])[:, 0])
        order_s = np.argsort(gm.means_[:, 0])
        mt = np.asarray(rec["means"])[order_t, 0]
        vt = np.asarray(rec["covariances"])[order_t, 0, 0]
        ms = gm.means_[order_s, 0]
        wt = np.asarray(rec["weights"])[order_t]
        wt = wt / wt.sum()
        ws = gm.weights_[order_s]
        ll_t = float(np.sum(logsumexp(np.log(wt) + norm.logpdf(inl, mt, np.sqrt(vt)), axis=1)))
        ll_s = float(gm.score(inl) * len(inl))
        out.append({"cell": name, "n": int(len(x)), "inliers": int(len(inl)),
                    "max_abs_mean_diff_m": float(np.max(np.abs(mt - ms))),
                    "max_abs_weight_diff": float(np.max(np.abs(wt - ws))),
                    "los_mean_truth": float(t.loc[name, "mu0"]),
                    "los_mean_toapos": float(mt[0]), "los_mean_sklearn": float(ms[0]),
                    "inlier_loglik_toapos_minus_sklearn": ll_t - ll_s})
    return out


def run(num_rows: int, rows_per_partition: int, num_cells: int, *, workers: int = 2,
        seed: int = 0) -> dict:
    """Generate, fit and measure one log (see the module docstring)."""
    from distributed import get_task_stream

    from benchmarks._synthetic import network_log
    from toapos.analysis import network as net

    tmp = Path(tempfile.mkdtemp(prefix="toapos-network-scale-"))
    saved = dict(os.environ)
    try:
        t0 = time.perf_counter()
        paths, truth = network_log(tmp / "log", num_rows, rows_per_partition,
                                   num_cells=num_cells, seed=seed)
        t_gen = time.perf_counter() - t0
        disk_mb = sum(p.stat().st_size for p in paths) / 2**20
        cache = tmp / "jax-cache"  # a fresh persistent cache, shared by the workers (as the CLI)
        os.environ.update({"JAX_COMPILATION_CACHE_DIR": str(cache),
                           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1",
                           "JAX_ENABLE_X64": "1"})
        with _PeakRSS() as rss:
            t0 = time.perf_counter()
            with net.dask_client(workers=workers) as client:
                t_start = time.perf_counter() - t0
                pids = client.run(os.getpid)
                client.run(_compile_listener)
                base = {p: rss.peak.get(p, 0.0) for p in pids.values()}
                t0 = time.perf_counter()
                with get_task_stream(client) as ts:
                    fits = net.fit_groups(tmp / "log", "cell", num_components=2,
                                          engine="dask", client=client)
                t_fit = time.perf_counter() - t0
                compile_s = client.run(_compile_seconds)
                t0 = time.perf_counter()
                net.write_fits(tmp / "fits.parquet", fits)
                t_write = time.perf_counter() - t0
            stream = ts.data
        peak_client = rss.peak.get(os.getpid(), 0.0)
        peak_workers = {str(a): rss.peak.get(p, 0.0) for a, p in pids.items()}
        # the peak before the first fit task starts (reading, counting, planning) and after
        fit_start = min((t["startstops"][0]["start"] for t in stream
                         if str(t["key"]).startswith("_fit_task") and t.get("startstops")),
                        default=float("inf"))
        peak_phase = {str(a): {"read": max((m for t, q, m in rss.samples
                                            if q == p and t < fit_start), default=0.0),
                               "fit": max((m for t, q, m in rss.samples
                                           if q == p and t >= fit_start), default=0.0)}
                      for a, p in pids.items()}
        idle_workers = {str(a): base[p] for a, p in pids.items()}
        costs = _task_costs(stream)
        phases = _classify(costs)
        worker_busy = sum(r["compute_s"] for r in costs.values())
        # the client alone: wall time before the first fit task starts beyond the reads
        first_fit = min((t["startstops"][0]["start"] for t in stream
                         if str(t["key"]).startswith("_fit_task") and t.get("startstops")),
                        default=None)
        first_start = min((ss["start"] for t in stream for ss in t.get("startstops", ())),
                          default=None)
        serial_s = 0.0 if first_fit is None else max(
            0.0, (first_fit - first_start) - phases["read"]["compute_s"] / workers
            - phases["split"]["compute_s"] / workers) + t_write
        num_programs = costs.get("_fit_task", {"count": 0})["count"]
        est = estimate(phases, compile_s, num_rows=num_rows, num_partitions=len(paths),
                       num_programs=num_programs, serial_s=serial_s)
        sizes = truth["rows"].to_numpy()
        big = list(truth.sort_values("rows")["cell"].iloc[[-1, len(truth) // 2, len(truth) // 10]])
        check = _truth_check(fits, truth)
        sk = _sklearn_check(fits, tmp / "log", [c for c in big if c in fits.records], truth)
    finally:
        os.environ.clear()
        os.environ.update(saved)
        shutil.rmtree(tmp, ignore_errors=True)
    part_mb = disk_mb / len(paths)
    return {
        "num_rows": num_rows, "num_cells": num_cells, "num_partitions": len(paths),
        "rows_per_partition": rows_per_partition, "workers": workers,
        "cell_rows_expected_min_median_max": [float(sizes.min()), float(np.median(sizes)),
                                              float(sizes.max())],
        "disk_mb": disk_mb, "partition_disk_mb": part_mb,
        "value_column_mb": num_rows * 8 / 2**20,
        "generate_s": t_gen, "cluster_start_s": t_start, "fit_s": t_fit, "write_s": t_write,
        "cells_fitted": len(fits.records), "cells_failed": len(fits.failed),
        "peak_rss_client_mb": peak_client, "peak_rss_workers_mb": peak_workers,
        "peak_rss_workers_by_phase_mb": peak_phase,
        "rss_workers_idle_mb": idle_workers,
        "tasks": costs, "phases": phases, "worker_busy_s": worker_busy,
        "compile_s_per_worker": {str(a): c for a, c in compile_s.items()},
        "serial_s": serial_s, "num_programs": num_programs,
        "fit_worker_s_per_million_rows": phases["fit"]["compute_s"] / num_rows * 1e6,
        "read_s_per_partition": phases["read"]["mean_s"],
        "estimate_100_workers": est,
        "truth": check, "sklearn": sk,
    }


def main(quick: bool = False, rows: int | None = None, rows_per_partition: int | None = None,
         num_cells: int | None = None) -> dict:
    rows = rows or (200_000 if quick else 1_000_000)
    part = rows_per_partition or min(2_000_000, max(1, rows // 10))
    cells = num_cells or (2_000 if rows <= 1_000_000 else 20_000)
    result = run(rows, part, cells)
    name = "network_scale" if rows <= 1_000_000 else f"network_scale_{rows:.0e}".replace("+", "")
    summary = {k: result[k] for k in ("num_rows", "num_cells", "num_partitions", "fit_s",
                                      "peak_rss_client_mb", "cells_fitted", "cells_failed")}
    summary["peak_rss_worker_mb_max"] = max(result["peak_rss_workers_mb"].values())
    summary["estimate_100_workers_s"] = result["estimate_100_workers"]["total_s"]
    summary["los_mean_within_4_se"] = result["truth"]["los_mean_within_4_se"]
    result["summary"] = summary
    write_result(name, result)
    return summary


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_network_scale")
    parser.add_argument("--rows", type=int, help="rows of the log (default 10^6)")
    parser.add_argument("--partition-rows", type=int, help="rows per partition")
    parser.add_argument("--cells", type=int, help="cells (default 20,000 above 10^6 rows)")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    out = main(args.quick, args.rows, args.partition_rows, args.cells)
    print(json.dumps(out, indent=2, default=float))
