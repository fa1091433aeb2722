"""Many groups' EM fits in one compiled call: padded, masked, vmapped (issue 9, deliverable 2).

A network's error models are one small mixture per cell: thousands of groups of a few hundred
rows.  Fitting them one by one compiles (and dispatches) once per group size.  Here the groups
are padded to **bucket sizes** (powers of two, at least :data:`MIN_BUCKET` rows) with zero-weight
rows and stacked into batches of at most :data:`batch_groups` groups (a partial batch is padded
to the next power of two of its group count, :func:`batch_count`, so two groups cost two groups'
work, not a full batch's; a sparse bucket joins the next larger one, :func:`merge_buckets`), and
the whole batch -- every group, every restart -- runs in one compiled call of the EM of
:func:`toapos.inference.em.fit_em` (Algorithm 5, eqs. 6.7-6.11): the (group, restart) problems go
through a work queue of slots, a slot refilled with the next problem when its problem stops
(:func:`toapos.inference.em.iterate_pool`, [N-43]), so no problem waits for the slowest restart of
the batch.  One compilation per (bucket size, batch count), no Python loop per group.

Exactness: the EM kernels of :mod:`toapos.inference.em` are padding-invariant (a zero-weight
row changes no statistic, no log-likelihood term and no initial seed; the default covariance
floor is a weighted median), and every group starts from the same key as
:func:`toapos.fit_mixture` uses (``PRNGKey(seed)``), so a group fitted here gives the fit of
``fit_mixture(x_g, K, method="em", seed=seed)`` up to round-off (tested to 1e-8).

Model orders: :func:`fit_em_orders` fits k = k_1..k_m components to one data set in one compiled
call (``toapos select``): every order's starts are drawn exactly as ``fit_mixture(x, k)`` draws
them, then padded to K_max components of weight 0 (the EM kernels keep such components at weight
0 with frozen parameters), and all orders x restarts run as one ``vmap``.  Small data sets are
padded to their bucket size too, so the groups of a grouped ``select`` share compilations.

Host-side: :func:`fit_em_groups` takes a list of ``(n_g, D)`` arrays (NumPy) and returns one
result dict per group (``weights``, ``means``, ``covariances``, ``log_likelihood``,
``num_iterations``, ``converged``, ``reg_covar``, ``restart_log_likelihoods``) or the reason it
could not be fitted (:func:`toapos.inference.fit_result.validate_data`).
"""

from __future__ import annotations

import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from toapos.inference import em
from toapos.inference.fit_result import num_distinct_rows, validate_data

__all__ = ["CHUNK_FINE_ROWS", "MERGE_ROWS", "MIN_BUCKET", "POOL_ROWS", "batch_count",
           "bucket_size", "chunk_bucket", "chunk_statistics", "compile_em_batch",
           "compile_em_groups", "em_groups_stored", "fit_em_batch", "fit_em_groups",
           "fit_em_orders", "fit_em_orders_batch", "host_key", "host_setup", "merge_buckets",
           "padded_chunk", "plan_buckets", "pool_slots"]

MIN_BUCKET = 64
"""Smallest padded group size [rows]."""

_BATCH_ROWS = 1 << 19
"""Rows (groups x bucket size) per compiled call: bounds the memory of one batch."""


MERGE_ROWS = 1 << 20
"""A bucket whose groups would cost at most this many extra padded rows in the next larger
bucket is fitted there (:func:`merge_buckets`): 2^20 rows of grouped EM (restarts included)
take ~1 s on this machine's two cores, a compilation of a bucket's program ~4 s [N-71]."""


def bucket_size(n: int) -> int:
    """Padded size of a group of ``n`` rows: the next power of two, at least :data:`MIN_BUCKET`."""
    return max(MIN_BUCKET, 1 << max(0, int(n) - 1).bit_length())


def merge_buckets(buckets: dict[int, list[int]], max_rows: int | None = None) -> dict[int, list]:
    """Move the groups of a sparse bucket up into the next larger bucket.

    Every bucket size is its own compiled program: a call traces it (about a second for the EM
    with restarts, on every run, the persistent cache included) and a first run compiles it
    (several seconds).  A bucket of ``n`` groups of size ``s`` moves into the next larger bucket
    ``s'`` when the extra padding ``n (s' - s)`` is at most ``max_rows`` rows (2^20 rows of EM
    cost about a second, a fraction of a first run's compilation; with the persistent cache a
    stored program loads in well under a second).  Smallest first, so moved groups can move
    on.  The fits do not change: EM is padding-invariant (:mod:`toapos.inference.batched`).

    Args:
        buckets: bucket size -> member indices.
        max_rows: the padding a merge may add [rows] (default :data:`MERGE_ROWS`).

    Returns:
        bucket size -> member indices (sorted by size; members keep their order).
    """
    max_rows = MERGE_ROWS if max_rows is None else int(max_rows)
    sizes = sorted(buckets)
    out = {s: list(buckets[s]) for s in sizes}
    for small, large in zip(sizes, sizes[1:], strict=False):
        if len(out[small]) * (large - small) <= max_rows:
            out[large] = out.pop(small) + out[large]
    return dict(sorted(out.items()))


def plan_buckets(sizes, num_components: int,
                 dim: int = 1) -> tuple[dict[int, list[int]], list[int]]:
    """The padded size of every group as :func:`fit_em_groups` chooses it, from the row counts
    alone: ``({bucket size: member indices}, large)`` -- the buckets after
    :func:`merge_buckets`, and the groups :func:`fit_em_groups` fits one by one (at least
    ``LARGE_ROWS`` rows); groups with fewer rows than the J(k) parameters are left out.

    What the Dask engine's client computes from the partitions' counts to cut the groups into
    tasks of one bucket each [N-71].  A group that :func:`fit_em_groups` refuses for another
    reason (constant values) only makes the plan's count of its bucket one larger."""
    from toapos.inference.fit_result import num_parameters

    j = num_parameters(int(num_components), int(dim))
    valid: dict[int, list[int]] = {}
    large: list[int] = []
    for i, n in enumerate(sizes):
        if int(n) < j:
            continue
        size = bucket_size(int(n))
        if int(n) >= em.LARGE_ROWS:
            large.append(i)
        else:
            valid.setdefault(size, []).append(i)
    return merge_buckets(valid), large


def batch_groups(size: int) -> int:
    """Groups per compiled call for bucket ``size`` (a power of two, at most 4096)."""
    return int(min(4096, max(1, _BATCH_ROWS // size)))


def batch_count(num_groups: int, size: int) -> int:
    """Padded group count of a batch of ``num_groups`` groups of bucket ``size``: the next power
    of two, at most :func:`batch_groups` (padding groups copy a real one and are discarded)."""
    return int(min(batch_groups(size), 1 << max(0, int(num_groups) - 1).bit_length()))


POOL_ROWS = 1 << 17
"""Rows (slots x bucket size) the work queue of :func:`fit_em_batch` iterates at once."""


def pool_slots(num_problems: int, size: int) -> int:
    """Slots of the work queue for ``num_problems`` (group, restart) problems of ``size`` rows:
    :data:`POOL_ROWS` / ``size`` (at least 16), at most ``num_problems``."""
    return int(min(num_problems, max(16, POOL_ROWS // size)))


def fit_em_batch(key: Array, x: Array, weights: Array, *, num_components: int,
                 num_restarts: int = 4, init: str = "mixed", max_iter: int = 100,
                 tol: float = em.THESIS_TOL, reg_covar: Array | None = None,
                 outliers: bool = True, pool: int | None = None, row_tol: float = 0.0,
                 screen_iter: int = 0, background=None, gross: Array | None = None):
    """EM with restarts for a batch of padded groups through one work queue (eqs. 6.7-6.11).

    Every (group, restart) pair is one problem; the starts are those of
    :func:`toapos.inference.em.fit_em` for each group (the same key for every group), and the
    problems run through :func:`toapos.inference.em.iterate_pool`: ``pool`` slots, each
    refilled with the next problem when its problem stops [N-43], so no slot waits for the
    slowest restart of the batch.  The best restart of each group is kept
    (:func:`toapos.inference.em.select_best`) after
    :func:`toapos.inference.em.refit_settled`'s finish [N-45, N-75], its continuations run
    through the same queue in the same loop (:func:`toapos.inference.em.refit_phases`); with
    screening the screen runs in that queue too, its leaders continued in the first G of its
    slots' problems (:func:`toapos.inference.em.screened_phases`, [N-59]).  Same fits as
    ``vmap`` of ``fit_em`` (tested).

    Args:
        key: PRNG key, the same for every group (as ``fit_mixture(seed=...)`` uses it).
        x: ``(G, S, D)`` data, each group padded to S rows (padding values finite, any).
        weights: ``(G, S)`` True / 1 for a real row, False / 0 for padding (a boolean mask
            takes the faster 1-D log-likelihood [N-42]; float frequency weights are allowed).
        num_components, num_restarts, init, max_iter, tol: see :func:`toapos.inference.em.fit_em`.
        reg_covar: ``(G,)`` covariance floors [units^2]; default
            :func:`toapos.inference.em.default_reg_covar` of each group.
        outliers: fit each group's uniform outlier background
            (:func:`toapos.inference.em.default_background`, [N-36]) beside the K components.
        pool: slots of the work queue (static; default :func:`pool_slots`).
        row_tol: per-row part of each group's threshold ``max(tol, row_tol * n_g)``
            (:func:`toapos.inference.em.stopping_tol`, [N-57]).
        screen_iter: after this many iterations only each group's best restart continues
            (:func:`toapos.inference.em.run_restarts`, [N-59]; 0: every restart to the end).
        background, gross: each group's initial background and ``(G, S)`` gross outliers as
            :func:`host_setup` computes them (default: computed here, the same values); used
            with ``outliers`` only.

    Returns:
        ``(best, restart_objectives, log_likelihood, reg_covar, gross)``: the best
        :class:`~toapos.inference.em.EMResult` per group (leading axis G, its ``background``
        fitted when ``outliers``), ``(G, R)`` objectives of every restart, ``(G,)``
        log-likelihood (6.4) at the best parameters, ``(G,)`` the floors used and ``(G, S)``
        the gross outliers (:func:`toapos.inference.em.gross_outliers`; all False without
        ``outliers``).

    Compiled with :data:`toapos.inference.em.EM_COMPILER_OPTIONS` [N-74]; with JAX's
    persistent compilation cache on (the CLI's), the program is exported once and later
    processes call the stored program without tracing it (:func:`toapos.inference.em.exported_call`,
    [N-76]).
    """
    static, args = _batch_call(key, x, weights, num_components=num_components,
                               num_restarts=num_restarts, init=init, max_iter=max_iter, tol=tol,
                               reg_covar=reg_covar, outliers=outliers, pool=pool,
                               row_tol=row_tol, screen_iter=screen_iter, background=background,
                               gross=gross)
    # a program compiled here or shipped by another process (the Dask engine's) [N-80]
    out = em.loaded_call("fit_em_batch", args, static=static,
                         compiler_options=em.EM_COMPILER_OPTIONS)
    if out is None:
        out = em.exported_call("fit_em_batch", _batch_program(static), args, static=static,
                               compiler_options=em.EM_COMPILER_OPTIONS)
    if out is None:
        out = _fit_em_batch_jit(*args, **static)
    return out


def _batch_call(key, x, weights, *, num_components: int, num_restarts: int = 4,
                init: str = "mixed", max_iter: int = 100, tol: float = em.THESIS_TOL,
                reg_covar=None, outliers: bool = True, pool: int | None = None,
                row_tol: float = 0.0, screen_iter: int = 0, background=None,
                gross=None) -> tuple[dict, tuple]:
    """``(static options, array arguments)`` of the program of a :func:`fit_em_batch` call
    (its defaults): what the program is compiled, exported, shipped and looked up by."""
    static = {"num_components": num_components, "num_restarts": num_restarts, "init": init,
              "max_iter": max_iter, "outliers": outliers, "pool": pool,
              "screen_iter": screen_iter}
    return static, (key, x, weights, tol, reg_covar, row_tol, background, gross)


def _batch_program(static: dict):
    """The program of :func:`fit_em_batch` with its static options baked in, a function of
    the arguments ``(key, x, weights, tol, reg_covar, row_tol, background, gross)``."""
    def program(key, x, weights, tol, reg_covar, row_tol, background, gross):
        return _fit_em_batch_positional(key, x, weights, tol, reg_covar, row_tol, background,
                                        gross, **static)

    return program


def compile_em_batch(key: Array, x: Array, weights: Array, *, num_components: int,
                     num_restarts: int = 4, init: str = "mixed", max_iter: int = 100,
                     tol: float = em.THESIS_TOL, reg_covar: Array | None = None,
                     outliers: bool = True, pool: int | None = None, row_tol: float = 0.0,
                     screen_iter: int = 0, background=None, gross: Array | None = None):
    """Compile the program :func:`fit_em_batch` runs for arguments of these shapes and dtypes
    (the values do not matter), keep it in this process (its later calls of these shapes run
    it) and return it serialized for other processes, or None [N-80]: None also when the
    program is in the persistent cache already (an earlier run exported it, [N-76]; every
    process then reads it from there as :func:`fit_em_batch` does, nothing is compiled here).

    The program is the one :func:`fit_em_batch` would compile: with JAX's persistent cache
    on, the exported program [N-76] (its executable written to the cache); else the jitted
    one.  Another process passes the bytes to
    :func:`toapos.inference.em.load_program` and runs the same executable: the same numbers,
    bit for bit, without compiling.
    """
    static, args = _batch_call(key, x, weights, num_components=num_components,
                               num_restarts=num_restarts, init=init, max_iter=max_iter, tol=tol,
                               reg_covar=reg_covar, outliers=outliers, pool=pool,
                               row_tol=row_tol, screen_iter=screen_iter, background=background,
                               gross=gross)
    opts = em.EM_COMPILER_OPTIONS
    digest = em.program_key("fit_em_batch", args, static=static, compiler_options=opts)
    if em.has_program(digest):  # compiled or loaded here before: no compilation
        return em.ship_program(digest)
    if em.exported_stored("fit_em_batch", args, static=static, compiler_options=opts):
        return None  # an earlier run compiled it: every process reads it from the cache
    exp = em.exported_program("fit_em_batch", _batch_program(static), args, static=static,
                              compiler_options=opts)
    lowered = (_fit_em_batch_jit.lower(*args, **static) if exp is None
               else jax.jit(exp.call, compiler_options=opts).lower(*args))
    em.compile_program(digest, lowered)
    return em.ship_program(digest)


def _fit_em_batch(key: Array, x: Array, weights: Array, *, num_components: int,
                  num_restarts: int, init: str, max_iter: int, tol: float,
                  reg_covar: Array | None, outliers: bool, pool: int | None, row_tol: float,
                  screen_iter: int, background, gross: Array | None):
    """The program of :func:`fit_em_batch` (its arguments), compiled by
    :data:`_fit_em_batch_jit` or exported."""
    num_groups, size, dim = x.shape
    r = int(num_restarts)
    if reg_covar is None:
        reg_covar = jax.vmap(lambda xg, wg: em.default_reg_covar(xg, weights=wg))(x, weights)
    backgrounds = None
    if outliers:
        backgrounds = jax.vmap(em.default_background)(x, weights) if background is None \
            else background
        if gross is None:
            gross = jax.vmap(em.gross_outliers)(x, weights)

    def starts(xg, wg, far):
        w0 = None if far is None else jnp.where(far, 0.0, wg.astype(xg.dtype))  # init_weights
        return em._init_batch(key, xg, num_components, r, init, w0 if outliers else wg)

    inits = jax.vmap(starts)(x, weights, gross)  # (G, R, ...)
    flat = lambda a: a.reshape((num_groups * r,) + a.shape[2:])  # noqa: E731
    theta0 = (jax.tree.map(flat, inits),
              None if backgrounds is None else jax.tree.map(lambda a: jnp.repeat(a, r, axis=0),
                                                            backgrounds))
    if dim == 1:
        unit = em.unit_weights(weights)
        data = (jax.vmap(em.prepare_1d)(x[..., 0], weights), reg_covar)

        def step(d, theta):
            p, b, obj, ok = em.update_1d(d[0], d[1], theta[0], theta[1], unit)
            return (p, b), obj, ok
    else:
        data = (x, weights, reg_covar)

        def step(d, theta):
            p, b, obj, ok = em.em_update(theta[0], d[0], d[1], d[2], theta[1])
            return (p, b), obj, ok

    step = jax.jit(step)  # traced once, however many loops run it
    slots = pool_slots(num_groups * r, size) if pool is None else int(pool)
    tols = em.stopping_tol(tol, row_tol, jnp.sum(weights.astype(x.dtype), axis=1))

    def settle(res, of):  # (2, P): the two starts of every run and where each continues
        starts, active = jax.vmap(lambda r, xg, wg: em.refit_starts(
            r, xg, wg, max_iter=max_iter))(res, x[of], weights[of])
        return jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), (starts, active))

    pick = jax.vmap(lambda p: em.select_best(p)[0], in_axes=1)
    problems = jnp.repeat(jnp.arange(num_groups), r)
    states0 = jax.vmap(lambda th: em._loop_start(th, max_iter))(theta0)

    def run(states, of=problems, limit=None, count=None):  # the work queue [N-43]
        return em.iterate_pool(step, data, None, of, max_iter=max_iter, tol=tols, pool=slots,
                               states0=states, limit=limit, count=count)

    if 0 < screen_iter < max_iter and r > 1:
        # the best restart of each group continues [N-59], with its continuations [N-75], in
        # the screen's loop: one work queue compiled once
        lead = jnp.arange(num_groups)
        best, objectives = em.screened_phases(
            run, states0, num_groups, screen_iter=screen_iter, max_iter=max_iter,
            settle=(lambda res: settle(res, lead)) if outliers else None,
            pick=pick if outliers else None)
    else:
        # every restart to the end, each finished as refit_settled finishes it, the
        # continuations in the same queue (refit_phases, [N-75])
        runs = run(states0) if not outliers else em.refit_phases(
            run, states0, lambda res: settle(res, problems), pick)
        runs = jax.tree.map(lambda a: a.reshape((num_groups, r) + a.shape[1:]), runs)
        best, _ = jax.vmap(em.select_best)(runs)
        objectives = runs.objective
    ll = jax.vmap(em.log_likelihood)(best.params, x, weights, best.background)
    if not outliers:
        gross = jnp.zeros(weights.shape, bool)
    return best, objectives, ll, reg_covar, gross


def _fit_em_batch_positional(key, x, weights, tol, reg_covar, row_tol, background, gross, *,
                             num_components, num_restarts, init, max_iter, outliers, pool,
                             screen_iter):
    """:func:`_fit_em_batch` with its array arguments positional (as a compiled executable,
    shipped or exported, is called)."""
    return _fit_em_batch(key, x, weights, tol=tol, reg_covar=reg_covar, row_tol=row_tol,
                         background=background, gross=gross, num_components=num_components,
                         num_restarts=num_restarts, init=init, max_iter=max_iter,
                         outliers=outliers, pool=pool, screen_iter=screen_iter)


_fit_em_batch_jit = partial(
    jax.jit, static_argnames=("num_components", "num_restarts", "init", "max_iter", "outliers",
                              "pool", "screen_iter"),
    compiler_options=em.EM_COMPILER_OPTIONS)(_fit_em_batch_positional)  # [N-74]


def host_key(seed: int):
    """``jax.random.PRNGKey(seed)`` built on the host (the threefry key ``[0, seed]`` of a seed in
    [0, 2^32)), so a run compiles no seeding program; other seeds through ``PRNGKey``."""
    seed = int(seed)
    if 0 <= seed < 1 << 32 and jax.config.jax_default_prng_impl == "threefry2x32":
        return np.array([0, seed], dtype=np.uint32)
    return jax.random.PRNGKey(seed)


def host_setup(x: np.ndarray, mask: np.ndarray):
    """Each padded group's covariance floor, initial background and gross outliers in NumPy:
    ``(reg_covar (G,), UniformBackground, gross (G, S))``, the values
    :func:`toapos.inference.em.default_reg_covar`, :func:`~toapos.inference.em.default_background`
    and :func:`~toapos.inference.em.gross_outliers` give on ``(x[g], mask[g])`` (the same order
    statistics: the lower median of the real rows; the mean-absolute-deviation fallback of a
    zero MAD summed in another order).  On the host, so the compiled batch program does not
    trace its sorts and reductions on every run.

    Args:
        x: ``(G, S, D)`` padded data; mask: ``(G, S)`` True for a real row (at least one).
    """
    from toapos.models.noise import UniformBackground

    x = np.asarray(x, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    m = mask[..., None]
    n = mask.sum(axis=1)
    mid = ((n - 1) // 2)[:, None, None]

    def lower_median(v):  # (G, S, D) -> (G, 1, D) over the real rows
        return np.take_along_axis(np.sort(np.where(m, v, np.inf), axis=1), mid, axis=1)

    med = lower_median(x)
    dev = np.abs(x - med)
    mad = 1.4826 * lower_median(dev)
    mean_abs = 1.2533 * np.sum(np.where(m, dev, 0.0), axis=1, keepdims=True) / n[:, None, None]
    s = np.where(mad > 0, mad, mean_abs)  # (G, 1, D)
    reg = 1e-6 * np.mean(s[:, 0, :] ** 2, axis=1)
    gross = np.any(dev > em.GROSS_OUTLIER_SDS * s, axis=2) & mask
    lo = np.min(np.where(m, x, np.inf), axis=1)
    hi = np.max(np.where(m, x, -np.inf), axis=1)
    pad = em.BACKGROUND_PAD * (hi - lo)
    w0 = np.clip(gross.sum(axis=1) / n, em.MIN_BACKGROUND_WEIGHT, 0.5)
    low, high = lo - pad, hi + pad
    if x.shape[2] == 1:
        low, high = low[:, 0], high[:, 0]
    return reg, UniformBackground(w0, low, high), gross


def _padded(groups: list[np.ndarray], size: int, count: int):
    """``(count, size, D)`` data and a ``(count, size)`` boolean mask of the real rows (0/1
    weights [N-42]); missing groups copy group 0."""
    d = groups[0].shape[1]
    x = np.zeros((count, size, d))
    w = np.zeros((count, size), bool)
    for i in range(count):
        g = groups[i] if i < len(groups) else groups[0]
        x[i, :len(g)] = g
        w[i, :len(g)] = True
    return x, w


def _batch_options(k: int, num_restarts, init, max_iter, tol, outliers, row_tol,
                   screen_iter) -> dict:
    """The options :func:`fit_em_groups` passes to :func:`fit_em_batch` (defaults filled)."""
    return {"num_components": int(k),
            "num_restarts": 4 if num_restarts is None else int(num_restarts),
            "init": "mixed" if init is None else init,
            "max_iter": 100 if max_iter is None else int(max_iter),
            "tol": em.THESIS_TOL if tol is None else float(tol), "outliers": outliers is not None,
            "row_tol": em.default_row_tol(tol, row_tol),
            "screen_iter": em.SCREEN_ITER if screen_iter is None else int(screen_iter)}


def _batch_arguments(groups: list[np.ndarray], size: int, count: int, reg_covar, outliers):
    """``(x, mask, {reg_covar, background, gross})`` of one call of :func:`fit_em_batch` on
    ``groups`` padded to ``size`` rows and ``count`` groups, its set-up computed on the host
    (:func:`host_setup`, not traced per run)."""
    x, w = _padded(groups, size, count)
    reg, bg, far = host_setup(x, w)
    if reg_covar is not None:
        reg = np.full((count,), float(reg_covar))
    extra = {"background": bg, "gross": far} if outliers is not None else {}
    return x, w, {"reg_covar": reg, **extra}


def compile_em_groups(size: int, count: int, dim: int, num_components: int, *, seed: int = 0,
                      num_restarts: int | None = None, init: str | None = None,
                      max_iter: int | None = None, tol: float | None = None,
                      reg_covar: float | None = None, outliers: str | None = "uniform",
                      row_tol: float | None = None,
                      screen_iter: int | None = None) -> bytes | None:
    """Compile the program :func:`fit_em_groups` runs for calls of ``count`` groups padded to
    ``size`` rows of ``dim`` columns (its other arguments as :func:`fit_em_groups` takes
    them), keep it in this process and return it serialized (:func:`compile_em_batch`), or
    None when it cannot be serialized [N-80].

    What the Dask engine's first task of a program runs: the program's fit tasks, on any
    worker, load these bytes (:func:`toapos.inference.em.load_program`) instead of compiling.
    """
    key, x, w, kw = _groups_program(size, count, dim, num_components, seed, num_restarts, init,
                                    max_iter, tol, reg_covar, outliers, row_tol, screen_iter)
    return compile_em_batch(key, x, w, **kw)


def em_groups_stored(size: int, count: int, dim: int, num_components: int, *, seed: int = 0,
                     num_restarts: int | None = None, init: str | None = None,
                     max_iter: int | None = None, tol: float | None = None,
                     reg_covar: float | None = None, outliers: str | None = "uniform",
                     row_tol: float | None = None, screen_iter: int | None = None) -> bool:
    """Whether the program of :func:`compile_em_groups` is among the exported programs of the
    persistent cache (an earlier run compiled it, [N-76]): the Dask engine's client then
    lets every worker read it from the cache instead of having one compile it [N-80]."""
    key, x, w, kw = _groups_program(size, count, dim, num_components, seed, num_restarts, init,
                                    max_iter, tol, reg_covar, outliers, row_tol, screen_iter)
    static, args = _batch_call(key, x, w, **kw)
    return em.exported_stored("fit_em_batch", args, static=static,
                              compiler_options=em.EM_COMPILER_OPTIONS)


def _groups_program(size, count, dim, num_components, seed, num_restarts, init, max_iter, tol,
                    reg_covar, outliers, row_tol, screen_iter):
    """``(key, x, mask, keyword arguments)`` of a :func:`fit_em_batch` call of
    :func:`fit_em_groups` on ``count`` groups of ``size`` rows (any values)."""
    if outliers not in em.OUTLIER_MODELS:
        raise ValueError(f"outliers must be 'uniform' or None, got {outliers!r}")
    options = _batch_options(num_components, num_restarts, init, max_iter, tol, outliers,
                             row_tol, screen_iter)
    rows = np.linspace(-1.0, 1.0, int(size))[:, None] * np.ones((1, int(dim)))
    x, w, extra = _batch_arguments([rows], int(size), int(count), reg_covar, outliers)
    return host_key(seed), x, w, {**extra, **options}


def fit_em_groups(groups: list[np.ndarray], num_components: int, *, seed: int = 0,
                  num_restarts: int | None = None, init: str | None = None,
                  max_iter: int | None = None, tol: float | None = None,
                  reg_covar: float | None = None, outliers: str | None = "uniform",
                  tick=None, row_tol: float | None = None,
                  screen_iter: int | None = None, bucket: int | None = None,
                  batch: int | None = None) -> list[dict]:
    """Fit one K-component mixture by EM to each of many groups, batched by bucket size.

    Groups of at least :data:`toapos.inference.em.LARGE_ROWS` rows are fitted one by one as
    ``fit_mixture`` fits them (restarts on a subsample, [N-58]), but padded to their
    :func:`chunk_bucket` so that groups of similar size share the compiled continuation
    (:func:`_large_group`, [N-79]); all other groups in batches (those of 32,769-65,535
    rows in the bucket of 65,536).

    Args:
        groups: ``(n_g, D)`` float arrays (the same D for all).
        num_components: K.
        seed: seed of every group's starts (``PRNGKey(seed)``, as ``fit_mixture``).
        num_restarts, init, max_iter, tol, reg_covar: as :func:`toapos.fit_mixture` (defaults 4,
            ``"mixed"``, 100, exp(-6), the MAD-based floor of each group).
        outliers: ``"uniform"`` (default, as ``fit_mixture``) or None: the outlier background
            [N-36]; a group with too few inliers, or whose fitted background leaves fewer inliers
            than the J(k) parameters, gets the ``error`` ``fit_mixture`` raises.
        tick: called with the number of groups done after each batch (a progress bar).
        row_tol: per-row part of the stopping threshold (default 1e-6, or 0 when ``tol`` is
            given, [N-57]).
        screen_iter: restart screening (default 10 iterations, [N-59]; 0: every restart to the
            end).
        bucket: pad every group of fewer than ``LARGE_ROWS`` rows to this many rows instead of
            its (merged) bucket size: the Dask engine gives each task the bucket the groups
            have among all groups (:func:`plan_buckets`), so a task pads as the local engine
            does [N-71].  At least the largest group's :func:`bucket_size`.
        batch: groups per compiled call, every call padded to it (default
            :func:`batch_groups`; a bucket of several calls pads its last call to a full one,
            so each bucket size is one compiled program [N-71]).

    Returns:
        One dict per group, in order: the fit (``weights (K,)``, ``means (K, D)``,
        ``covariances (K, D, D)``, ``log_likelihood``, ``num_iterations``, ``converged``,
        ``reg_covar``, ``restart_log_likelihoods``, ``seconds``: the group's share of its
        batch; with the background ``background`` as ``(weight, low, high)`` and
        ``num_gross_outliers``) or ``{"error": reason}`` for data that cannot be fitted.
    """
    if outliers not in em.OUTLIER_MODELS:
        raise ValueError(f"outliers must be 'uniform' or None, got {outliers!r}")
    k = int(num_components)
    groups = list(groups)
    out: list[dict | None] = [None] * len(groups)
    valid: dict[int, list[int]] = {}
    for i, g in enumerate(groups):
        try:
            groups[i] = validate_data(g, k)
        except ValueError as err:
            out[i] = {"error": str(err)}
            continue
        valid.setdefault(-1 if len(groups[i]) >= em.LARGE_ROWS else bucket_size(len(groups[i])),
                         []).append(i)
    key = host_key(seed)
    options = _batch_options(k, num_restarts, init, max_iter, tol, outliers, row_tol,
                             screen_iter)
    for i in valid.pop(-1, []):  # one by one, padded to a chunk bucket [N-79]
        out[i] = _large_group(groups[i], seed, reg_covar, outliers, options)
        if tick is not None:
            tick(1)
    if bucket is not None and valid:
        if int(bucket) < max(valid):
            raise ValueError(f"bucket={bucket} is smaller than a group's bucket {max(valid)}")
        valid = {int(bucket): sorted(i for m in valid.values() for i in m)}
    for size, members in (valid if bucket is not None else merge_buckets(valid)).items():
        per_call = batch_groups(size) if batch is None else max(1, int(batch))
        for start in range(0, len(members), per_call):
            ids = members[start:start + per_call]
            t0 = time.perf_counter()
            # the last call of a bucket of several calls (or of a fixed batch) is padded to a
            # full call: one compiled program per bucket size [N-71]
            count = per_call if (batch is not None or len(members) > per_call) \
                else batch_count(len(ids), size)
            x, w, extra = _batch_arguments([groups[i] for i in ids], size, count, reg_covar,
                                           outliers)
            best, objectives, ll, regs, gross = jax.device_get(  # NumPy in: no staging programs
                fit_em_batch(key, x, w, **extra, **options))
            seconds = (time.perf_counter() - t0) / len(ids)
            for j, i in enumerate(ids):
                g = groups[i]
                message = None
                if outliers is not None:  # the checks and messages of fit_mixture, in its order
                    far = gross[j, :len(g)]
                    inliers = g[~far]
                    message = em.background_data_error(len(g), len(inliers),
                                                       num_distinct_rows(inliers), k,
                                                       g.shape[1])
                if message is None and not bool(best.ok[j]):
                    message = "em: every restart produced a non-finite log-likelihood"
                if message is None and outliers is not None:
                    message = em.background_share_error(
                        "em", float(best.background.weight[j]), len(g), k, g.shape[1])
                if message is not None:
                    out[i] = {"error": message}
                    continue
                out[i] = {"weights": best.params.weights[j], "means": best.params.means[j],
                          "covariances": best.params.covariances[j],
                          "log_likelihood": float(ll[j]),
                          "num_iterations": int(best.num_iterations[j]),
                          "converged": bool(best.converged[j]), "reg_covar": float(regs[j]),
                          "restart_log_likelihoods": objectives[j].tolist(),
                          "seconds": seconds}
                if outliers is not None:
                    bg = best.background
                    out[i]["background"] = (float(bg.weight[j]), np.asarray(bg.low[j]),
                                            np.asarray(bg.high[j]))
                    out[i]["num_gross_outliers"] = int(far.sum())
            if tick is not None:
                tick(len(ids))
    return out


_LARGE_PAD_ROWS = 1 << 21
"""Groups of ``LARGE_ROWS`` up to this many rows are padded to their :func:`chunk_bucket` for
the continuation on all rows (:func:`_large_group`, [N-79]); larger ones keep their shape
(the masked pass's extra cost per iteration would exceed a compilation)."""


def _large_group(x: np.ndarray, seed: int, reg_covar, outliers, options: dict) -> dict:
    """The result dict of :func:`fit_em_groups` for one group of at least
    :data:`~toapos.inference.em.LARGE_ROWS` rows: :func:`toapos.inference.em.fit_mixture_em`
    with the continuation padded to the group's :func:`chunk_bucket` up to
    :data:`_LARGE_PAD_ROWS` rows [N-79]."""
    pad = chunk_bucket(len(x)) if len(x) <= _LARGE_PAD_ROWS else None
    try:
        fit = em.fit_mixture_em(x, options["num_components"], seed=seed,
                                max_iter=options["max_iter"], tol=options["tol"],
                                num_restarts=options["num_restarts"], init=options["init"],
                                reg_covar=reg_covar, outliers=outliers,
                                row_tol=options["row_tol"], screen_iter=options["screen_iter"],
                                pad_rows=pad)
    except ValueError as err:
        return {"error": str(err)}
    rec = {"weights": fit.weights, "means": fit.means, "covariances": fit.covariances,
           "log_likelihood": float(fit.log_likelihood),
           "num_iterations": int(fit.num_iterations), "converged": bool(fit.converged),
           "reg_covar": float(fit.info["reg_covar"]),
           "restart_log_likelihoods": list(fit.info["restart_log_likelihoods"]),
           "seconds": float(fit.seconds)}
    if outliers is not None:
        bg = fit.background
        rec["background"] = (float(bg.weight), np.asarray(bg.low), np.asarray(bg.high))
        rec["num_gross_outliers"] = int(fit.info["num_gross_outliers"])
    return rec


def _pad_components(p, k_max: int):
    """``(R, k, ...)`` start parameters -> ``(R, k_max, ...)``: extra components of weight 0."""
    from toapos.models.noise import MixtureParams

    r, k, d = p.means.shape
    extra = k_max - k
    eye = jnp.broadcast_to(jnp.eye(d, dtype=p.means.dtype), (r, extra, d, d))
    return MixtureParams(jnp.pad(p.weights, ((0, 0), (0, extra))),
                         jnp.pad(p.means, ((0, 0), (0, extra), (0, 0))),
                         jnp.concatenate([p.covariances, eye], axis=1))


@partial(jax.jit, static_argnames=("orders", "num_restarts", "init", "max_iter", "outliers",
                                   "screen_iter"), compiler_options=em.EM_COMPILER_OPTIONS)
def fit_em_orders_batch(key: Array, x: Array, weights: Array, reg_covar: Array, *,
                        orders: tuple[int, ...], num_restarts: int = 4, init: str = "mixed",
                        max_iter: int = 100, tol: float = em.THESIS_TOL, outliers: bool = True,
                        screen_iter: int = 0):
    """EM with restarts for several model orders of one data set, one ``vmap`` (eqs. 6.7-6.11).

    Args:
        key: PRNG key (as ``fit_mixture(seed=...)`` uses it, the same for every order).
        x: ``(N, D)`` data (padding rows finite, any); weights: ``(N,)`` (0 = padding).
        reg_covar: ``()`` covariance floor [units^2] (the same for every order).
        orders: the component counts k (static).
        num_restarts, init, max_iter, tol: see :func:`toapos.inference.em.fit_em`.
        outliers: fit the uniform outlier background (:func:`toapos.inference.em.
            default_background`, [N-36]) beside the components of every order.
        screen_iter: restart screening per order (:func:`toapos.inference.em.run_restarts`,
            [N-59]; 0: every restart to the end).

    Returns:
        ``(best, restart_objectives)``: the best :class:`~toapos.inference.em.EMResult` per order
        (leading axis ``len(orders)``, K_max = max(orders) components, those beyond k of weight
        0; ``background`` fitted when ``outliers``) and the ``(len(orders), R)`` objectives of
        every restart.
    """
    k_max = max(orders)
    background = em.default_background(x, weights) if outliers else None
    start_weights = em.init_weights(x, weights, background)
    starts = [_pad_components(em._init_batch(key, x, k, num_restarts, init, start_weights),
                              k_max) for k in orders]
    inits = jax.tree.map(lambda *a: jnp.stack(a), *starts)

    best, runs = jax.vmap(lambda p: em.run_restarts(
        x, p, max_iter=max_iter, tol=tol, reg_covar=reg_covar, weights=weights,
        background=background, screen_iter=screen_iter))(inits)
    return best, runs.objective


def fit_em_orders(x: np.ndarray, orders, *, seed: int = 0, weights: np.ndarray | None = None,
                  num_restarts: int | None = None, init: str | None = None,
                  max_iter: int | None = None, tol: float | None = None,
                  reg_covar: float | None = None, outliers: str | None = "uniform",
                  row_tol: float | None = None, screen_iter: int | None = None) -> list:
    """EM fits of k = each of ``orders`` components to ``x``, all in one compiled call.

    Each fit is the one ``fit_mixture(x, k, method="em", seed=seed, weights=weights)`` gives
    (same starts, same iteration; tested to 1e-8).  Data of at least
    :data:`toapos.inference.em.LARGE_ROWS` rows are fitted order by order by ``fit_mixture``'s
    own path (restarts on a subsample, [N-58]).

    Args:
        x: ``(N, D)`` validated float data (:func:`~toapos.inference.fit_result.validate_data`
            for max(orders)); weights: ``(N,)`` positive frequency weights or None.
        orders: increasing component counts.
        seed, num_restarts, init, max_iter, tol, reg_covar, outliers, row_tol, screen_iter: as
            :func:`toapos.fit_mixture` (``outliers`` ``"uniform"`` or None [N-36]).

    Returns:
        One :class:`~toapos.inference.fit_result.MixtureFit` per order (``seconds``: its share
        of the call).

    Raises:
        ValueError: data with too few inliers for max(orders) with the background, every
            restart of some order with a non-finite log-likelihood, or a background that leaves
            too few inliers (as ``fit_mixture``).
    """
    from toapos.inference.fit_result import check_finite_fit, warn_collapsed
    from toapos.models.noise import MixtureParams

    orders = tuple(int(k) for k in orders)
    t0 = time.perf_counter()
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    row_tol = em.default_row_tol(tol, row_tol)
    if n >= em.LARGE_ROWS:
        return [check_finite_fit(em.fit_mixture_em(
            x, k, seed=seed, max_iter=max_iter, tol=tol, num_restarts=num_restarts, init=init,
            reg_covar=reg_covar, weights=weights, outliers=outliers, row_tol=row_tol,
            screen_iter=screen_iter)) for k in orders]
    screen_iter = em.SCREEN_ITER if screen_iter is None else int(screen_iter)
    num_gross = 0
    for k in sorted(set(orders)):  # the checks of fit_mixture, smallest order first
        _, num_gross = em.prepare_background(x, k, outliers, weights)
    xj, wj = em.bucket_padded(jnp.asarray(x), weights)  # fit_mixture's bucket [N-64]
    reg = jnp.asarray(em.host_reg_covar(x, weights) if reg_covar is None else float(reg_covar))
    init = "mixed" if init is None else init
    tol = em.THESIS_TOL if tol is None else float(tol)
    best, objectives = jax.device_get(fit_em_orders_batch(
        jax.random.PRNGKey(seed), xj, wj, reg, orders=orders,
        num_restarts=4 if num_restarts is None else int(num_restarts), init=init,
        max_iter=100 if max_iter is None else int(max_iter),
        tol=em.stopping_tol(tol, row_tol, float(jnp.sum(wj))), outliers=outliers is not None,
        screen_iter=screen_iter))
    seconds = (time.perf_counter() - t0) / len(orders)
    fits = []
    for o, k in enumerate(orders):
        res = jax.tree.map(lambda a, o=o: a[o], best)
        if not bool(res.ok):
            raise ValueError("em: every restart produced a non-finite log-likelihood")
        res = res._replace(params=MixtureParams(res.params.weights[:k], res.params.means[:k],
                                                res.params.covariances[:k]))
        info = {"restart_log_likelihoods": objectives[o].tolist(), "reg_covar": float(reg),
                "init": init, "tol": tol, "row_tol": row_tol, "outliers": outliers,
                "num_gross_outliers": num_gross}
        fit = em.check_background_share(em.result_to_fit("em", res, x, seconds, info, weights))
        warn_collapsed(fit.covariances, fit.weights, fit.num_samples, float(reg), "em")
        fits.append(check_finite_fit(fit))
    return fits


CHUNK_FINE_ROWS = 1 << 16
"""Chunks of at most this many rows are padded to a power of two (:func:`chunk_bucket`)."""


def chunk_bucket(n: int) -> int:
    """Padded size of a map-reduce chunk of ``n`` rows [N-70]: the next power of two (at least
    :data:`MIN_BUCKET`) up to :data:`CHUNK_FINE_ROWS` rows; above, ``n`` rounded up to a multiple
    of 1/8 of its power of two (8 sizes per octave, at most 12.5 % padding)."""
    n = int(n)
    if n <= CHUNK_FINE_ROWS:
        return bucket_size(n)
    step = 1 << (max(0, n - 1).bit_length() - 4)
    return -(-n // step) * step


def padded_chunk(y: np.ndarray, size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(size, D)`` rows (zeros after the ``n`` real ones) and the ``(size,)`` boolean mask of
    the real rows: a chunk at its :func:`chunk_bucket` size (default) for
    :func:`chunk_statistics` [N-70]."""
    n = y.shape[0]
    size = chunk_bucket(n) if size is None else int(size)
    out = np.zeros((size,) + y.shape[1:], dtype=y.dtype)
    out[:n] = y
    return out, np.arange(size) < n


@jax.jit
def chunk_statistics(y: Array, shift: Array, weights: Array, means: Array, covs: Array,
                     mask: Array | None = None):
    """E-step sufficient statistics of one chunk for R parameter sets (6.9-6.10).

    One compiled program per chunk shape; the map-reduce EM calls it every iteration on every
    chunk, each padded to its :func:`chunk_bucket` (:func:`padded_chunk`, zero-weight rows
    through ``mask``), so a worker compiles once per bucket, not once per partition size [N-70].

    Args:
        y: ``(n, D)`` the chunk's data minus ``shift`` (padding rows: any finite value).
        shift: ``(D,)`` the centring (e.g. the data mean), so the sums do not cancel.
        weights, means, covs: ``(R, K)``, ``(R, K, D)``, ``(R, K, D, D)`` parameter sets (means
            not shifted).
        mask: ``(n,)`` True for a real row, False for padding (None: every row is real); a
            padding row adds nothing to any statistic or to the log-likelihood.

    Returns:
        ``(s0 (R, K), s1 (R, K, D), s2 (R, K, D, D), log_likelihood (R,))`` of the centred data.
    """
    from toapos.models.noise import MixtureParams

    row_w = None if mask is None else jnp.asarray(mask).astype(y.dtype)

    def one(w, m, c):
        log_resp, ll = em.e_step(MixtureParams(w, m - shift, c), y, row_w)
        r = jnp.exp(log_resp)
        if row_w is not None:
            r = r * row_w[:, None]
        return (jnp.sum(r, axis=0), r.T @ y, jnp.einsum("nk,ni,nj->kij", r, y, y), ll)

    return jax.vmap(one)(weights, means, covs)
