"""Per-group error models for a whole network, on one machine or on a Dask cluster (issue 9).

An operator's log holds millions of measurements over thousands of cells, and the error model
that matters is per cell (or cell x role x kind).  :func:`fit_groups` fits one mixture per group
of a table (a file, a directory or a glob of CSV/Parquet files, or a DataFrame) and returns the
records of ``fit.json`` (:func:`toapos.inference.mixture_fit.fit_record`, plus ``n``).

Engines (the numbers do not depend on the engine):

* ``"local"``: the table is read in this process (:func:`toapos.io.read_grouped_values`) and the
  groups are fitted one after another.
* ``"dask"``: on a ``distributed`` cluster -- an existing one (``client=`` or ``scheduler=``
  ADDRESS; nothing is started) or a ``LocalCluster`` of ``workers`` processes started and shut
  down here.  Each file (partition) is read by a worker (:func:`toapos.io.read_values_part`)
  and kept compact (:class:`CompactPart`: the group names once, an int32 code per row) or
  spilled to a shuffle directory (:class:`SpilledPart`, [N-78]); the client sums the
  partitions' group counts and plans the fit tasks (:func:`plan_tasks`, [N-71]):
  each task is a set of groups of one padded size -- the size the local engine gives them --
  and one group count per compiled call, so a task is one compiled program.  Every partition
  is split by task, and every task (the pieces of all partitions, in file order) is fitted on a
  worker.  Each program is compiled once per cluster, by one worker (a compile task per
  program, submitted first, so the workers compile different programs side by side); its
  executable is sent to every worker and the program's fit tasks load it instead of compiling
  it ([N-80]; a program in the persistent compilation cache is read from there by every
  worker, [N-76]).  The client gathers the records.  Within a group the rows keep the file
  order, so each group sees exactly the data, in exactly the order, and the padding the local
  engine gives it: identical fits.

Groups with more rows than ``large_group_rows`` are fitted by **map-reduce EM** instead
(:func:`mapreduce_em`): the group's rows stay in their partitions, every iteration each partition
returns the sufficient statistics of its rows (per restart and component: sum of
responsibilities, of r x, of r x x^T, and the log-likelihood), and the client sums them (in
partition order) and takes the M-step (6.10a-d).  Both engines run it over the same chunks, so
they agree exactly; it computes the same iteration as :func:`toapos.inference.em.run_em` up to
round-off.

A group that cannot be fitted (fewer rows than the mixture has parameters, constant values) is
reported in ``GroupFits.failed`` with its reason; the other groups are fitted.

Processes: workers are started with the ``spawn`` method (``distributed``'s
``multiprocessing-method``), never forked from a process whose JAX runtime already runs threads;
they compute in the client's float precision (``jax_enable_x64`` is passed to every task).

Memory: a read task holds one partition while reading it (about 160 bytes per row of the
partition at its peak), then -- with a shuffle directory [N-78], the default when the workers
run on this machine -- writes its values, sorted by group, to a file there and keeps only the
group names and counts; a fit task reads its groups' rows back from the files and holds at
most about :data:`TASK_ROWS` padded rows; its records leave the worker once gathered.  The
client holds the group counts and the fit records only.  Peak memory per worker is therefore
set by the partition size and the task size, not by the log (docs/network.md has the rule and
the measured figures).  Without a shuffle directory the workers keep the compact values in
memory (12 bytes per row of a 1-D log, shared among the workers) until their task is fitted.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from toapos.io import (
    GroupedValues,
    InputError,
    ValuesPart,
    combine_value_parts,
    frame_values_part,
    read_values_part,
    table_files,
)

__all__ = ["ENGINES", "GroupFits", "dask_client", "fit_groups", "mapreduce_em"]

ENGINES = ("local", "dask")


class GroupFits(NamedTuple):
    """Fits of every group of a table.

    Fields:
        records: ``{group: fit.json record}`` of the fitted groups (name order), each with ``n``
            (rows fitted) besides the fields of :func:`~toapos.inference.mixture_fit.fit_record`.
        failed: ``{group: {"n": rows, "error": reason}}`` of the groups that could not be fitted.
        skipped: rows left out because a value was empty.
        columns: the value columns; group_by: the group column (None: one group ``all``).
        engine: ``"local"`` or ``"dask"``.
    """

    records: dict[str, dict]
    failed: dict[str, dict]
    skipped: int
    columns: list[str]
    group_by: str | None
    engine: str


# ----------------------------------------------------------------------------------------------
# One group
# ----------------------------------------------------------------------------------------------


def _use_x64(x64: bool) -> None:
    import jax

    if bool(jax.config.jax_enable_x64) != x64:
        jax.config.update("jax_enable_x64", x64)


def _fit_one(x: np.ndarray, options: dict) -> dict:
    """fit.json record of one group (plus ``n``), or ``{"n", "error"}`` when it cannot be fitted."""
    from toapos.inference.mixture_fit import fit_mixture, fit_record

    data = x[:, 0] if x.shape[1] == 1 else x
    kw = {k: v for k, v in options.items() if k not in ("num_components", "method")}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            fit = fit_mixture(data, options["num_components"], method=options["method"], **kw)
    except ValueError as err:
        return {"n": int(len(x)), "error": str(err)}
    record = {**fit_record(fit), "n": int(len(x))}
    if fit.info.get("num_gross_outliers"):
        record["num_gross_outliers"] = int(fit.info["num_gross_outliers"])
    notes = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    if notes:
        record["warning"] = notes[0]
    return record


_BATCHED = {"num_components", "method", "seed", "num_restarts", "init", "max_iter", "tol",
            "reg_covar", "outliers"}


def _batched_records(groups: list[np.ndarray], options: dict, tick,
                     bucket: int | None = None) -> list[dict]:
    """fit.json records of many groups by :func:`toapos.inference.batched.fit_em_groups`, the
    same fields (and the same collapsed-component warning) as :func:`_fit_one`."""
    from toapos.inference.batched import fit_em_groups
    from toapos.inference.fit_result import (
        collapsed_components,
        information_criteria,
        warn_collapsed,
    )

    outliers = options.get("outliers", "uniform")
    fits = fit_em_groups(groups, options["num_components"], tick=tick, **_batched_kw(options),
                         **({} if bucket is None else {"bucket": bucket[0], "batch": bucket[1]}))
    fitted = [fit for fit in fits if "error" not in fit]  # one eigvalsh for all their components
    smallest = iter(np.linalg.eigvalsh(np.stack([fit["covariances"] for fit in fitted]))[..., 0]
                    if fitted else [])
    out = []
    for x, fit in zip(groups, fits, strict=True):
        n = int(len(x))
        if "error" in fit:
            out.append({"n": n, "error": fit["error"]})
            continue
        k, d = fit["means"].shape
        ic = information_criteria(fit["log_likelihood"], k, d, n,
                                  background=outliers is not None)
        record = {"method": "em", "num_components": int(k), "dim": int(d),
                  "weights": np.asarray(fit["weights"], dtype=float).tolist(),
                  "means": np.asarray(fit["means"], dtype=float).tolist(),
                  "covariances": np.asarray(fit["covariances"], dtype=float).tolist(),
                  "log_likelihood": fit["log_likelihood"], "aic": ic["aic"], "bic": ic["bic"],
                  "num_iterations": fit["num_iterations"], "converged": fit["converged"],
                  "seconds": fit["seconds"], "n": n}
        if "background" in fit:  # as fit_record writes it
            w0, low, high = fit["background"]
            record["outliers"] = {"weight": w0, "low": _json_floats(low),
                                  "high": _json_floats(high)}
            if fit["num_gross_outliers"]:
                record["num_gross_outliers"] = fit["num_gross_outliers"]
        covs, weights, low = np.asarray(fit["covariances"]), np.asarray(fit["weights"]), \
            next(smallest)
        if collapsed_components(covs, weights, n, fit["reg_covar"], low):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                warn_collapsed(covs, weights, n, fit["reg_covar"], "em", low)
            record["warning"] = str(caught[0].message)
        out.append(record)
    return out


def _batched_kw(options: dict) -> dict:
    """The keyword arguments of :func:`toapos.inference.batched.fit_em_groups` (and of
    ``compile_em_groups``) for the fit options."""
    return {"seed": options.get("seed", 0), "outliers": options.get("outliers", "uniform"),
            **{k: options.get(k) for k in ("num_restarts", "init", "max_iter", "tol",
                                           "reg_covar")}}


def _json_floats(a):
    a = np.asarray(a, dtype=float)
    return float(a) if a.ndim == 0 else a.tolist()


def _fit_many(names: list[str], groups: list[np.ndarray], options: dict, x64: bool,
              tick: Callable[[int], None] | None = None,
              bucket: int | None = None) -> dict[str, dict]:
    """Records of many groups: EM batched by bucket size (``bucket``: the padded size of
    every group and the groups per call, :func:`plan_tasks`), the other methods one by one."""
    _use_x64(x64)
    if options["method"] == "em" and set(options) <= _BATCHED:
        return dict(zip(names, _batched_records(groups, options, tick, bucket), strict=True))
    out = {}
    for name, x in zip(names, groups, strict=True):
        out[name] = _fit_one(x, options)
        if tick is not None:
            tick(1)
    return out


# ----------------------------------------------------------------------------------------------
# Map-reduce EM (one group too large for one worker)
# ----------------------------------------------------------------------------------------------


def _chunk_stats(x: np.ndarray, weights, means, covs, shift, x64: bool):
    """Sufficient statistics of one chunk for R parameter sets (6.9-6.10): NumPy arrays
    ``s0 (R, K)``, ``s1 (R, K, D)``, ``s2 (R, K, D, D)`` (of the data minus ``shift``) and the
    log-likelihood ``(R,)`` of the chunk under each set.  The chunk is padded to its bucket
    (:func:`toapos.inference.batched.chunk_bucket`) with zero-weight rows [N-70]."""
    _use_x64(x64)
    import jax.numpy as jnp

    from toapos.inference.batched import chunk_statistics, padded_chunk

    shift = np.asarray(shift, dtype=x.dtype)
    y, mask = padded_chunk(x - shift)  # one program per chunk bucket, not per size [N-70]
    out = chunk_statistics(jnp.asarray(y), jnp.asarray(shift), jnp.asarray(weights),
                           jnp.asarray(means), jnp.asarray(covs), jnp.asarray(mask))
    return tuple(np.asarray(a) for a in out)


def mapreduce_em(map_stats: Callable, num_rows: int, params0, *, max_iter: int = 100,
                 tol: float = math.exp(-6.0), reg_covar: float = 0.0, shift=None):
    """Algorithm 5 (eqs. 6.7-6.11) with the E-step spread over chunks held elsewhere.

    ``map_stats(weights, means, covs, shift)`` returns, per chunk (in a fixed order), the
    statistics of :func:`_chunk_stats`; they are summed here and the M-step (6.10a-d) is taken
    from the sums: ``pi = S0 / N``, ``mu = S1 / S0``, ``Sigma = S2 / S0 - mu mu^T + reg I``
    (on data centred by ``shift``, so no cancellation for data far from the origin).  Every
    restart (leading axis R of ``params0``) has its own stopping rule, as in
    :func:`toapos.inference.em.iterate`: stop after iteration j when ``l_j - l_{j-1} < tol`` or
    ``j == max_iter``, keeping the parameters whose log-likelihood was l_j.

    Returns:
        ``(weights (R, K), means (R, K, D), covs (R, K, D, D), log_likelihood (R,),
        num_iterations (R,), converged (R,))`` as NumPy arrays.
    """
    w = np.array(params0.weights, dtype=np.float64)
    m = np.array(params0.means, dtype=np.float64)
    c = np.array(params0.covariances, dtype=np.float64)
    r, k, d = m.shape
    shift = np.zeros(d) if shift is None else np.asarray(shift, dtype=np.float64)
    eps = 10 * np.finfo(np.float64).eps
    done = np.zeros(r, dtype=bool)
    conv = np.zeros(r, dtype=bool)
    its = np.zeros(r, dtype=np.int64)
    prev = np.full(r, -np.inf)
    final_ll = np.full(r, -np.inf)
    for j in range(max_iter + 1):
        parts = map_stats(w, m, c, shift)
        s0 = sum(p[0] for p in parts)
        s1 = sum(p[1] for p in parts)
        s2 = sum(p[2] for p in parts)
        ll = sum(p[3] for p in parts)
        stop = ~done & (((j >= 1) & (ll - prev < tol)) | (j >= max_iter) | ~np.isfinite(ll))
        conv |= stop & (j >= 1) & (ll - prev < tol) & np.isfinite(ll)
        final_ll = np.where(stop, ll, final_ll)
        its = np.where(stop, j, its)
        done |= stop
        if done.all():
            break
        n_k = s0 + eps
        mu = s1 / n_k[..., None]
        cov = s2 / n_k[..., None, None] - mu[..., :, None] * mu[..., None, :]
        cov = 0.5 * (cov + np.swapaxes(cov, -1, -2)) + reg_covar * np.eye(d)
        live = ~done
        w = np.where(live[:, None], n_k / num_rows, w)
        m = np.where(live[:, None, None], mu + shift, m)
        c = np.where(live[:, None, None, None], cov, c)
        prev = np.where(live, ll, prev)
    return w, m, c, final_ll, its, conv


def _large_group_record(map_stats, n: int, sample: np.ndarray, moments, options: dict) -> dict:
    """fit.json record of one large group fitted by :func:`mapreduce_em` (EM only)."""
    import jax
    import jax.numpy as jnp

    from toapos.inference.em import init_batch_jit
    from toapos.inference.mixture_fit import num_parameters

    t0 = time.perf_counter()
    mean, var = moments
    k = int(options["num_components"])
    restarts = int(options.get("num_restarts") or 4)
    reg = options.get("reg_covar")
    reg = 1e-6 * float(np.mean(var)) if reg is None else float(reg)
    inits = init_batch_jit(jax.random.PRNGKey(int(options.get("seed", 0))), jnp.asarray(sample),
                           k, restarts, options.get("init") or "mixed")
    w, m, c, ll, its, conv = mapreduce_em(
        map_stats, n, inits, max_iter=int(options.get("max_iter") or 100),
        tol=float(options["tol"]) if options.get("tol") is not None else math.exp(-6.0),
        reg_covar=reg, shift=mean)
    score = np.where(np.isfinite(ll), ll, -np.inf)
    b = int(np.argmax(score))
    if not np.isfinite(score[b]):
        return {"n": n, "error": "em: every restart produced a non-finite log-likelihood"}
    j = num_parameters(k, m.shape[-1])
    return {"method": "em", "num_components": k, "dim": int(m.shape[-1]),
            "weights": w[b].tolist(), "means": m[b].tolist(), "covariances": c[b].tolist(),
            "log_likelihood": float(ll[b]), "aic": -2.0 * float(ll[b]) + 2.0 * j,
            "bic": -2.0 * float(ll[b]) + j * math.log(n), "num_iterations": int(its[b]),
            "converged": bool(conv[b]), "seconds": time.perf_counter() - t0, "n": n,
            "fitted_by": "map-reduce EM"}


def _moments(chunks: list[tuple[int, np.ndarray, np.ndarray]]):
    """Mean and variance per dimension from per-chunk ``(n, sum, sum of squares about the chunk
    mean)`` (Chan's parallel combination)."""
    n, mean, m2 = 0, None, None
    for cn, csum, cm2 in chunks:
        if cn == 0:
            continue
        cmean = csum / cn
        if mean is None:
            n, mean, m2 = cn, cmean, cm2
            continue
        delta = cmean - mean
        total = n + cn
        mean = mean + delta * cn / total
        m2 = m2 + cm2 + delta**2 * n * cn / total
        n = total
    return mean, m2 / n


def _chunk_moments(x: np.ndarray):
    if len(x) == 0:
        return 0, np.zeros(x.shape[1]), np.zeros(x.shape[1])
    return len(x), x.sum(axis=0), ((x - x.mean(axis=0)) ** 2).sum(axis=0)


# ----------------------------------------------------------------------------------------------
# Engines
# ----------------------------------------------------------------------------------------------


SCHEDULER_TIMEOUT_S = 10
"""Seconds :func:`dask_client` tries to reach a ``scheduler`` before it gives up."""


@contextlib.contextmanager
def dask_client(client=None, *, workers: int | None = None,
                scheduler: str | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: the one given, one connected to ``scheduler`` (nothing started),
    or one of a ``LocalCluster`` of ``workers`` processes (default: one per core) that is shut
    down on exit.  Workers are spawned, never forked.

    Raises:
        InputError: the scheduler cannot be reached, or ``workers`` is not positive.
    """
    if client is not None:
        yield client
        return
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            wait = f"{SCHEDULER_TIMEOUT_S}s"
            with dask.config.set({"distributed.comm.timeouts.connect": wait}):
                connected = Client(scheduler, timeout=wait)
        except (OSError, TimeoutError, ValueError) as err:
            reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise InputError(f"--scheduler {scheduler}: cannot reach a Dask scheduler there "
                             f"({reason}); expected the address of a running scheduler, e.g. "
                             "tcp://10.0.0.5:8786") from None
        try:
            yield connected
        finally:
            connected.close()
        return
    if workers is not None and workers < 1:
        raise InputError(f"--workers: expected a positive integer, found {workers}")
    n = workers or os.cpu_count() or 1
    env = {"JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"), **_cache_env()}
    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn",
                          "distributed.worker.daemon": False}):
        # the workers' own log stays quiet up to CRITICAL: what fails in a task reaches this
        # process as the task's exception (a lost worker as KilledWorker), and the shutdown
        # race of a worker's last heartbeat with the closing scheduler logged an ERROR with a
        # traceback after a finished fit (once in four runs of bench_groups)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None, env=env, silence_logs=50)
    try:
        with Client(cluster) as c:
            yield c
    finally:
        cluster.close()


def _cache_env() -> dict[str, str]:
    """This process's JAX persistent compilation cache settings as environment variables, so
    the workers of a ``LocalCluster`` started here read and write the same cache (and load a
    program another worker compiled, [N-71]); empty when no cache is configured."""
    import sys

    if "jax" not in sys.modules:
        return {}
    import jax

    path = jax.config.jax_compilation_cache_dir
    if not path:
        return {}
    return {"JAX_COMPILATION_CACHE_DIR": str(path),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS":
                str(jax.config.jax_persistent_cache_min_compile_time_secs),
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES":
                str(jax.config.jax_persistent_cache_min_entry_size_bytes)}


class CompactPart(NamedTuple):
    """One partition as the Dask workers keep it: the group names once, a code per row.

    Fields:
        light: the partition's :class:`~toapos.io.ValuesPart` without keys and values (path,
            columns, counts: what the checks of :func:`~toapos.io.combine_value_parts` need).
        names: ``(m,)`` object array, the distinct group names of the partition (``["all"]``
            without a group column).
        codes: ``(n,)`` int32, each row's index into ``names``.
        values: ``(n, dim)`` float64, file order.
    """

    light: ValuesPart
    names: np.ndarray
    codes: np.ndarray
    values: np.ndarray


def _compact(part: ValuesPart) -> CompactPart:
    """12 bytes per 1-D row instead of a Python string per row (~70 bytes) [N-71]."""
    light = _light(part)
    if part.keys is None:
        return CompactPart(light, np.array(["all"], dtype=object),
                           np.zeros(len(part.values), dtype=np.int32), part.values)
    codes, distinct = pd.factorize(part.keys)
    return CompactPart(light, np.asarray(distinct, dtype=object), codes.astype(np.int32),
                       part.values)


class SpilledPart(NamedTuple):
    """One partition as a worker leaves it when the Dask engine shuffles through a directory
    [N-78]: its rows, sorted by group (file order within each group), written to ``path``;
    only the names and the row counts stay in memory.

    Fields:
        light: as :class:`CompactPart`.
        names: ``(m,)`` object array, the partition's distinct group names (file order of
            their first rows).
        counts: ``(m,)`` int64, rows of each group; group j's rows are rows
            ``counts[:j].sum()`` to ``counts[:j + 1].sum()`` of the file.
        path: a ``.npy`` file of the ``(n, dim)`` float64 values.
    """

    light: ValuesPart
    names: np.ndarray
    counts: np.ndarray
    path: str


def _read_compact(path, columns, by, where, like=None, table_path=None, spill=None,
                  index=0):
    """What a worker runs per partition: read and validate it, keep it compact
    (:class:`CompactPart`) -- or, with a shuffle directory ``spill``, write its values there
    sorted by group and keep only the names and counts (:class:`SpilledPart`, [N-78])."""
    part = _compact(read_values_part(path, columns, by, where, like=like,
                                     table_path=table_path))
    return part if spill is None else _spill(part, spill, index)


def _spill(part: CompactPart, directory: str, index: int) -> SpilledPart:
    """Write a partition's values, sorted by group, to ``directory/part-INDEX.npy``."""
    order = np.argsort(part.codes, kind="stable")  # file order within each group
    path = _spill_path(directory, index)
    np.save(path, part.values[order])
    counts = np.bincount(part.codes, minlength=len(part.names)).astype(np.int64)
    return SpilledPart(part.light, part.names, counts, path)


class SpilledRows(NamedTuple):
    """Rows of some groups of one :class:`SpilledPart`: ``counts[i]`` rows from row
    ``starts[i]`` of the ``.npy`` at ``path``, group after group."""

    path: str
    starts: np.ndarray
    counts: np.ndarray

    def load(self) -> np.ndarray:
        """The rows (read from the file; only their pages)."""
        total = int(self.counts.sum())
        ends = np.cumsum(self.counts)
        rows = np.arange(total) + np.repeat(self.starts - (ends - self.counts), self.counts)
        return np.asarray(np.load(self.path, mmap_mode="r")[rows])


def _spilled_pieces(parts: list[tuple[np.ndarray, np.ndarray, str]],
                    task_of: dict) -> list[list[tuple]]:
    """Each task's pieces, one per partition (file order), of the spilled partitions
    ``[(names, counts, path)]``: ``(names, counts, SpilledRows)`` -- what
    :func:`_group_pieces` reads.  Computed on the client from the counts alone [N-78]."""
    num_tasks = 1 + max(task_of.values(), default=-1)
    out: list[list[tuple]] = [[] for _ in range(num_tasks)]
    for names, counts, path in parts:
        per = np.array([task_of.get(str(v), -1) for v in names], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        order = np.argsort(per, kind="stable")
        tasks, first = np.unique(per[order], return_index=True)
        bounds = np.append(first, len(order))
        for i, t in enumerate(tasks):
            if t < 0:
                continue
            sel = order[bounds[i]:bounds[i + 1]]
            sel = sel[counts[sel] > 0]
            if len(sel):
                out[t].append((names[sel], counts[sel], SpilledRows(path, starts[sel],
                                                                    counts[sel])))
    return out


def _light(part: ValuesPart) -> ValuesPart:
    return part._replace(keys=None, values=np.zeros((len(part.values), 0)))


def _part_light(part: CompactPart) -> ValuesPart:
    return part.light


def _sizes(part) -> tuple[np.ndarray, np.ndarray]:
    """``(names, rows)`` of the partition's groups (a :class:`CompactPart` or
    :class:`SpilledPart`)."""
    if isinstance(part, SpilledPart):
        return part.names, part.counts
    return part.names, np.bincount(part.codes, minlength=len(part.names))


def _split_tasks(part: CompactPart, task_of: dict) -> dict[int, tuple]:
    """The partition's rows by fit task: ``{task: (names, codes, values)}`` (file order kept;
    groups without a task, the map-reduce ones, left out)."""
    per = np.array([task_of.get(str(v), -1) for v in part.names], dtype=np.int64)
    row_task = per[part.codes]
    order = np.argsort(row_task, kind="stable")
    tasks, first = np.unique(row_task[order], return_index=True)
    bounds = np.append(first, len(order))
    out = {}
    for i, t in enumerate(tasks):
        if t < 0:
            continue
        rows = order[bounds[i]:bounds[i + 1]]
        local = np.flatnonzero(per == t)
        remap = np.full(len(part.names), -1, dtype=np.int32)
        remap[local] = np.arange(len(local), dtype=np.int32)
        out[int(t)] = (part.names[local], remap[part.codes[rows]], part.values[rows])
    return out


_EMPTY_PIECE = (np.zeros(0, dtype=object), np.zeros(0, dtype=np.int32), None)


def _piece(split: dict, t: int):
    return split.get(t, _EMPTY_PIECE)


def _group_pieces(pieces) -> tuple[list[str], list[np.ndarray]]:
    """Groups (name order) of a task's pieces, each group's rows in partition order."""
    pieces = [_in_memory(p) for p in pieces if p[2] is not None and (
        p[2].counts.sum() if isinstance(p[2], SpilledRows) else len(p[2]))]
    if not pieces:
        return [], []
    names = sorted({str(v) for p in pieces for v in p[0]})
    index = {v: i for i, v in enumerate(names)}
    codes = np.concatenate([np.array([index[str(v)] for v in p[0]], dtype=np.int64)[p[1]]
                            for p in pieces])
    values = np.concatenate([p[2] for p in pieces])
    order = np.argsort(codes, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(codes, minlength=len(names)))])
    values = values[order]
    return names, [values[bounds[g]:bounds[g + 1]] for g in range(len(names))]


def _in_memory(piece: tuple) -> tuple:
    """A piece as ``(names, codes, values)``: a spilled one (``(names, counts, SpilledRows)``)
    read from its file."""
    names, codes, values = piece
    if not isinstance(values, SpilledRows):
        return piece
    return (names, np.repeat(np.arange(len(names), dtype=np.int32), codes), values.load())


def _fit_task(options: dict, x64: bool, bucket, *pieces) -> dict[str, dict]:
    """Records of one task's groups; ``bucket``: ``(padded size, groups per call)`` or None."""
    names, groups = _group_pieces(pieces)
    return _fit_many(names, groups, options, x64, bucket=bucket)


def _group_rows(part, name: str) -> np.ndarray:
    if isinstance(part, SpilledPart):
        hit = np.flatnonzero(part.names == name)
        if not len(hit):
            return np.array(np.load(part.path, mmap_mode="r")[:0])
        j = int(hit[0])
        start = int(part.counts[:j].sum())
        return SpilledRows(part.path, np.array([start]), part.counts[j:j + 1]).load()
    if isinstance(part, CompactPart):
        hit = np.flatnonzero(part.names == name)
        return part.values[part.codes == hit[0]] if len(hit) else part.values[:0]
    if part.keys is None:
        return part.values
    return part.values[part.keys == name]


TASK_ROWS = 1 << 21
"""Padded rows per fit task of the Dask engine at most (:func:`plan_tasks`)."""


def plan_tasks(names: list[str], sizes: np.ndarray, options: dict, num_threads: int,
               dim: int = 1) -> tuple[dict[str, int], list[int | None]]:
    """Cut the groups into the Dask engine's fit tasks, each of one padded size [N-71].

    The padded sizes are those the local engine gives the same groups
    (:func:`toapos.inference.batched.plan_buckets`).  A bucket of size S is cut into tasks of
    ``g`` groups, ``g`` the largest power of two with ``g S <= min(total / (4 x threads),``
    :data:`TASK_ROWS` ``)`` (at least one group, at most one compiled batch), so a task is one
    compiled EM call with no padding groups but the last, every worker gets work, and a task
    holds at most about :data:`TASK_ROWS` rows.  Groups too small to fit get a task of their
    own (refused there with their reason, nothing compiled); groups fitted one by one (EM on
    large groups; other methods: about 4 tasks per thread) have no padded size (None).

    Returns:
        ``(task_of, buckets)``: each group's task, and each task's ``(padded size, groups per
        compiled call)`` -- every task of a size is padded to the same group count, so each
        size is one compiled program -- or None (no padding given).
    """
    from toapos.inference.batched import batch_groups, plan_buckets

    sizes = np.asarray(sizes, dtype=np.int64)
    em_batched = options["method"] == "em" and set(options) <= _BATCHED
    if em_batched:
        plan, large = plan_buckets(sizes, options["num_components"], dim)
    else:
        plan, large = {}, list(range(len(names)))
    total = sum(s * len(m) for s, m in plan.items()) + int(sum(sizes[g] for g in large))
    target = max(1, min(total // max(1, 4 * num_threads), TASK_ROWS))
    task_of: dict[str, int] = {}
    buckets: list[tuple[int, int] | None] = []
    cuts = [(size, members, min(batch_groups(size),
                                1 << max(0, (max(1, target // size)).bit_length() - 1)))
            for size, members in plan.items()]
    # one by one (large EM groups; other methods: about 4 tasks per thread)
    cuts.append((None, large, 1 if em_batched else max(1, -(-len(large) // (4 * num_threads)))))
    for size, members, per in cuts:
        for start in range(0, len(members), per):
            for g in members[start:start + per]:
                task_of[names[g]] = len(buckets)
            buckets.append(None if size is None else (size, per))
    left = [name for name in names if name not in task_of]
    if left or not buckets:  # the groups too small to fit: a task of their own, refused there
        for name in left:
            task_of[name] = len(buckets)
        buckets.append(None)
    return task_of, buckets


# ----------------------------------------------------------------------------------------------
# fit_groups
# ----------------------------------------------------------------------------------------------


def _options(num_components: int, method: str, seed: int, fit_options: dict) -> dict:
    allowed = {"max_iter", "tol", "num_restarts", "num_warmup", "num_samples", "num_chains",
               "init", "reg_covar", "a_rule", "prior", "point_estimate", "outliers", "kernel"}
    unknown = set(fit_options) - allowed
    if unknown:
        raise TypeError(f"fit_groups() got unexpected options {sorted(unknown)}")
    # outliers=None (no background) is a choice, not a missing value
    return {"num_components": int(num_components), "method": method, "seed": int(seed),
            "outliers": fit_options.get("outliers", "uniform"),
            **{k: v for k, v in fit_options.items() if v is not None and k != "outliers"}}


def _x64() -> bool:
    import jax

    return bool(jax.config.jax_enable_x64)


def _finish(records: dict[str, dict], skipped: int, columns, group_by, engine) -> GroupFits:
    ordered = dict(sorted(records.items()))
    fitted = {k: v for k, v in ordered.items() if "error" not in v}
    failed = {k: v for k, v in ordered.items() if "error" in v}
    return GroupFits(fitted, failed, skipped, list(columns), group_by, engine)


def fit_groups(table_or_path, by: str | None = None, *, columns: str = "error_m",
               num_components: int = 2, method: str = "em", where: str | None = None,
               seed: int = 0, engine: str = "local", client=None, workers: int | None = None,
               scheduler: str | None = None, large_group_rows: int | None = None,
               quiet: bool = True, spill_dir=None, **fit_options) -> GroupFits:
    """Fit one Gaussian mixture per group of a table, locally or on a Dask cluster.

    Args:
        table_or_path: a CSV/Parquet file, a directory or glob of them (one table), or a
            DataFrame.
        by: the group column (e.g. ``"cell"``); None fits the whole table as group ``all``.
        columns: comma-separated value column(s) (1-D or D-dimensional data).
        num_components: K (Gaussian components).
        method: ``em``, ``qb``, ``gibbs`` or ``nuts`` (see :func:`toapos.fit_mixture`).
        where: ``COL=V1[,V2]`` keeps only the rows whose COL is one of the values.
        seed: seed of every fit (the same for every group).
        engine: ``"local"`` or ``"dask"``.
        client: an existing ``distributed.Client`` (dask engine; nothing is started or closed).
        workers: processes of the ``LocalCluster`` started for this call (dask engine).
        scheduler: address of a running scheduler (dask engine; nothing is started).
        large_group_rows: groups with more rows are fitted by :func:`mapreduce_em` over their
            partitions (EM only; default: none).
        quiet: no progress bar on stderr.
        spill_dir: where the Dask engine's workers write the partitions they read, sorted by
            group, for the fit tasks to read back [N-78] (so a worker's memory does not grow
            with the log): None (default) a temporary directory when every worker runs on this
            machine, else the workers' memory; a directory every worker and this process can
            read and write (a shared file system; a temporary directory is made inside it);
            False: the workers' memory.  Removed at the end.
        **fit_options: ``max_iter``, ``tol``, ``num_restarts``, ``init``, ``reg_covar``,
            ``a_rule``, ... as :func:`toapos.fit_mixture` takes them.

    Returns:
        :class:`GroupFits` (identical numbers for both engines).

    Raises:
        InputError: a bad table (file, row and column named), a missing group or value column,
            an unreachable scheduler; ValueError for an unknown engine or method.
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}; got {engine!r}")
    from toapos.inference.mixture_fit import METHODS

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if large_group_rows is not None and method != "em":
        raise ValueError("large_group_rows (map-reduce EM) needs method='em'")
    options = _options(num_components, method, seed, fit_options)
    if large_group_rows is not None and options["outliers"] is not None:
        raise ValueError("large_group_rows (map-reduce EM) fits without the outlier background: "
                         "pass outliers=None")
    if engine == "local":
        return _fit_local(table_or_path, by, columns, where, options, large_group_rows, quiet)
    with dask_client(client, workers=workers, scheduler=scheduler) as c:
        return _fit_dask(c, table_or_path, by, columns, where, options, large_group_rows, quiet,
                         spill_dir)


def _fit_local(table_or_path, by, columns, where, options, large, quiet) -> GroupFits:
    from toapos._progress import progress

    if isinstance(table_or_path, pd.DataFrame):
        parts = [frame_values_part(table_or_path, columns, by, where)]
    else:
        files = table_files(table_or_path) or [str(table_or_path)]
        parts = []
        for f in progress(files, desc="reading", quiet=quiet or len(files) < 2, unit="file"):
            parts.append(read_values_part(f, columns, by, where, like=parts[0] if parts else None,
                                          table_path=table_or_path))
    grouped: GroupedValues = combine_value_parts(
        table_or_path if not isinstance(table_or_path, pd.DataFrame) else "<table>", parts,
        columns, by, where)
    x64 = _x64()
    sizes = grouped.sizes
    records: dict[str, dict] = {}
    big = [g for g, s in enumerate(sizes) if large is not None and s > large]
    for g in big:
        name = grouped.names[g]
        chunks = [_group_rows(p, name) for p in parts]

        def map_stats(w, m, c, shift, chunks=chunks):
            return [_chunk_stats(x, w, m, c, shift, x64) for x in chunks if len(x)]

        moments = _moments([_chunk_moments(x) for x in chunks])
        records[name] = _large_group_record(map_stats, int(sizes[g]), _sample(chunks),
                                            moments, options)
    small = [g for g in range(len(sizes)) if g not in set(big)]
    with progress(total=len(small), desc="fitting", quiet=quiet, unit="group") as bar:
        records.update(_fit_many([grouped.names[g] for g in small],
                                 [grouped.group(g) for g in small], options, x64, bar.update))
    return _finish(records, grouped.skipped, grouped.columns, by, "local")


_SAMPLE_ROWS = 100_000


def _sample(chunks: list[np.ndarray]) -> np.ndarray:
    """The first rows of a large group in file order: the data its EM starts are drawn from."""
    out, left = [], _SAMPLE_ROWS
    for x in chunks:
        if left <= 0:
            break
        out.append(x[:left])
        left -= len(out[-1])
    return np.concatenate(out)


def _raise_first_error(futures) -> None:
    """Raise the exception of the first failed future, in the given (file) order."""
    from distributed import wait

    wait(futures)
    for f in futures:
        if f.status == "error":
            raise f.exception()


def _fit_dask(client, table_or_path, by, columns, where, options, large, quiet,
              spill_dir=None) -> GroupFits:
    frame = isinstance(table_or_path, pd.DataFrame)
    with _shuffle_directory(client, None if frame else spill_dir) as spill:
        return _fit_dask_in(client, table_or_path, by, columns, where, options, large, quiet,
                            spill)


def _fit_dask_in(client, table_or_path, by, columns, where, options, large, quiet,
                 spill) -> GroupFits:
    from distributed import as_completed

    from toapos._progress import progress

    x64 = _x64()
    if isinstance(table_or_path, pd.DataFrame):  # validated here, its values sent out
        part_futs = [client.scatter(_compact(frame_values_part(table_or_path, columns, by,
                                                               where)))]
        source = "<table>"
    else:
        files = table_files(table_or_path) or [str(table_or_path)]
        first = client.submit(_read_compact, files[0], columns, by, where, spill=spill,
                              index=0, pure=False)
        _raise_first_error([first])
        like = client.submit(_part_light, first).result()
        part_futs = [first] + [client.submit(_read_compact, f, columns, by, where, like=like,
                                             table_path=table_or_path, spill=spill, index=i,
                                             pure=False)
                               for i, f in enumerate(files[1:], start=1)]
        del first
        source = table_or_path
    with progress(total=len(part_futs), desc="reading", quiet=quiet, unit="part") as bar:
        for _ in as_completed(part_futs):
            bar.update(1)
    _raise_first_error(part_futs)
    lights = client.gather([client.submit(_part_light, f) for f in part_futs])
    # the column, where and emptiness checks; its columns and skipped rows are the log's
    checked = combine_value_parts(source, lights, columns, None, where)
    counts: dict[str, int] = {}
    part_sizes = client.gather([client.submit(_sizes, f) for f in part_futs])
    for names, rows in part_sizes:
        for k, v in zip(names, rows, strict=True):
            counts[str(k)] = counts.get(str(k), 0) + int(v)
    sizes = dict(sorted(counts.items()))
    big = sorted(k for k, v in sizes.items() if large is not None and v > large)
    records: dict[str, dict] = {}
    for name in big:
        chunk_futs = [client.submit(_group_rows, f, name) for f in part_futs]
        lens = client.gather([client.submit(len, f) for f in chunk_futs])
        chunk_futs = [f for f, n in zip(chunk_futs, lens, strict=True) if n]

        def map_stats(w, m, c, shift, chunk_futs=chunk_futs):
            futs = [client.submit(_chunk_stats, f, w, m, c, shift, x64, pure=False)
                    for f in chunk_futs]
            return client.gather(futs)

        moments = _moments(client.gather([client.submit(_chunk_moments, f) for f in chunk_futs]))
        sample = _sample(client.gather([client.submit(_head, f, _SAMPLE_ROWS)
                                        for f in chunk_futs]))
        records[name] = _large_group_record(map_stats, sizes[name], sample, moments, options)
        del chunk_futs
    mapreduced = set(big)
    small = [k for k in sizes if k not in mapreduced]
    dim = len(checked.columns)
    task_of, buckets = plan_tasks(small, np.array([sizes[k] for k in small], dtype=np.int64),
                                  options, sum(client.nthreads().values()), dim)
    if spill is not None:  # the pieces are row ranges of the spilled files [N-78]
        spilled = _spilled_pieces([(names, rows, _spill_path(spill, i))
                                   for i, (names, rows) in enumerate(part_sizes)], task_of)
        del part_futs  # nothing of the log stays in the workers' memory

        def task_pieces(t):
            return spilled[t] if t < len(spilled) else []
    else:
        task_map = client.scatter(task_of, broadcast=True)
        split = [client.submit(_split_tasks, f, task_map) for f in part_futs]
        del part_futs

        def task_pieces(t):
            return [client.submit(_piece, s, t) for s in split]
    # every program compiled once, by one worker, and its executable sent to every worker
    # before the program's fit tasks start: they load it instead of compiling it [N-80]
    # (a program an earlier run compiled into the persistent cache: every worker reads it)
    programs = [b for b in _programs(buckets) if not _stored(options, b, dim)]
    compile_futs = [client.submit(_compile_task, options, x64, program, dim, pure=False)
                    for program in programs]
    compiles = {f.key: b for f, b in zip(compile_futs, programs, strict=True)}
    tasks_of: dict = {}
    for t, program in enumerate(buckets):
        tasks_of.setdefault(program if program in compiles.values() else None, []).append(t)
    index: dict[str, int] = {}
    done = as_completed(compile_futs)
    del compile_futs

    def submit(t: int, shipped=None) -> None:
        if shipped is None:
            fut = client.submit(_fit_task, options, x64, buckets[t], *task_pieces(t), pure=False)
        else:
            fut = client.submit(_fit_task_shipped, options, x64, buckets[t], shipped,
                                *task_pieces(t), pure=False)
        index[fut.key] = t
        done.add(fut)

    for t in tasks_of.pop(None, []):  # no compiled program: they run while the others compile
        submit(t)
    if not tasks_of:
        split = spilled = None  # every piece is submitted
    errors: dict[int, BaseException] = {}
    with progress(total=len(small), desc="fitting", quiet=quiet, unit="group") as bar:
        for fut in done:  # each task's records leave the workers once gathered
            if fut.key in compiles:
                payload = fut.result() if fut.status == "finished" else None
                fut.release()
                # on every worker, so each fit task runs wherever a thread is free; None (not
                # shippable): each task compiles or reads it from the persistent cache itself
                shipped = None if payload is None else client.scatter(payload, broadcast=True,
                                                                      hash=False)
                del payload
                for t in tasks_of.pop(compiles[fut.key]):
                    submit(t, shipped)
                del shipped
                if not tasks_of:
                    split = spilled = None  # noqa: F841  (every piece is submitted)
                continue
            if fut.status == "error":
                errors[index[fut.key]] = fut.exception()
                continue
            part = fut.result()
            fut.release()
            records.update(part)
            bar.update(len(part))
    if errors:  # the first failed task in submission order
        raise errors[min(errors)]
    return _finish(records, checked.skipped, checked.columns, by, "dask")


def _spill_path(directory: str, index: int) -> str:
    return os.path.join(directory, f"part-{index:06d}.npy")


def _workers_on_this_host(client) -> bool:
    """Whether every worker of ``client``'s cluster runs on this machine (a shuffle directory
    here is then theirs too)."""
    import socket

    from distributed.utils import get_ip

    hosts = {str(w.get("host", "")) for w in client.scheduler_info()["workers"].values()}
    here = {"127.0.0.1", "localhost", "::1", socket.gethostname()}
    with contextlib.suppress(OSError, ValueError):
        here.add(get_ip())
    return bool(hosts) and hosts <= here


@contextlib.contextmanager
def _shuffle_directory(client, spill_dir) -> Iterator[str | None]:
    """The directory the Dask engine's partitions are spilled to [N-78] (removed at the end):
    a new temporary directory when every worker runs on this machine (``spill_dir`` None), a
    new directory inside ``spill_dir`` (one every worker and this process can read and write,
    e.g. a shared file system), or None: the workers keep the compact values in memory
    (``spill_dir=False``, or workers on other machines without a ``spill_dir``)."""
    if spill_dir is False or (spill_dir is None and not _workers_on_this_host(client)):
        yield None
        return
    import shutil
    import tempfile

    path = tempfile.mkdtemp(prefix="toapos-shuffle-",
                            dir=None if spill_dir is None else os.fspath(spill_dir))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _programs(buckets: list) -> list[tuple]:
    """The compiled programs (``(padded size, groups per call)``) of the fit tasks, in the
    order of their first tasks."""
    return list(dict.fromkeys(b for b in buckets if b is not None))


def _stored(options: dict, program: tuple, dim: int) -> bool:
    """Whether this process's persistent cache holds ``program`` (the workers of a
    ``LocalCluster`` started here share it; a worker without it compiles it itself)."""
    from toapos.inference.batched import em_groups_stored

    size, count = program
    return em_groups_stored(size, count, dim, options["num_components"], **_batched_kw(options))


def _compile_task(options: dict, x64: bool, program: tuple, dim: int) -> bytes | None:
    """What one worker runs per compiled program before the program's fit tasks: compile it
    (or load it from the persistent compilation cache, [N-71]) and return the executable as
    bytes (:func:`toapos.inference.batched.compile_em_groups`), which the fit tasks of the
    program load instead of compiling it on every worker [N-80].  None when it cannot be
    compiled or serialized here: each fit task then compiles it itself (and raises what
    there is to raise)."""
    _use_x64(x64)
    from toapos.inference.batched import compile_em_groups

    size, count = program
    try:
        return compile_em_groups(size, count, dim, options["num_components"],
                                 **_batched_kw(options))
    except Exception:  # noqa: BLE001  (the fit tasks compile and report it)
        return None


def _fit_task_shipped(options: dict, x64: bool, bucket, shipped: bytes | None,
                      *pieces) -> dict[str, dict]:
    """:func:`_fit_task` with the program's executable shipped by :func:`_compile_task`
    loaded first (nothing is loaded if this process has it already); one that cannot be
    loaded here (another jaxlib or CPU, corrupt bytes) is compiled here instead [N-80]."""
    _use_x64(x64)
    from toapos.inference.em import load_program

    load_program(shipped)
    return _fit_task(options, x64, bucket, *pieces)


def _head(x: np.ndarray, n: int) -> np.ndarray:
    return x[:n]


# ----------------------------------------------------------------------------------------------
# fit.json / fits.parquet
# ----------------------------------------------------------------------------------------------


def fits_frame(fits: GroupFits) -> pd.DataFrame:
    """One row per group: the group key, ``K``, ``n``, ``converged``, ``log_likelihood``,
    ``weight_k``, ``mean_k[_d]``, ``var_k[_d]`` / ``cov_k_i_j`` (named columns), and for a group
    that could not be fitted its ``error`` (numbers NaN)."""
    rows = []
    key = fits.group_by or "group"
    for name, rec in {**fits.records, **fits.failed}.items():
        row: dict[str, Any] = {key: name, "n": rec["n"]}
        if "error" in rec:
            row["error"] = rec["error"]
            rows.append(row)
            continue
        k, d = rec["num_components"], rec["dim"]
        row.update({"method": rec["method"], "K": k, "dim": d, "converged": rec["converged"],
                    "log_likelihood": rec["log_likelihood"], "aic": rec["aic"],
                    "bic": rec["bic"], "num_iterations": rec["num_iterations"], "error": ""})
        if "outliers" in rec and rec["dim"] == 1:
            row.update({f"outlier_{f}": float(rec["outliers"][f])
                        for f in ("weight", "low", "high")})
        w, mu, cov = (np.asarray(rec[f]) for f in ("weights", "means", "covariances"))
        for j in range(k):
            row[f"weight_{j}"] = float(w[j])
            for a in range(d):
                row[f"mean_{j}" + (f"_{a}" if d > 1 else "")] = float(mu[j, a])
            if d == 1:
                row[f"var_{j}"] = float(cov[j, 0, 0])
            else:
                for a in range(d):
                    for b in range(a, d):
                        row[f"cov_{j}_{a}_{b}"] = float(cov[j, a, b])
        rows.append(row)
    frame = pd.DataFrame(rows)
    return frame.sort_values(key, kind="stable").reset_index(drop=True)


def read_fits_table(path: str | os.PathLike) -> dict:
    """A ``fits.parquet`` (:func:`fits_frame`) as the fit.json-like ``{"groups": {...}}`` dict.

    Groups that were not fitted (an ``error``) are left out.  The first column is the group key.
    Column-wise (no Python loop over the numbers): 10,000 groups read in well under a second.

    Raises:
        InputError: not a fits table, or a fitted group with a non-finite number (file, row and
            column named).
    """
    shown = str(path)
    try:
        frame = pd.read_parquet(path)
    except Exception as err:  # noqa: BLE001 - any reader failure is a bad input file
        raise InputError(f"cannot read it as Parquet ({str(err).splitlines()[0]})",
                         path=shown) from None
    needed = {"K", "dim", "n", "weight_0", "mean_0", "log_likelihood", "converged"}
    if not needed <= set(frame.columns):
        raise InputError("not a fits table: expected the columns K, dim, n, weight_0, mean_0, "
                         "... that 'toapos fit --out fits.parquet' writes", path=shown)
    key = frame.columns[0]
    rows = np.arange(len(frame)) + 2  # spreadsheet rows, as the field-log reader counts
    if "error" in frame.columns:
        keep = ~frame["error"].fillna("").astype(str).str.len().gt(0).to_numpy()
        frame, rows = frame[keep], rows[keep]
    groups = {}
    for (k, d), part in frame.groupby(["K", "dim"], sort=False):
        k, d = int(k), int(d)
        part_rows = rows[frame.index.get_indexer(part.index)]
        cols = ([f"weight_{j}" for j in range(k)]
                + [f"mean_{j}" + (f"_{a}" if d > 1 else "") for j in range(k) for a in range(d)]
                + ([f"var_{j}" for j in range(k)] if d == 1 else
                   [f"cov_{j}_{a}_{b}" for j in range(k) for a in range(d) for b in range(a, d)]))
        missing = [c for c in cols if c not in part.columns]
        if missing:
            raise InputError(f"groups with K={k}, dim={d} need the column {missing[0]}",
                             path=shown, row=int(part_rows[0]))
        values = part[cols].to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise InputError("expected a finite number in a fitted group", path=shown,
                             row=int(part_rows[r]), column=cols[c])
        w = values[:, :k]
        mu = values[:, k:k + k * d].reshape(-1, k, d)
        rest = values[:, k + k * d:]
        if d == 1:
            cov = rest.reshape(-1, k, 1, 1)
        else:
            cov = np.zeros((len(part), k, d, d))
            a_idx, b_idx = np.triu_indices(d)
            cov[:, :, a_idx, b_idx] = rest.reshape(-1, k, len(a_idx))
            cov[:, :, b_idx, a_idx] = rest.reshape(-1, k, len(a_idx))
        outliers = None
        if {"outlier_weight", "outlier_low", "outlier_high"} <= set(part.columns):
            outliers = part[["outlier_weight", "outlier_low", "outlier_high"]].to_numpy(float)
        names = part[key].astype(str).to_numpy()
        method = part["method"].astype(str).to_numpy() if "method" in part.columns else None
        lls = part["log_likelihood"].to_numpy(dtype=float)
        conv = part["converged"].to_numpy(dtype=bool)
        ns = part["n"].to_numpy(dtype=np.int64)
        for g, name in enumerate(names):
            rec = {"method": "em" if method is None else method[g], "num_components": k,
                   "dim": d, "weights": w[g].tolist(), "means": mu[g].tolist(),
                   "covariances": cov[g].tolist(), "log_likelihood": float(lls[g]),
                   "converged": bool(conv[g]), "n": int(ns[g])}
            if outliers is not None and np.isfinite(outliers[g]).all() and outliers[g, 0] > 0:
                rec["outliers"] = dict(zip(("weight", "low", "high"), outliers[g].tolist(),
                                           strict=True))
            groups[name] = rec
    return {"groups": dict(sorted(groups.items()))}


_EXTRA_FIELDS = ("n", "warning", "fitted_by", "num_gross_outliers")


def fits_json(fits: GroupFits) -> dict:
    """The fit.json object of a grouped fit: ``{"groups": {...}}`` with the fields of
    :func:`~toapos.inference.fit_result.fit_record` (docs/interfaces.md, "fit.json"), and
    ``not_fitted`` (``{group: {"n", "error"}}``) when some group could not be fitted."""
    records = {name: {k: v for k, v in rec.items() if k not in _EXTRA_FIELDS}
               for name, rec in fits.records.items()}
    out: dict[str, Any] = {"groups": records}
    if fits.failed:
        out["not_fitted"] = fits.failed
    return out


def write_fits(path: str | os.PathLike, fits: GroupFits) -> Path:
    """Write ``fit.json`` (``.json``) or ``fits.parquet`` (``.parquet``) atomically."""
    from toapos.io import write_json, write_table

    if Path(path).suffix.lower() == ".parquet":
        return write_table(path, fits_frame(fits))
    doc = fits_json(fits)
    return write_json(path, doc if fits.group_by else next(iter(doc["groups"].values())))
