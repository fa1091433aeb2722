"""Grouped fits over many groups: batched EM, the Dask engine, map-reduce EM, fits.parquet."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from toapos.analysis import network as net
from toapos.cli import main
from toapos.inference import batched as batching
from toapos.inference import em
from toapos.inference.batched import bucket_size, fit_em_groups
from toapos.io import InputError
from toapos.models.noise import MixtureParams


def _cells(rng, sizes):
    """Per-cell LOS/NLOS errors: cell c has its own two-component mixture."""
    rows = []
    for c, n in enumerate(sizes):
        nlos = rng.random(n) < 0.3
        x = np.where(nlos, 20 + 3 * c + rng.normal(0, 6, n), rng.normal(0, 2 + c % 3, n))
        rows.append(pd.DataFrame({"cell": f"c{c:03d}", "error_m": x}))
    frame = pd.concat(rows, ignore_index=True)
    return frame.iloc[rng.permutation(len(frame))].reset_index(drop=True)


# Two bucket sizes (64: groups of 40 rows, padded, and of 64, not padded; 256: the large c004)
# and three group sizes: every compiled shape (batched per bucket, fit_mixture per size) is
# compiled once in this module and shared by its tests.
SIZES = [40, 64, 40, 64, 200, 4, 40, 64]


@pytest.fixture(scope="module")
def cells():
    return _cells(np.random.default_rng(5), SIZES)


SMALL_BATCH_ROWS = 256
"""Rows per compiled batch here (default 2**19): 4 groups of 64 rows, one of 256, so a bucket
takes several calls, the last padded with copies of group 0 -- the same code and the same
per-group results as one large call, without EM on 2**19 rows per call."""


@pytest.fixture(autouse=True)
def small_batches(monkeypatch):
    monkeypatch.setattr(batching, "_BATCH_ROWS", SMALL_BATCH_ROWS)
    monkeypatch.setattr(batching, "MERGE_ROWS", 0)  # the buckets as described above


def test_sparse_buckets_move_up_while_the_padding_is_small():
    buckets = {64: [0, 1], 256: [2], 1024: [3, 4], 8192: [5]}
    # 2 x 192 = 384 rows up into 256; then 3 x 768 = 2304 > 2000 stays; 2 x 7168 > 2000 stays
    assert batching.merge_buckets(buckets, max_rows=2000) == {256: [0, 1, 2], 1024: [3, 4],
                                                              8192: [5]}
    # the bound is inclusive, and moved groups move on
    assert batching.merge_buckets(buckets, max_rows=2304) == {1024: [0, 1, 2, 3, 4], 8192: [5]}
    assert batching.merge_buckets(buckets, max_rows=0) == buckets
    assert batching.merge_buckets({}, max_rows=10) == {}


def test_merged_buckets_give_the_fits_of_their_own_buckets(cells, monkeypatch):
    """Groups of the 64-row bucket fitted in the 256-row one: the same fits (to 1e-8)."""
    groups = [g[["error_m"]].to_numpy() for _, g in cells.groupby("cell")]
    own = fit_em_groups(groups, 2, seed=3)
    monkeypatch.setattr(batching, "MERGE_ROWS", 1 << 17)
    calls = []
    real = batching.fit_em_batch
    monkeypatch.setattr(batching, "fit_em_batch",
                        lambda key, x, w, **kw: calls.append(x.shape) or real(key, x, w, **kw))
    merged = fit_em_groups(groups, 2, seed=3)
    assert {shape[1] for shape in calls} == {256}  # one bucket size: one compiled program
    for a, b in zip(own, merged, strict=True):
        assert ("error" in a) == ("error" in b)
        if "error" in a:
            assert a["error"] == b["error"]
            continue
        assert_same_mixture(b, a)


def assert_same_mixture(got: dict, want: dict, atol: float = 1e-8, rtol: float = 0.0) -> None:
    """Weights, means, covariances and log-likelihood of two fit records equal to ``atol``
    (parameters also to ``rtol`` relative)."""
    for field in ("weights", "means", "covariances"):
        np.testing.assert_allclose(got[field], want[field], rtol=rtol, atol=atol)
    assert abs(got["log_likelihood"] - want["log_likelihood"]) < atol


def test_bucket_sizes():
    assert [bucket_size(n) for n in (1, 64, 65, 128, 129, 1000)] == [64, 64, 128, 128, 256, 1024]


@pytest.mark.parametrize("outliers", ["uniform", pytest.param(None, marks=pytest.mark.slow)])
def test_batched_equals_per_group_fits(cells, outliers):
    """vmapped calls per bucket (here two of the 64-row bucket, the second padded with copies
    of group 0, and two of the 256-row one) = fit_mixture on each group alone (to 1e-8), with
    the outlier background [N-36] (a group with counter-wrap rows among them) and without."""
    assert batching.batch_groups(64) == 4 and batching.batch_groups(256) == 1
    groups = [g[["error_m"]].to_numpy() for _, g in cells.groupby("cell")]
    wrap = np.r_[np.random.default_rng(9).normal(0, 2, 188), [3.4e5] * 8, [-3.4e5] * 4]
    groups.append(wrap[:, None])
    batched = fit_em_groups(groups, 2, seed=3, outliers=outliers)
    assert "error" in batched[5] and "free parameters" in batched[5]["error"]  # 4 rows, K = 2
    for x, b in zip(groups, batched, strict=True):
        one = net._fit_one(x, {"num_components": 2, "method": "em", "seed": 3,
                               "outliers": outliers})
        if "error" in one:
            assert b["error"] == one["error"]
            continue
        # parameters to 1e-8 relative: without the background one group's two runs stop one
        # iteration apart at the tests' XLA level 0 (the stopping rule's test on float noise;
        # 2 and 3 iterations, covariance 34.53447511 against 34.53447515, same log-likelihood)
        assert_same_mixture(b, one, rtol=1e-8)
        if outliers is None:
            assert "background" not in b and "outliers" not in one
        else:
            assert abs(b["background"][0] - one["outliers"]["weight"]) < 1e-8
            assert (b["background"][1], b["background"][2]) == pytest.approx(
                (one["outliers"]["low"], one["outliers"]["high"]), abs=1e-8)
            assert b["num_gross_outliers"] == one.get("num_gross_outliers", 0)
    if outliers is not None:  # the wrapped rows are the background's, not a component's
        assert batched[-1]["num_gross_outliers"] == 12
        assert np.all(np.abs(batched[-1]["means"]) < 5)
        # (the iteration count may differ by one: the stopping rule compares an increase of
        # ~tol, which round-off can tip)
        assert abs(b["num_iterations"] - one["num_iterations"]) <= 1


def test_mapreduce_em_equals_single_process_em(rng):
    """Sufficient statistics summed over chunks = EM on all the data (to 1e-10)."""
    x = np.concatenate([rng.normal(0, 3, 3000), rng.normal(25, 8, 1000)])
    x = x[rng.permutation(len(x))][:, None] + 1e4  # far from 0: the shift matters
    params0 = jax.vmap(lambda k: em.init_kmeans_plus_plus(k, jnp.asarray(x), 3))(
        jax.random.split(jax.random.PRNGKey(0), 2))
    chunks = np.array_split(x, 7)

    def map_stats(w, m, c, shift):
        return [net._chunk_stats(ch, w, m, c, shift, True) for ch in chunks]

    reg = 1e-6 * float(np.var(x))
    w, m, c, ll, its, conv = net.mapreduce_em(map_stats, len(x), params0, max_iter=60,
                                              tol=1e-9, reg_covar=reg, shift=x.mean(axis=0))
    for r in range(2):
        p0 = MixtureParams(params0.weights[r], params0.means[r], params0.covariances[r])
        ref = em.run_em(jnp.asarray(x), p0, max_iter=60, tol=1e-9, reg_covar=reg)
        assert its[r] == int(ref.num_iterations) and conv[r] == bool(ref.converged)
        np.testing.assert_allclose(w[r], ref.params.weights, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(m[r], ref.params.means, rtol=1e-10)
        np.testing.assert_allclose(c[r], ref.params.covariances, rtol=1e-10)
        assert abs(ll[r] - float(ref.objective)) < 1e-10 * abs(ll[r])


def test_groups_of_32769_to_65535_rows_are_batched():
    """[N-79]: the groups between 32,768 and 65,536 rows go to the batched bucket of 65,536
    (one compiled program), not one by one; from LARGE_ROWS rows they are fitted one by one."""
    plan, large = batching.plan_buckets(np.array([40_000, 60_000, em.LARGE_ROWS, 50]), 2)
    assert plan == {64: [3], em.LARGE_ROWS: [0, 1]} and large == [2]


@pytest.mark.slow  # ~20 s of CPU: five EM compilations at 65,636-73,728 rows
def test_large_groups_padded_to_chunk_buckets_compile_once(rng):
    """[N-79]: groups of >= LARGE_ROWS rows continue on all rows padded to their chunk bucket:
    the fit of fit_mixture on the exact rows (to 1e-8), and two sizes of one bucket share the
    compiled continuation and log-likelihood (the exact-shape path compiles both per size)."""
    sizes = (em.LARGE_ROWS + 100, em.LARGE_ROWS + 900)
    assert len({batching.chunk_bucket(n) for n in sizes}) == 1
    options = {"num_restarts": 2, "init": "mixed", "max_iter": 30, "tol": em.THESIS_TOL,
               "row_tol": 1e-6, "screen_iter": 5, "num_components": 2}
    caches = (em._continue_em_jit, em._log_likelihood_jit)
    before = [f._cache_size() for f in caches]
    for n in sizes:
        x = np.where(rng.random(n) < 0.3, rng.normal(25, 8, n), rng.normal(1, 3, n))[:, None]
        x[:5, 0] = 3e3  # gross outliers: the background [N-36]
        got = batching._large_group(x, 3, None, "uniform", options)
        want = em.fit_mixture_em(x, 2, seed=3, max_iter=30, num_restarts=2, screen_iter=5)
        np.testing.assert_allclose(got["weights"], want.weights, rtol=0, atol=1e-8)
        np.testing.assert_allclose(got["means"], want.means, rtol=0, atol=1e-8)
        np.testing.assert_allclose(got["covariances"], want.covariances, rtol=1e-8)
        assert abs(got["log_likelihood"] - want.log_likelihood) < 1e-8 * n
        assert got["background"][0] == pytest.approx(float(want.background.weight), abs=1e-8)
        assert got["num_gross_outliers"] == 5
        padded = [f._cache_size() for f in caches]
    # fit_mixture_em compiled each per size (2 + 2), the padded path once (1 + 1)
    assert [a - b for a, b in zip(padded, before, strict=True)] == [3, 3]


def test_chunk_buckets():
    assert [batching.chunk_bucket(n) for n in (1, 64, 100, 65_536)] == [64, 64, 128, 65_536]
    # above 2^16 rows: multiples of 1/8 of the power of two, at most 12.5 % padding [N-70]
    assert [batching.chunk_bucket(n) for n in (65_537, 73_728, 73_729, 10**6)] == [
        73_728, 73_728, 81_920, 1_048_576]
    for n in np.random.default_rng(2).integers(65_537, 10**7, 50):
        b = batching.chunk_bucket(int(n))
        assert n <= b <= 1.125 * n


def test_chunk_statistics_padded_equal_the_exact_shape_and_compile_once(rng):
    """Chunks of 100 and 120 rows padded to their 128-row bucket give the statistics of the
    unpadded chunks (computed in NumPy from the mixture's densities, to 1e-12) and share one
    compiled program [N-70]."""
    from scipy.stats import norm

    params0 = jax.vmap(lambda k: em.init_kmeans_plus_plus(k, jnp.asarray(rng.normal(
        0, 5, (200, 1))), 2))(jax.random.split(jax.random.PRNGKey(1), 3))
    w, m, c = (np.asarray(a) for a in params0)
    shift = np.array([0.7])
    before = batching.chunk_statistics._cache_size()
    for n in (100, 120):
        x = np.concatenate([rng.normal(0, 2, n - n // 3), rng.normal(20, 6, n // 3)])[:, None]
        got = net._chunk_stats(x, w, m, c, shift, True)
        # oracle: responsibilities from scipy's normal densities, the sums of 6.9-6.10
        dens = w[:, None, :] * norm.pdf(x[None, :, 0, None], m[:, None, :, 0],
                                        np.sqrt(c[:, None, :, 0, 0]))  # (R, n, K)
        r = dens / dens.sum(axis=2, keepdims=True)
        y = x[:, 0] - shift[0]
        np.testing.assert_allclose(got[0], r.sum(axis=1), rtol=1e-12)
        np.testing.assert_allclose(got[1][..., 0], np.einsum("rnk,n->rk", r, y), rtol=1e-12,
                                   atol=1e-12)
        np.testing.assert_allclose(got[2][..., 0, 0], np.einsum("rnk,n->rk", r, y * y),
                                   rtol=1e-12)
        np.testing.assert_allclose(got[3], np.log(dens.sum(axis=2)).sum(axis=1), rtol=1e-12)
    assert batching.chunk_statistics._cache_size() - before == 1


def test_dask_plan_gives_each_group_its_local_bucket():
    """plan_tasks [N-71]: every group in exactly one task; a task's groups share the padded
    size the local engine's merged buckets give them; every task of a size has the same
    groups per call (a power of two, at most one compiled batch); too-small groups in a task
    of their own; the first task of each program is submitted first."""
    sizes = np.r_[np.full(300, 40), np.full(5, 100), np.full(90, 200), [3, 4], 70_000]
    names = [f"g{i:03d}" for i in range(len(sizes))]
    options = net._options(2, "em", 0, {})
    task_of, buckets = net.plan_tasks(names, sizes, options, num_threads=2)
    assert set(task_of) == set(names)
    plan, large = batching.plan_buckets(sizes, 2)
    # MERGE_ROWS is 0 here: 64 (40 rows), 128 (100), 256 (200); 70,000 rows alone
    assert sorted(plan) == [64, 128, 256] and large == [len(sizes) - 1]
    want = {names[g]: s for s, members in plan.items() for g in members}
    for name, t in task_of.items():
        if name in want:
            assert buckets[t][0] == want[name]
            assert buckets[t][1] <= batching.batch_groups(want[name])
            assert buckets[t][1] & (buckets[t][1] - 1) == 0
        else:  # too small (3 and 4 rows: fewer than the J(2) = 5 parameters) or large
            assert buckets[t] is None
    assert task_of["g395"] != task_of["g397"]  # the too-small ones apart from the large one
    per_size = {}
    for b in buckets:
        if b is not None:
            per_size.setdefault(b[0], set()).add(b[1])
    assert all(len(v) == 1 for v in per_size.values())
    # one compile task per program [N-80], in the order of the programs' first tasks
    programs = net._programs(buckets)
    assert len(programs) == len(per_size) == len(set(programs))
    assert programs == sorted(programs, key=buckets.index)


def test_fixed_bucket_and_batch_give_the_same_fits(cells):
    """fit_em_groups(bucket=, batch=) -- what a Dask task runs [N-71] -- equals the default
    padding (to 1e-8), the groups of 40 and 64 rows padded to 256 rows, one per call."""
    groups = [g[["error_m"]].to_numpy() for _, g in cells.groupby("cell")]
    default = fit_em_groups(groups, 2, seed=3)
    fixed = fit_em_groups(groups, 2, seed=3, bucket=256, batch=1)
    for a, b in zip(default, fixed, strict=True):
        assert ("error" in a) == ("error" in b)
        if "error" not in a:
            assert_same_mixture(b, a)
    with pytest.raises(ValueError, match="smaller than a group's bucket"):
        fit_em_groups(groups, 2, bucket=64)


def test_compact_partitions_split_by_task_keep_file_order():
    part = net.CompactPart(None, np.array(["b", "a", "c"], dtype=object),
                           np.array([0, 1, 0, 2, 1, 0], dtype=np.int32),
                           np.arange(6.0)[:, None])
    split = net._split_tasks(part, {"a": 1, "b": 0})  # c: no task (a map-reduce group)
    assert sorted(split) == [0, 1]
    names, groups = net._group_pieces([split[0], net._piece(split, 5), split[1]])
    assert names == ["a", "b"]
    np.testing.assert_array_equal(groups[0][:, 0], [1.0, 4.0])
    np.testing.assert_array_equal(groups[1][:, 0], [0.0, 2.0, 5.0])
    np.testing.assert_array_equal(net._group_rows(part, "c")[:, 0], [3.0])


def test_spilled_partitions_hold_only_names_and_counts(tmp_path):
    """The shuffle through a directory [N-78]: what a read task keeps in memory is the group
    names and counts (the same whether the partition has 300 or 30,000 rows); the values are
    in its file, sorted by group; a fit task's pieces are row ranges that read back exactly
    the rows the in-memory split gives (file order within each group)."""
    import pickle

    rng = np.random.default_rng(4)
    kept = {}
    for n in (300, 30_000):
        codes = rng.integers(0, 3, n).astype(np.int32)
        part = net.CompactPart(None, np.array(["b", "a", "c"], dtype=object), codes,
                               rng.normal(size=(n, 1)))
        spilled = net._spill(part, str(tmp_path), n)
        assert not any(isinstance(f, np.ndarray) and f.dtype == float for f in spilled)
        kept[n] = len(pickle.dumps(spilled))
        task_of = {"a": 1, "b": 0}  # c: no task (a map-reduce group)
        pieces = net._spilled_pieces([(spilled.names, spilled.counts, spilled.path)], task_of)
        assert len(pieces) == 2 and all(len(p) == 1 for p in pieces)
        # a task reads its own groups' rows only
        assert [int(p[0][2].counts.sum()) for p in pieces] == [int(np.sum(codes == 0)),
                                                                int(np.sum(codes == 1))]
        split = net._split_tasks(part, task_of)
        for t in (0, 1):
            want = net._group_pieces([split[t]])
            got = net._group_pieces(pieces[t])
            assert got[0] == want[0]
            for a, b in zip(got[1], want[1], strict=True):
                np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(net._group_rows(spilled, "c"),
                                      part.values[codes == 2])
        assert net._group_rows(spilled, "zz").shape == (0, 1)
    assert abs(kept[30_000] - kept[300]) < 100  # memory does not grow with the rows


def test_fit_groups_local_reports_small_groups(cells, tmp_path):
    d = tmp_path / "cells"
    d.mkdir()
    for i in range(3):
        cells.iloc[i::3].to_parquet(d / f"part-{i}.parquet")
    fits = net.fit_groups(d, "cell", num_components=2)
    assert list(fits.records) == sorted(fits.records) and "c005" in fits.failed
    assert fits.failed["c005"]["n"] == 4 and "free parameters" in fits.failed["c005"]["error"]
    assert fits.records["c004"]["n"] == 200
    with pytest.raises(InputError, match="no such column; the table has: cell, error_m"):
        net.fit_groups(d, "site", num_components=2)
    frame = net.fits_frame(fits)
    path = tmp_path / "fits.parquet"
    net.write_fits(path, fits)
    back = net.read_fits_table(path)["groups"]
    assert set(back) == set(fits.records) and len(frame) == len(cells["cell"].unique())
    for name, rec in fits.records.items():
        for field in ("weights", "means", "covariances"):
            np.testing.assert_array_equal(back[name][field], rec[field])
    assert {"cell", "K", "n", "converged", "log_likelihood", "weight_0", "mean_1", "var_1",
            "error"} <= set(frame.columns)


def test_fit_cli_parquet_and_not_fitted(cells, tmp_path, capsys):
    table = tmp_path / "cells.csv"
    cells.to_csv(table, index=False)
    out = tmp_path / "fit.json"
    assert main(["fit", str(table), "--columns", "error_m", "--group-by", "cell",
                 "--components", "2", "--out", str(out), "--quiet"]) == 0
    rec = json.loads(out.read_text())
    assert "c005" in rec["not_fitted"] and "c005" not in rec["groups"]
    assert main(["fit", str(table), "--columns", "error_m", "--group-by", "cell",
                 "--components", "2", "--out", str(tmp_path / "fits.parquet")]) == 0
    err = capsys.readouterr().err
    assert "not fitted: 1 group(s) (c005" in err
    assert main(["fit", str(table), "--columns", "error_m", "--components", "2", "--out",
                 str(out), "--workers", "2"]) == 2
    assert "--workers and --scheduler need --engine dask" in capsys.readouterr().err


def test_unreachable_scheduler_is_one_line(cells, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(net, "SCHEDULER_TIMEOUT_S", 1)  # refused at once, retried till then
    table = tmp_path / "cells.csv"
    cells.to_csv(table, index=False)
    out = tmp_path / "fit.json"
    status = main(["fit", str(table), "--columns", "error_m", "--group-by", "cell",
                   "--components", "2", "--engine", "dask", "--scheduler", "tcp://127.0.0.1:9",
                   "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1, err
    assert "--scheduler tcp://127.0.0.1:9: cannot reach a Dask scheduler there" in err
    assert not out.exists()


# --- a two-worker LocalCluster (processes, spawned) -------------------------------------------


def _share_cache(path: str, min_seconds: float) -> None:
    """On a worker: read and write the test run's persistent compilation cache."""
    from jax.experimental.compilation_cache import compilation_cache

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_seconds)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    compilation_cache.reset_cache()


@pytest.fixture(scope="module")
def client(shared_compilation_cache):
    jax.numpy.ones(3).block_until_ready()  # JAX threads run in this process before the cluster
    with net.dask_client(workers=2) as c:
        c.run(setattr, batching, "_BATCH_ROWS", SMALL_BATCH_ROWS)  # as in this process
        if shared_compilation_cache is not None:  # programs this process compiled: read, not
            c.run(_share_cache, str(shared_compilation_cache),  # compiled again per worker
                  jax.config.jax_persistent_cache_min_compile_time_secs)
        yield c


def test_dask_equals_local(client, cells, tmp_path):
    d = tmp_path / "cells"
    d.mkdir()
    for i in range(3):
        cells.iloc[i::3].to_csv(d / f"part-{i}.csv", index=False)
    # map-reduce EM for the large group fits without the outlier background [N-36]
    local = net.fit_groups(d, "cell", num_components=2, large_group_rows=150, outliers=None)
    spill = tmp_path / "spill"
    spill.mkdir()
    # through a shuffle directory [N-78] (the default on this machine: a temporary one)
    dask = net.fit_groups(d, "cell", num_components=2, engine="dask", client=client,
                          large_group_rows=150, outliers=None, spill_dir=spill)
    assert list(spill.iterdir()) == []  # removed at the end
    # and in the workers' memory
    in_memory = net.fit_groups(d, "cell", num_components=2, engine="dask", client=client,
                               large_group_rows=150, outliers=None, spill_dir=False)
    assert in_memory.failed == dask.failed and in_memory.records.keys() == dask.records.keys()
    for name, rec in in_memory.records.items():  # the same rows in the same order: bitwise
        assert {k: v for k, v in rec.items() if k != "seconds"} == {
            k: v for k, v in dask.records[name].items() if k != "seconds"}, name
    assert net._workers_on_this_host(client)
    assert local.records.keys() == dask.records.keys() and local.failed.keys() == dask.failed.keys()
    assert local.records["c004"]["fitted_by"] == "map-reduce EM"  # 200 rows > 150
    # bitwise equal at XLA's defaults; the suite compiles without LLVM's optimisation passes
    # (tests/conftest.py), where the buckets' batches round differently in the last bits: a
    # converged group may then stop one iteration apart (2 vs 3 seen) at the same fit
    exact = "optimization_level=0" not in os.environ.get("XLA_FLAGS", "")
    for name, rec in local.records.items():
        for field in ("weights", "means", "covariances", "log_likelihood", "num_iterations"):
            got = dask.records[name][field]
            if exact:
                assert got == rec[field], (name, field)
            elif field == "num_iterations":
                assert abs(got - rec[field]) <= 1, (name, got, rec[field])
            else:
                np.testing.assert_allclose(got, rec[field], rtol=1e-10, atol=0,
                                           err_msg=f"{name} {field}")
    with pytest.raises(ValueError, match="without the outlier background"):
        net.fit_groups(d, "cell", num_components=2, large_group_rows=150)
    workers = client.run(lambda: __import__("multiprocessing").current_process().name)
    assert len(workers) == 2
    assert set(client.run(lambda: batching.batch_groups(64)).values()) == {4}  # as here


_PROBE: dict = {}


def _probe_programs(start: bool):
    """On a worker: count the grouped EM programs compiled by the shipping code and by the
    jitted fallback, the exported programs and persistent cache off (start), or restore them
    and return ``(compiled, fallback, loaded programs)``."""
    from jax.experimental.compilation_cache import compilation_cache

    if start:
        _PROBE.update(compiled=0, fallback=0, cache=jax.config.jax_compilation_cache_dir,
                      compile_program=em.compile_program, jit=batching._fit_em_batch_jit)

        def compile_program(digest, lowered):
            _PROBE["compiled"] += 1
            return _PROBE["compile_program"](digest, lowered)

        def jit(*args, **kwargs):
            _PROBE["fallback"] += 1
            return _PROBE["jit"](*args, **kwargs)

        jit.lower = _PROBE["jit"].lower  # what the shipping code compiles
        em.compile_program, batching._fit_em_batch_jit = compile_program, jit
        jax.config.update("jax_compilation_cache_dir", None)
        compilation_cache.reset_cache()
        return None
    em.compile_program, batching._fit_em_batch_jit = _PROBE["compile_program"], _PROBE["jit"]
    jax.config.update("jax_compilation_cache_dir", _PROBE["cache"])
    compilation_cache.reset_cache()
    return _PROBE["compiled"], _PROBE["fallback"], len(em._LOADED)


def test_dask_compiles_each_program_once_and_ships_it(client, cells, tmp_path):
    """[N-80]: one worker compiles the program, every fit task on any worker loads it; the
    fits are those of the same program compiled here, bit for bit."""
    names = ["c000", "c001", "c002", "c003", "c006", "c007"]  # 40 and 64 rows: bucket 64
    part = cells[cells["cell"].isin(names)]
    d = tmp_path / "cells"
    d.mkdir()
    for i in range(2):
        part.iloc[i::2].to_parquet(d / f"part-{i}.parquet", index=False)
    options = net._options(2, "em", 0, {"num_restarts": 3})  # a program no test compiled
    _, buckets = net.plan_tasks(names, np.array([40, 64, 40, 64, 40, 64]), options, 2)
    assert set(buckets) == {(64, 1)} and len(buckets) == 6  # one program, six tasks
    client.run(_probe_programs, True)
    try:
        dask = net.fit_groups(d, "cell", num_components=2, engine="dask", client=client,
                              num_restarts=3)
    finally:
        counts = client.run(_probe_programs, False)
    assert sum(c[0] for c in counts.values()) == 1  # compiled once in the cluster
    assert all(c[1] == 0 for c in counts.values())  # no task compiled it again
    ordered = pd.concat([part.iloc[0::2], part.iloc[1::2]])  # a group's rows: file order
    groups = [ordered.loc[ordered["cell"] == n, ["error_m"]].to_numpy() for n in names]
    here = net._fit_many(names, groups, options, True, bucket=(64, 1))
    assert dask.records.keys() == here.keys()
    for name, rec in here.items():
        assert {k: v for k, v in rec.items() if k != "seconds"} == {
            k: v for k, v in dask.records[name].items() if k != "seconds"}, name


def test_dask_reports_bad_partitions_in_file_order(client, cells, tmp_path):
    d = tmp_path / "cells"
    d.mkdir()
    cells.iloc[:100].to_csv(d / "a.csv", index=False)
    bad = cells.iloc[100:].astype({"error_m": object}).reset_index(drop=True)
    bad.loc[3, "error_m"] = "12,5"
    bad.to_csv(d / "b.csv", index=False)
    cells.iloc[:10].drop(columns=["error_m"]).assign(x=1.0).to_csv(d / "c.csv", index=False)
    with pytest.raises(InputError) as info:
        net.fit_groups(d, "cell", num_components=2, engine="dask", client=client)
    assert (info.value.path, info.value.row, info.value.column) == (str(d / "b.csv"), 5,
                                                                    "error_m")
    (d / "b.csv").unlink()
    with pytest.raises(InputError, match="the columns differ from those of"):
        net.fit_groups(d, "cell", num_components=2, engine="dask", client=client)


@pytest.mark.parametrize("case", ["missing group column", "files disagree", "bad cell",
                                  "all groups too small"])
def test_fit_bad_input_is_one_line_exit_2_nothing_written(cells, tmp_path, capsys, case):
    """Each fatal bad input: one line naming the file (and row/column), exit 2, and the earlier
    output left as it was (never half-written)."""
    d = tmp_path / "cells"
    d.mkdir()
    cells.iloc[:200].to_csv(d / "a.csv", index=False)
    group_by, expect = "cell", ""
    if case == "missing group column":
        cells.iloc[200:].to_csv(d / "b.csv", index=False)
        group_by, expect = "site", "column 'site': no such column; the table has: cell, error_m"
    elif case == "files disagree":
        cells.iloc[200:].rename(columns={"cell": "sector"}).to_csv(d / "b.csv", index=False)
        expect = "b.csv, row 1: the columns differ from those of"
    elif case == "bad cell":
        bad = cells.iloc[200:].astype({"error_m": object}).reset_index(drop=True)
        bad.loc[6, "error_m"] = "n/a"
        bad.to_csv(d / "b.csv", index=False)
        expect = "b.csv, row 8, column 'error_m'"
    else:
        (d / "a.csv").write_text("cell,error_m\nx,1.0\nx,2.0\ny,3.0\n")
        expect = "cannot fit (group cell=x)"
    for out_name in ("fits.parquet", "fit.json"):
        out = tmp_path / out_name
        out.write_text("earlier result")
        status = main(["fit", str(d), "--columns", "error_m", "--group-by", group_by,
                       "--components", "2", "--out", str(out), "--quiet"])
        err = capsys.readouterr().err
        assert status == 2 and len(err.strip().splitlines()) == 1, err
        assert expect in err, err
        assert out.read_text() == "earlier result"
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_batched_records_warn_of_collapsed_components_as_single_fits_do():
    """A group whose fit collapses a component (24 tied rows, K = 2) carries fit_mixture's
    warning in its record, word for word; the groups beside it carry none (the components'
    eigenvalues of all groups in one call, each group's check its own).  Groups of 40-64
    rows: the module's 64-row programs, compiled once."""
    rng = np.random.default_rng(2)
    ties = np.r_[np.zeros(24), rng.normal(0, 1, 40)][:, None]
    plain = [np.r_[rng.normal(0, 1, 28), rng.normal(9, 1, 12)][:, None] for _ in range(2)]
    options = net._options(2, "em", 3, {})
    records = net._batched_records([plain[0], ties, plain[1]], options, None)
    one = net._fit_one(ties, options)
    assert "collapsed" in one["warning"] and records[1]["warning"] == one["warning"]
    assert "warning" not in records[0] and "warning" not in records[2]
    assert all("warning" not in net._fit_one(x, options) for x in plain)
