"""Restart screening and the continuations in one work queue [N-59, N-75]: the grouped EM
program runs the screen (every restart, a few iterations), the leaders' EM and its two
continuations through one loop (``em.screened_phases``; the loop's ``limit`` and ``count``);
the fits are those of the two-loop composition it replaced, bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.inference import em

G, SIZE, K, R = 6, 64, 2, 3
SCREEN, MAX_ITER, TOL = 4, 40, 1e-3


@pytest.fixture(scope="module")
def problem():
    """Six 1-D groups of 30-64 rows (LOS/NLOS mixtures, one with gross outliers), their R
    starts each, the fused 1-D step and its data, as ``fit_em_batch`` builds them."""
    rng = np.random.default_rng(8)
    n = rng.integers(30, SIZE + 1, G)
    x = np.zeros((G, SIZE))
    for g in range(G):
        z = rng.uniform(size=n[g]) < 0.3
        x[g, :n[g]] = np.where(z, rng.normal(6, 3, n[g]), rng.normal(0, 1, n[g]))
    x[2, :3] = 400.0  # gross outliers: a background that explains rows
    mask = np.arange(SIZE)[None, :] < n[:, None]
    x, mask = jnp.asarray(x), jnp.asarray(mask)

    @jax.jit
    def setup(x, mask):
        inits = jax.vmap(lambda xg, wg: em._init_batch(jax.random.PRNGKey(4), xg[:, None], K,
                                                       R, "mixed", wg))(x, mask)
        bgs = jax.vmap(em.default_background)(x, mask)
        flat = lambda a: a.reshape((G * R,) + a.shape[2:])  # noqa: E731
        theta0 = (jax.tree.map(flat, inits), jax.tree.map(lambda a: jnp.repeat(a, R), bgs))
        return theta0, jax.vmap(em.prepare_1d)(x, mask)

    theta0, data = setup(x, mask)

    def step(d, th):
        p, b, ll, ok = em.update_1d(d, 1e-6, th[0], th[1], True)
        return (p, b), ll, ok

    return {"x": x[..., None], "mask": mask, "theta0": theta0, "data": data, "step": step}


def _settle(x, mask, of):
    def settle(res):
        starts, active = jax.vmap(lambda r, xg, wg: em.refit_starts(
            r, xg, wg, max_iter=MAX_ITER))(res, x[of], mask[of])
        return jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), (starts, active))
    return settle


_pick = jax.vmap(lambda p: em.select_best(p)[0], in_axes=1)


def _assert_same(got, want):
    for u, v in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_limit_and_count_run_the_first_problems_to_the_limit(problem):
    """iterate_pool(limit=L, count=c): the first c problems are iterate_pool's with max_iter = L
    (same counts, flags, parameters; the trace's first L + 1 entries, NaN after), the others
    are returned as given."""
    step, data, theta0 = problem["step"], problem["data"], problem["theta0"]
    owner = jnp.repeat(jnp.arange(G), R)
    count, limit = 7, 5

    @jax.jit
    def both(data, theta0):
        states = jax.vmap(lambda th: em._loop_start(th, MAX_ITER))(theta0)
        got = em.iterate_pool(step, data, None, owner, max_iter=MAX_ITER, tol=TOL, pool=4,
                              tail=1, states0=states, limit=jnp.asarray(limit),
                              count=jnp.asarray(count))
        want = em.iterate_pool(step, data, theta0, owner, max_iter=limit, tol=TOL, pool=4,
                               tail=1)
        return got, want, em._loop_result(states)

    got, want, given = both(data, theta0)
    head = lambda t, sl: jax.tree.map(lambda a: a[sl], t)  # noqa: E731
    assert int(np.max(want.num_iterations[:count])) == limit  # some problems hit the limit
    _assert_same(head(got, slice(None, count))._replace(objective_trace=None),
                 head(want, slice(None, count))._replace(objective_trace=None))
    trace = np.asarray(got.objective_trace[:count])
    np.testing.assert_array_equal(trace[:, :limit + 1], want.objective_trace[:count])
    assert np.all(np.isnan(trace[:, limit + 1:]))
    _assert_same(head(got, slice(count, None)), head(given, slice(count, None)))


@pytest.mark.parametrize("outliers", [True, False])
def test_one_loop_equals_the_screen_then_the_leaders_refit(problem, outliers):
    """screened_phases = the screen through one work queue, then each group's leader resumed
    (its trace padded) through refit_phases in a second: the same best fits and restart
    objectives, bit for bit (with the background's continuations and without)."""
    step, data, x, mask = problem["step"], problem["data"], problem["x"], problem["mask"]
    theta0 = problem["theta0"] if outliers else (problem["theta0"][0], None)
    owner, lead = jnp.repeat(jnp.arange(G), R), jnp.arange(G)
    settle, pick = (_settle(x, mask, lead), _pick) if outliers else (None, None)

    @jax.jit
    def one_loop(data, theta0):
        def run(states, of, limit, count):
            return em.iterate_pool(step, data, None, of, max_iter=MAX_ITER, tol=TOL, pool=4,
                                   tail=1, states0=states, limit=limit, count=count)

        states = jax.vmap(lambda th: em._loop_start(th, MAX_ITER))(theta0)
        return em.screened_phases(run, states, G, screen_iter=SCREEN, max_iter=MAX_ITER,
                                  settle=settle, pick=pick)

    @jax.jit
    def two_loops(data, theta0):  # fit_em_batch's program before the one loop
        first = em.iterate_pool(step, data, theta0, owner, max_iter=SCREEN, tol=TOL, pool=4,
                                tail=1)
        first = jax.tree.map(lambda a: a.reshape((G, R) + a.shape[1:]), first)
        top, idx = jax.vmap(em.select_best)(first)
        top = em.padded_trace(top, MAX_ITER)
        states = jax.vmap(em._resume_state)(top, top.ok & ~top.converged)

        def run(states):
            return em.iterate_pool(step, data, None, lead, max_iter=MAX_ITER, tol=TOL, pool=4,
                                   tail=1, states0=states)

        best = run(states) if not outliers else em.refit_phases(run, states, settle, pick)
        return best, first.objective.at[lead, idx].set(best.objective)

    got, want = one_loop(data, theta0), two_loops(data, theta0)
    assert int(np.max(want[0].num_iterations)) > SCREEN  # the leaders did continue
    _assert_same(got, want)
    if outliers:  # the background's continuations ran somewhere
        assert np.any(np.asarray(want[0].background.weight) != np.asarray(theta0[1].weight[::R]))

