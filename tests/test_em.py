"""EM (Algorithm 5) against scikit-learn, a NumPy oracle, invariants and degenerate data."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference.numpy_em import em as numpy_em
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from toapos.inference import em
from toapos.inference.mixture_fit import fit_mixture
from toapos.models.mixture import MixtureParams
from toapos.models.noise import UniformBackground

# one jitted runner shared by the tests, so each (shape, K) compiles once
RUN = jax.jit(em.run_em, static_argnames="max_iter")
ITERS = 40


_JITTED = {}


def jitted(fn):
    """``fn`` compiled once per test run: eager JAX compiles every primitive on its own, per
    new shape, which cost this file most of its time."""
    if fn not in _JITTED:
        _JITTED[fn] = jax.jit(fn)
    return _JITTED[fn]


def _gmm_2d(rng, n=600):
    a = rng.multivariate_normal([1.0, 2.0], [[1.0, 0.3], [0.3, 0.5]], n // 2)
    b = rng.multivariate_normal([-2.0, 0.5], [[0.6, -0.2], [-0.2, 0.4]], n - n // 2)
    return np.concatenate([a, b])


def _gmm_1d(rng, n=800):
    return np.concatenate([rng.normal(0.0, 1.0, n // 2), rng.normal(4.0, 2.0, n // 4),
                           rng.normal(12.0, 3.0, n - n // 2 - n // 4)])


@pytest.fixture(scope="module")
def data2d():
    return _gmm_2d(np.random.default_rng(1))


@pytest.fixture(scope="module")
def data1d():
    return _gmm_1d(np.random.default_rng(2))


def _start(x, k, seed):
    """Uniform weights, k distinct data rows as means and the data's covariance for every
    component: a start that is not too far off so both runs stay in the same basin (built in
    NumPy: eager JAX would compile each of its primitives per data shape)."""
    x2 = x if x.ndim == 2 else x[:, None]
    idx = np.random.default_rng(seed).choice(len(x2), k, replace=False)
    d = x2.shape[1]
    cov = np.broadcast_to(np.cov(x2.T).reshape(d, d), (k, d, d))
    return MixtureParams(jnp.asarray(np.full(k, 1.0 / k)), jnp.asarray(x2[idx]),
                         jnp.asarray(cov.copy()))


INIT_RANDOM = jax.jit(em.init_thesis_random, static_argnums=2)


@pytest.mark.parametrize("which,k", [("2d", 2), ("1d", 3)])
def test_matches_sklearn_from_same_start(which, k, data2d, data1d):
    x = data2d if which == "2d" else data1d
    p0 = _start(x, k, 3)
    iters, reg = ITERS, 1e-6
    res = RUN(jnp.asarray(x), p0, max_iter=iters, tol=-jnp.inf, reg_covar=reg)
    x2 = x if x.ndim == 2 else x[:, None]
    gm = GaussianMixture(k, covariance_type="full", max_iter=iters, tol=0.0, reg_covar=reg,
                         weights_init=np.asarray(p0.weights), means_init=np.asarray(p0.means),
                         precisions_init=np.linalg.inv(np.asarray(p0.covariances)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gm.fit(x2)
    assert int(res.num_iterations) == iters and not bool(res.converged)
    np.testing.assert_allclose(res.params.weights, gm.weights_, atol=1e-6)
    np.testing.assert_allclose(res.params.means, gm.means_, atol=1e-6)
    np.testing.assert_allclose(res.params.covariances, gm.covariances_, atol=1e-6)


def test_matches_numpy_oracle_and_fused_1d_step(data1d, data2d):
    for x, k in ((data1d, 3), (data2d, 2)):
        p0 = _start(x, k, 5)
        w, m, c, lls = numpy_em(x, p0.weights, p0.means, p0.covariances, ITERS, reg_covar=1e-8)
        res = RUN(jnp.asarray(x), p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8)
        np.testing.assert_allclose(res.params.weights, w, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(res.params.means, m, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(res.params.covariances, c, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(res.objective_trace, lls, rtol=1e-11)
    # the fused 1-D step equals the general E-step + M-step
    x = jnp.asarray(data1d)[:, None]
    p0 = _start(data1d, 3, 7)
    a, lla, _ = jax.jit(em.em_step_1d)(p0, x, 1e-8)
    b, llb, _ = jax.jit(em.em_step)(p0, x, 1e-8)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(lla, llb, rtol=1e-12)


def test_log_likelihood_never_decreases(data2d, data1d):
    for x, k in ((data2d, 2), (data1d, 3)):
        for seed in range(3):
            p0 = INIT_RANDOM(jax.random.PRNGKey(seed), jnp.asarray(x), k)
            res = RUN(jnp.asarray(x), p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=0.0)
            tr = np.asarray(res.objective_trace)
            assert np.all(np.isfinite(tr))
            assert np.all(np.diff(tr) >= -1e-9 * np.abs(tr[1:]))
            assert float(res.objective) == pytest.approx(tr[-1], rel=1e-12)


def test_best_of_restarts_not_below_sklearn(rng):
    for seed in range(3):
        x = _gmm_2d(np.random.default_rng(10 + seed), 600)
        fit = fit_mixture(x, 2, seed=seed, tol=1e-9)
        gm = GaussianMixture(2, n_init=1, tol=1e-9, max_iter=300, random_state=seed).fit(x)
        ll_sk = gm.score(x) * len(x)
        assert fit.log_likelihood >= ll_sk - 1e-6 * abs(ll_sk)
        bg = UniformBackground(*(jnp.asarray(a) for a in fit.background))
        assert fit.log_likelihood == pytest.approx(float(jitted(em.log_likelihood)(
            MixtureParams(jnp.asarray(fit.weights), jnp.asarray(fit.means),
                          jnp.asarray(fit.covariances)), jnp.asarray(x), background=bg)))
        plain = fit_mixture(x, 2, seed=seed, tol=1e-9, outliers=None)  # nested: never higher
        assert plain.background is None and plain.log_likelihood >= ll_sk - 1e-6 * abs(ll_sk)
        assert plain.log_likelihood <= fit.log_likelihood + 1e-6 * abs(ll_sk)


def test_recovers_known_parameters_up_to_permutation():
    rng = np.random.default_rng(4)
    n = 600
    w = np.array([0.3, 0.7])
    mu = np.array([[0.0, 0.0], [4.0, -1.0]])
    cov = np.array([[[1.0, 0.2], [0.2, 0.5]], [[0.8, 0.0], [0.0, 1.5]]])
    z = rng.random(n) < w[0]
    x = np.where(z[:, None], rng.multivariate_normal(mu[0], cov[0], n),
                 rng.multivariate_normal(mu[1], cov[1], n))
    fit = fit_mixture(x, 2, seed=1, tol=1e-9)
    order = np.argsort(fit.means[:, 0])
    nk = w * n
    # 5 standard errors of the component estimators (well separated: ~ complete-data errors)
    assert np.all(np.abs(fit.weights[order] - w) < 5 * np.sqrt(w * (1 - w) / n))
    for k in range(2):
        se_mu = np.sqrt(np.diag(cov[k]) / nk[k])
        assert np.all(np.abs(fit.means[order][k] - mu[k]) < 5 * se_mu)
        se_cov = np.sqrt((cov[k] ** 2 + np.outer(np.diag(cov[k]), np.diag(cov[k]))) / nk[k])
        assert np.all(np.abs(fit.covariances[order][k] - cov[k]) < 5 * se_cov)


def test_stopping_rule_and_cap(data1d):
    x = jnp.asarray(data1d)
    p0 = _start(data1d, 3, 1)
    r = RUN(x, p0, max_iter=ITERS, tol=-jnp.inf)
    assert int(r.num_iterations) == ITERS and not bool(r.converged)
    assert np.isnan(np.asarray(r.objective_trace)).sum() == 0
    r = RUN(x, p0, max_iter=ITERS, tol=1e9)  # any increase is below 1e9 -> stop after 1
    assert int(r.num_iterations) == 1 and bool(r.converged)
    r = RUN(x, p0, max_iter=ITERS, tol=em.THESIS_TOL)
    tr = np.asarray(r.objective_trace)[: int(r.num_iterations) + 1]
    assert bool(r.converged) and tr[-1] - tr[-2] < em.THESIS_TOL
    assert np.all(np.diff(tr[:-1]) >= em.THESIS_TOL)


def test_vmap_over_datasets_equals_loop_and_no_retrace():
    xs = jnp.asarray(np.stack([_gmm_1d(np.random.default_rng(s), 200) for s in range(3)]))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    fn = jax.jit(lambda k, x: em.fit_em(k, x, 2, num_restarts=1, max_iter=20)[0])
    batched = jax.vmap(fn)(keys, xs)
    for i in range(3):
        single = fn(keys[i], xs[i])
        np.testing.assert_allclose(batched.params.means[i], single.params.means, rtol=1e-9)
        assert int(batched.num_iterations[i]) == int(single.num_iterations)
    n_cache = fn._cache_size()
    fn(keys[0], xs[1])
    assert fn._cache_size() == n_cache


def test_degenerate_data():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="non-finite.*row 3"):
        fit_mixture(np.r_[rng.normal(size=3), np.nan, rng.normal(size=10)], 2)
    with pytest.raises(ValueError, match="non-finite"):
        fit_mixture(np.r_[rng.normal(size=10), np.inf], 2)
    with pytest.raises(ValueError, match="constant"):
        fit_mixture(np.full(50, 3.0), 2)
    with pytest.raises(ValueError, match="distinct"):
        fit_mixture(np.repeat([0.0, 1.0], 20), 3)
    with pytest.raises(ValueError, match="fewer than the 11 free parameters"):
        fit_mixture(rng.normal(size=(10, 2)), 2)
    with pytest.raises(ValueError, match="dimension 1 is constant"):
        fit_mixture(np.c_[rng.normal(size=30), np.ones(30)], 1)
    with pytest.raises(ValueError, match="method"):
        fit_mixture(rng.normal(size=30), 1, method="bogus")
    # ties: a component collapses onto the repeated value -> documented floor + warning, no NaN
    x = np.r_[np.zeros(40), rng.normal(0, 1, 60)]
    with pytest.warns(RuntimeWarning, match="collapsed"):
        fit = fit_mixture(x, 2, init="random")
    assert np.all(np.isfinite(fit.covariances)) and np.isfinite(fit.log_likelihood)
    assert np.min(fit.covariances) > 0


# ----------------------------------------------------------------------------------------------
# Sample weights, zero-weight padding and the outlier background in the kernels
# ----------------------------------------------------------------------------------------------


def _expanded(x, counts):
    return np.repeat(x, counts, axis=0)


@pytest.mark.parametrize("which,k", [("1d", 3), ("2d", 2)])
def test_weighted_em_equals_row_expanded(which, k, data1d, data2d):
    """Integer weights fit exactly like the data with each row repeated (same start)."""
    x = (data1d if which == "1d" else data2d)[:300]
    counts = np.random.default_rng(8).integers(0, 4, len(x))  # zeros drop rows
    p0 = _start(x, k, 9)
    a = RUN(jnp.asarray(x), p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8,
            weights=jnp.asarray(counts, float))
    b = RUN(jnp.asarray(_expanded(x, counts)), p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8)
    for u, v in zip(a.params, b.params, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(a.objective_trace, b.objective_trace, rtol=1e-10)


def test_fit_mixture_pads_to_a_bucket_and_equals_the_unpadded_program():
    """[N-64]: fit_mixture's EM runs n <= LARGE_ROWS rows in a power-of-two bucket of
    zero-weight rows; the fit is the exact-shape program's (same starts, iterations and
    restarts, to round-off), and two sizes of one bucket compile one program."""
    rng = np.random.default_rng(5)
    xs = [_gmm_1d(rng, n) for n in (150, 200)]  # both in the bucket of 256 rows
    before = em._fit_em_jit._cache_size()
    fits = [fit_mixture(x, 2, method="em", seed=3) for x in xs]
    assert em._fit_em_jit._cache_size() - before == 1
    x = jnp.asarray(xs[1])[:, None]
    bg, _ = em.prepare_background(np.asarray(x), 2, "uniform", None)
    best, runs = em._fit_em_jit(jax.random.PRNGKey(3), x, num_components=2, init="mixed",
                                max_iter=100, num_restarts=4, tol=em.THESIS_TOL,
                                reg_covar=jnp.asarray(em.host_reg_covar(np.asarray(x), None)),
                                row_tol=em.ROW_TOL, screen_iter=em.SCREEN_ITER, background=bg)
    assert fits[1].num_iterations == int(best.num_iterations)
    np.testing.assert_allclose(fits[1].means, best.params.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fits[1].info["restart_log_likelihoods"], runs.objective,
                               rtol=1e-12)
    xp, wp = em.bucket_padded(x, None)
    assert xp.shape == (256, 1) and wp.dtype == bool and int(wp.sum()) == 200
    assert em.bucket_padded(jnp.zeros((em.LARGE_ROWS + 1, 1)), None)[0].shape[0] \
        == em.LARGE_ROWS + 1


def test_zero_weight_padding_changes_nothing_and_vmaps(data1d, data2d):
    """Padding rows (weight 0, any finite value) change nothing; groups batch under vmap."""
    rng = np.random.default_rng(12)
    for x, k in ((data1d[:250], 3), (data2d[:250], 2)):
        p0 = _start(x, k, 2)
        ref = RUN(jnp.asarray(x), p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8)
        junk = rng.normal(0.0, 1e3, (50,) + x.shape[1:])
        xp = np.concatenate([x, junk])
        wp = np.r_[np.ones(len(x)), np.zeros(50)]
        pad = RUN(jnp.asarray(xp), p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8,
                  weights=jnp.asarray(wp))
        for u, v in zip(pad.params, ref.params, strict=True):
            np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(pad.objective_trace, ref.objective_trace, rtol=1e-12)
    # two groups of different sizes padded into one bucket, vmapped = one run each
    sizes = (180, 300)
    xs = np.zeros((2, 300))
    ws = np.zeros((2, 300))
    for g, m in enumerate(sizes):
        xs[g, :m] = _gmm_1d(np.random.default_rng(20 + g), m)
        ws[g, :m] = 1.0
    starts = jax.tree.map(lambda *a: np.stack(a), *[_start(xs[g, :m], 2, g)
                                                    for g, m in enumerate(sizes)])
    run = jax.vmap(lambda x, w, p: em.run_em(x, p, max_iter=ITERS, tol=1e-8, weights=w))
    batched = jax.jit(run)(jnp.asarray(xs), jnp.asarray(ws), starts)
    for g, m in enumerate(sizes):
        single = RUN(jnp.asarray(xs[g, :m]), jax.tree.map(lambda a, g=g: a[g], starts),
                     max_iter=ITERS, tol=1e-8)
        np.testing.assert_allclose(batched.params.means[g], single.params.means, rtol=1e-10)
        assert int(batched.num_iterations[g]) == int(single.num_iterations)


def test_padded_restarts_never_start_on_padding():
    x = _gmm_1d(np.random.default_rng(3), 200)
    xp = np.r_[x, np.full(100, 1e6)]  # padding far away: a seed there would show
    wp = np.r_[np.ones(200), np.zeros(100)]
    inits = em.init_batch_jit(jax.random.PRNGKey(0), jnp.asarray(xp)[:, None], 3, 8, "mixed",
                           jnp.asarray(wp))
    assert np.max(np.abs(np.asarray(inits.means))) <= np.max(np.abs(x))
    assert np.max(np.asarray(inits.covariances)) < 1e3
    best, _ = jax.jit(lambda k, x, w: em.fit_em(k, x, 3, weights=w))(
        jax.random.PRNGKey(0), jnp.asarray(xp), jnp.asarray(wp))
    assert bool(best.ok) and float(jnp.max(jnp.abs(best.params.means))) < 50


def test_zero_weight_components_stay_frozen(data1d, data2d):
    """A K_max state with zero-weight components runs exactly as the k-component one."""
    for x, k in ((data1d, 2), (data2d, 2)):
        p0 = _start(x, k, 4)
        d = p0.means.shape[1]
        padded = MixtureParams(*(jnp.asarray(a) for a in (
            np.r_[p0.weights, 0.0], np.concatenate([p0.means, np.zeros((1, d))]),
            np.concatenate([p0.covariances, np.eye(d)[None]]))))
        a = RUN(jnp.asarray(x), padded, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8)
        b = RUN(jnp.asarray(x), p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8)
        assert float(np.asarray(a.params.weights)[-1]) == 0.0
        np.testing.assert_allclose(np.asarray(a.params.means)[:k], b.params.means, rtol=1e-10)
        np.testing.assert_allclose(np.asarray(a.params.covariances)[-1], np.eye(d))
        np.testing.assert_allclose(a.objective_trace, b.objective_trace, rtol=1e-12)


def test_fused_1d_step_with_weights_and_background_equals_general(data1d):
    x = jnp.asarray(data1d)[:, None]
    w = jnp.asarray(np.random.default_rng(1).uniform(0.0, 2.0, len(data1d)))
    p0 = _start(data1d, 3, 7)
    bg = jitted(em.default_background)(x, w)._replace(weight=jnp.asarray(0.05))
    a = jax.jit(em.em_update_1d)(p0, x, w, 1e-8, bg)
    b = jax.jit(em.em_update)(p0, x, w, 1e-8, bg)
    for u, v in zip(a[0], b[0], strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a[1].weight, b[1].weight, rtol=1e-10)
    np.testing.assert_allclose(a[2], b[2], rtol=1e-12)
    # a background of weight 0 is no background (to round-off: one more row in the matmul)
    z = bg._replace(weight=jnp.asarray(0.0))
    c = RUN(x, p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8, weights=w, background=z)
    d = RUN(x, p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8, weights=w)
    for u, v in zip(c.params, d.params, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(c.objective_trace, d.objective_trace, rtol=1e-14)
    assert float(c.background.weight) == 0.0


STATS_1D = jax.jit(lambda x, w, p, b, chunk: em.make_stats_1d(x, w, chunk).stats(p, b),
                   static_argnames="chunk")


def test_segment_product_log_likelihood_equals_per_point_logs(data1d):
    """The 1-D pass takes log prod(tot) over runs of points when weights are 0/1 (None or a
    boolean mask); it equals the per-point logs of float weights and the general E-step, over
    several blocks, one block with a ragged size, with a background, and without overflow in
    float32 (each factor is at most the number of terms)."""
    rng = np.random.default_rng(11)
    x = jnp.asarray(data1d)
    mask = rng.uniform(size=len(data1d)) > 0.2
    p0 = _start(data1d, 3, 7)
    bg = jitted(em.default_background)(x)._replace(weight=jnp.asarray(0.05))
    _, ref_ll = jitted(em.e_step)(p0, x[:, None], jnp.asarray(mask, float), bg)
    # 7 blocks of 128 rows (the last ragged) without the background; one block (800 rows
    # padded to 832) with it.  The blocking and the background are separate code paths of the
    # pass, so the two cases cover both of each (every product compiled 8 programs, not 4)
    for chunk, background in ((128, None), (None, bg)):
        sf, llf = STATS_1D(x, jnp.asarray(mask), p0, background, chunk=chunk)
        ss, lls = STATS_1D(x, jnp.asarray(mask, float), p0, background, chunk=chunk)
        np.testing.assert_allclose(sf, ss, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(llf, lls, rtol=1e-13)
        want = jitted(em.log_likelihood)(p0, x, jnp.asarray(mask, float), background)
        np.testing.assert_allclose(llf, want, rtol=1e-12)
        if background is bg:
            np.testing.assert_allclose(llf, ref_ll, rtol=1e-12)
    # float32: 4 terms per point, 2^128 would overflow at runs of 64; the run length is 32
    assert em.segment_length(4, jnp.float32) == 32 and em.segment_length(4, jnp.float64) == 256
    assert em.segment_length(3, jnp.float32) == 64
    x32 = x.astype(jnp.float32)
    p32 = jax.tree.map(lambda a: a.astype(jnp.float32), p0)
    b32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), bg)
    _, ll32 = STATS_1D(x32, None, p32, b32, chunk=256)
    np.testing.assert_allclose(ll32, jitted(em.log_likelihood)(p0, x, None, bg), rtol=1e-5)


def test_unweighted_pass_unmasked_blocks_and_tail_equal_the_general_e_step(data1d):
    """Data without weights run their full blocks unmasked and the rest as one masked block
    [N-73]: with no rest (800 = 25 x 32 rows), a rest (7 x 112 rows + 16), only the rest (one
    block of 832 > 800 rows), with and without a background, the statistics and the
    log-likelihood equal the general E-step's responsibilities summed in NumPy (an independent
    implementation) and the boolean-mask pass."""
    x = jnp.asarray(data1d)
    p0 = _start(data1d, 3, 7)
    bg = jitted(em.default_background)(x)._replace(weight=jnp.asarray(0.05))
    stats = jax.jit(lambda d, p, b: em.stats_1d(d, p, b, True))
    for chunk, full, tail, background in ((32, 25, None, bg), (112, 7, 64, bg),
                                          (None, 0, 832, bg), (112, 7, 64, None)):
        data = jax.jit(em.prepare_1d, static_argnums=2)(x, None, chunk)
        assert data.wb is None and data.yb.shape[0] == full
        assert (data.tail is None) if tail is None else data.tail[0].shape == (tail,)
        s, ll = stats(data, p0, background)
        log_resp, want_ll = jitted(em.e_step)(p0, x[:, None], None, background)
        y = np.asarray(x) - float(data.shift)
        r = np.exp(np.asarray(log_resp))
        want = np.stack([r.sum(0), r.T @ y, r.T @ y**2], axis=1)
        np.testing.assert_allclose(s, want, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(ll, want_ll, rtol=1e-13)
    masked = stats(jax.jit(em.prepare_1d, static_argnums=2)(x, np.ones(len(x), bool), 112), p0,
                   None)
    np.testing.assert_allclose(s, masked[0], rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(ll, masked[1], rtol=1e-14)


def test_em_jit_build_equals_the_default_build(data1d):
    """The fitters' build (:func:`em.em_jit`, 512-bit vectors [N-74]) runs the same iterations
    as XLA's default build, to round-off."""
    x = jnp.asarray(data1d)
    p0 = _start(data1d, 3, 5)
    a = em.em_jit(em.run_em, static_argnames="max_iter")(x, p0, max_iter=ITERS, tol=-jnp.inf,
                                                         reg_covar=1e-8)
    b = RUN(x, p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8)
    for u, v in zip(a.params, b.params, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a.objective_trace, b.objective_trace, rtol=1e-12)


def test_weighted_fit_mixture_and_bad_weights():
    x = _gmm_1d(np.random.default_rng(6), 200)
    counts = np.random.default_rng(7).integers(0, 3, 200)
    fit = fit_mixture(x, 2, weights=counts, tol=1e-10)
    assert fit.num_samples == counts.sum() and len(fit.data) == (counts > 0).sum()
    for bad, msg in (([-1.0] + [1.0] * 199, "non-negative.*row 0"),
                     ([1.0] * 199 + [np.nan], "finite.*row 199"),
                     (np.zeros(200), "all zero"), (np.ones(5), "shape")):
        with pytest.raises(ValueError, match=msg):
            fit_mixture(x, 2, weights=np.asarray(bad))
    with pytest.raises(ValueError, match="em or qb"):
        fit_mixture(x, 2, method="gibbs", weights=counts)


@pytest.mark.parametrize("which,k", [("1d", 3), ("2d", 2)])
def test_background_em_matches_numpy_reference(which, k, data1d, data2d):
    """Weighted EM with the uniform background against the plain NumPy reference."""
    from reference.numpy_em import em_uniform

    rng = np.random.default_rng(31)
    x = (data1d if which == "1d" else data2d)[:400]
    x = np.concatenate([x, rng.uniform(-60.0, 60.0, (20,) + x.shape[1:])])  # real outliers
    c = rng.uniform(0.2, 2.0, len(x))
    p0 = _start(x, k, 6)
    bg = jitted(em.default_background)(jnp.asarray(x), jnp.asarray(c))._replace(
        weight=jnp.asarray(0.2))
    res = RUN(jnp.asarray(x), p0, max_iter=ITERS, tol=-jnp.inf, reg_covar=1e-8,
              weights=jnp.asarray(c), background=bg)
    w, m, cv, w0, lls = em_uniform(x, c, p0.weights, p0.means, p0.covariances, 0.2, bg.low,
                                   bg.high, ITERS, 1e-8)
    np.testing.assert_allclose(res.params.weights, w, rtol=1e-8)
    np.testing.assert_allclose(res.params.means, m, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(res.params.covariances, cv, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(res.background.weight, w0, rtol=1e-8)
    np.testing.assert_allclose(res.objective_trace, lls, rtol=1e-11)
    assert 0.02 < w0 < 0.2  # the 20 uniform rows (~5 %) and some tail mass
    tr = np.asarray(res.objective_trace)
    assert np.all(np.diff(tr) >= -1e-9 * np.abs(tr[1:]))


def _gross_outlier_log(rng, n=2000, share=0.07):
    """UWB-like log: inliers within about +-1 m, and gross outliers near +-3.4e5 m."""
    inl = np.where(rng.random(n) < 0.7, rng.normal(0.0, 0.15, n), rng.normal(0.35, 0.3, n))
    m = int(round(share * n))
    out = rng.choice([-1.0, 1.0], m) * 3.4e5 + rng.normal(0.0, 50.0, m)
    return inl, out


def test_gross_outliers_leave_the_inlier_fit_intact():
    """5-10 % gross outliers of both signs: the inlier density as if fitted on inliers alone."""
    from toapos.models.noise import mixture_log_prob

    rng = np.random.default_rng(13)
    inl, out = _gross_outlier_log(rng, n=1900)  # 2,033 rows: the fits pad to one bucket
    x = rng.permutation(np.r_[inl, out])
    log_prob = jitted(mixture_log_prob)
    fit = fit_mixture(x, 2, seed=0)
    ideal = fit_mixture(inl, 2, seed=0, outliers=None)
    share = len(inl) / len(x)
    assert fit.info["num_gross_outliers"] == len(out)
    assert float(fit.background.weight) == pytest.approx(1 - share, abs=2e-3)
    params = MixtureParams(*(jnp.asarray(a) for a in (fit.weights, fit.means, fit.covariances)))
    bg = UniformBackground(*(jnp.asarray(a) for a in fit.background))
    got = float(np.mean(log_prob(params, jnp.asarray(inl)[:, None], bg)))
    want = float(np.mean(np.log(share) + log_prob(
        MixtureParams(*(jnp.asarray(a) for a in (ideal.weights, ideal.means,
                                                  ideal.covariances))),
        jnp.asarray(inl)[:, None])))
    assert abs(got - want) < 0.05
    # without the background the outliers take components and the inlier density is lost
    plain = fit_mixture(x, 2, seed=0, outliers=None)
    lost = float(np.mean(log_prob(MixtureParams(*(jnp.asarray(a) for a in (
        plain.weights, plain.means, plain.covariances))), jnp.asarray(inl)[:, None])))
    assert lost < want - 1.0


def test_fewer_inliers_than_parameters_is_an_error():
    rng = np.random.default_rng(2)
    x = np.r_[rng.normal(0.0, 1.0, 22), rng.choice([-1e6, 1e6], 18)]
    with pytest.raises(ValueError, match="only 22 of 40 rows.*at least 24 inlier rows"):
        fit_mixture(x, 8)
    fit_mixture(x, 8, outliers=None, num_restarts=1)  # the plain mixture is still defined
    with pytest.raises(ValueError, match="outliers must be"):
        fit_mixture(x, 2, outliers="gauss")


@pytest.mark.parametrize("d", [1, 2])
def test_num_distinct_rows_is_numpys_unique(d):
    from toapos.inference.fit_result import num_distinct_rows

    x = np.random.default_rng(3).integers(0, 4, (50, d)).astype(float)
    assert num_distinct_rows(x) == len(np.unique(x, axis=0))
    assert num_distinct_rows(x[:1]) == 1 and num_distinct_rows(x[:0]) == 0
    assert num_distinct_rows(np.array([[0.0], [-0.0], [np.inf], [np.inf]])) == 2


def test_work_queue_equals_vmapped_iterate():
    """iterate_pool (a pool of slots refilled from a queue as problems stop, stragglers moved
    into smaller batches) = vmap(run_em) problem by problem: the same iteration counts, flags,
    traces and parameters (1-D fused kernel with a background, and the general-D kernel)."""
    rng = np.random.default_rng(21)
    g_count, size, k, r = 5, 64, 2, 3
    n = rng.integers(30, 65, g_count)
    x = np.zeros((g_count, size))
    for g in range(g_count):
        z = rng.uniform(size=n[g]) < 0.3
        x[g, :n[g]] = np.where(z, rng.normal(6, 3, n[g]), rng.normal(0, 1, n[g]))
    mask = jnp.asarray(np.arange(size)[None, :] < n[:, None])
    x = jnp.asarray(x)
    key = jax.random.PRNGKey(4)
    owner = jnp.asarray(np.repeat(np.arange(g_count), r))
    flat = lambda a: a.reshape((g_count * r,) + a.shape[2:])  # noqa: E731

    @jax.jit
    def setup(x, mask):  # one program: eager, each primitive of it compiled on its own
        inits = jax.vmap(lambda xg, wg: em._init_batch(key, xg[:, None], k, r, "mixed", wg))(
            x, mask)
        bgs = jax.vmap(em.default_background)(x, mask)
        want = jax.vmap(lambda xg, wg, ps, bg: jax.vmap(lambda p: em.run_em(
            xg, p, max_iter=60, tol=1e-3, reg_covar=1e-6, weights=wg, background=bg))(ps))(
            x, mask, inits, bgs)
        theta0 = (jax.tree.map(flat, inits), jax.tree.map(lambda a: jnp.repeat(a, r), bgs))
        return jax.tree.map(flat, want), theta0, jax.vmap(em.prepare_1d)(x, mask)

    want, theta0, data = setup(x, mask)

    def step(d, th):
        p, b, ll, ok = em.update_1d(d, 1e-6, th[0], th[1], True)
        return (p, b), ll, ok

    assert len(set(np.asarray(want.num_iterations).tolist())) > 3  # problems stop at many j
    for pool in (4,):
        got = jax.jit(lambda d, t, o, pool=pool: em.iterate_pool(
            step, d, t, o, max_iter=60, tol=1e-3, pool=pool, tail=1))(data, theta0, owner)
        np.testing.assert_array_equal(got.num_iterations, want.num_iterations)
        np.testing.assert_array_equal(got.converged, want.converged)
        np.testing.assert_allclose(got.objective_trace, want.objective_trace, rtol=1e-12)
        for u, v in zip(got.params, want.params, strict=True):
            np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(got.background.weight, want.background.weight, atol=1e-12)
    # general D (here D = 2): the (x, weights) data of em_update
    x2 = jnp.asarray(np.stack([np.asarray(x), 0.5 * np.asarray(x) + 0.1], axis=-1))

    @jax.jit
    def setup2(x2, mask):
        inits2 = jax.vmap(lambda xg, wg: em._init_batch(key, xg, k, r, "kmeans++", wg))(x2, mask)
        want2 = jax.vmap(lambda xg, wg, ps: jax.vmap(lambda p: em.run_em(
            xg, p, max_iter=30, tol=1e-3, reg_covar=1e-6, weights=wg))(ps))(x2, mask, inits2)
        return jax.tree.map(flat, inits2), jax.tree.map(flat, want2)

    inits2, want2 = setup2(x2, mask)

    def step2(d, th):
        p, _, ll, ok = em.em_update(th, d[0], d[1], 1e-6)
        return p, ll, ok

    got2 = jax.jit(lambda d, t, o: em.iterate_pool(step2, d, t, o, max_iter=30, tol=1e-3,
                                                   pool=4, tail=1))((x2, mask), inits2, owner)
    np.testing.assert_array_equal(got2.num_iterations, want2.num_iterations)
    np.testing.assert_allclose(got2.params.covariances, want2.params.covariances, rtol=1e-10,
                               atol=1e-12)


def _log_likelihood_over_w0(params, x, background, grid):
    return jax.vmap(lambda w0: em.log_likelihood(params, x, None,
                                                 background._replace(weight=w0)))(grid)


def test_settle_background_takes_the_maximum_over_w0(data1d):
    """settle_background: where l'(0) <= 0 the background weight becomes 0 and the objective
    the log-likelihood there, which is the largest over a grid of w0 (brute force, the Gaussian
    components fixed); where it keeps w0, a small w0 beats 0 on the grid; with gross outliers
    the result is unchanged."""
    p0 = MixtureParams(jnp.array([0.5, 0.5]), jnp.array([[0.5], [25.0]]),
                       jnp.array([[[10.0]], [[50.0]]]))
    grid = jnp.linspace(0.0, 0.02, 41)
    drops = 0
    for seed in range(8):  # l'(0) < 0 for seed 6 only
        rng = np.random.default_rng(seed)
        nlos = rng.random(200) < 0.3  # a cell's LOS/NLOS errors [m]
        x = jnp.asarray(np.where(nlos, rng.normal(30.0, 6.0, 200), rng.normal(0.0, 2.0, 200)))
        bg = jitted(em.default_background)(x)  # weight 1e-3 (no gross outliers), as EM leaves it
        res = RUN(x, p0, max_iter=ITERS, tol=em.THESIS_TOL, reg_covar=1e-8)
        res = res._replace(background=bg,
                           objective=jitted(em.log_likelihood)(res.params, x, None, bg))
        got = jitted(em.settle_background)(res, x)
        lls = jitted(_log_likelihood_over_w0)(res.params, x, res.background, grid)
        if float(got.background.weight) == 0.0:
            drops += 1
            assert int(jnp.argmax(lls)) == 0
            np.testing.assert_allclose(got.objective, jitted(em.log_likelihood)(res.params, x),
                                       rtol=1e-13)
            assert float(got.objective) >= float(res.objective)
        else:
            assert float(lls[1]) > float(lls[0]) and float(got.objective) == float(res.objective)
    assert drops >= 1
    x = jnp.asarray(data1d)
    p0 = _start(data1d, 3, 7)
    # counter-wrap rows: the background is what explains them; kept as fitted
    wrapped = jnp.concatenate([x, jnp.full((20,), 3.4e5)])
    bgw = jitted(em.default_background)(wrapped)
    resw = RUN(wrapped, p0, max_iter=ITERS, tol=em.THESIS_TOL, reg_covar=1e-8, background=bgw)
    same = jitted(em.settle_background)(resw, wrapped)
    assert float(same.background.weight) == float(resw.background.weight) > 0.02
    assert float(same.objective) == float(resw.objective)
    assert jitted(em.settle_background)(res._replace(background=None), x) is not None


def test_centre_of_the_1d_pass_is_a_sample_median_that_ignores_padding():
    """centre_1d = numpy's lower median of every s-th row of positive weight (brute force);
    zero-weight rows anywhere, or a boolean mask instead of 0/1 floats, change nothing."""
    rng = np.random.default_rng(5)
    for n in (200, 10_001):
        x = rng.normal(3.0, 2.0, n)
        x[:7] = 3.4e5  # gross outliers do not move it
        stride = -(-n // em.CENTRE_ROWS)
        sample = np.sort(x[::stride])
        want = sample[(len(sample) - 1) // 2]
        got = jitted(em.centre_1d)(jnp.asarray(x), np.ones(n))
        assert float(got) == want and abs(float(got) - 3.0) < 0.5
        padded = np.insert(x, rng.integers(0, n, 50), -9.0)
        mask = np.ones(len(padded), bool)
        mask[np.isin(padded, -9.0)] = False
        assert float(jitted(em.centre_1d)(jnp.asarray(padded), jnp.asarray(mask))) == want
        assert float(jitted(em.centre_1d)(jnp.asarray(padded), jnp.asarray(mask, float))) == want


@pytest.mark.parametrize("d", [1, 2])
def test_host_robust_statistics_equal_the_jitted_ones(d):
    """The host (NumPy) median, floor, gross outliers and background of the host fits are the
    jitted functions' values: ties, MAD = 0 and weights included."""
    rng = np.random.default_rng(5)
    # an odd and an even N (each size one compiled program of the jitted functions)
    cases = [rng.normal(size=(501, d)), rng.normal(size=(500, d)),
             np.round(rng.normal(size=(500, d)), 0),                  # many ties
             np.concatenate([np.zeros((300, d)), rng.normal(size=(200, d))])]  # MAD = 0
    cases[0][:3] += 1e4                                               # gross outliers
    for x in cases:
        for w in (None, rng.integers(1, 4, size=len(x)).astype(float)):
            wj = None if w is None else jnp.asarray(w)
            assert em.host_reg_covar(x, w) == pytest.approx(
                float(jitted(em.default_reg_covar)(jnp.asarray(x), weights=wj)), rel=1e-12)
            gross = em._gross_outliers_np(x, w)
            np.testing.assert_array_equal(gross, np.asarray(jitted(em.gross_outliers)(
                jnp.asarray(x), wj)))
            host = em._default_background_np(x, gross, w)
            ref = jitted(em.default_background)(jnp.asarray(x), wj)
            for a, b in zip(host, ref, strict=True):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14)


def _increase_at_stop(fit):
    trace = np.asarray(fit.objective_trace)
    trace = trace[np.isfinite(trace)]
    return np.diff(trace)


def test_stopping_threshold_grows_with_the_rows():
    """[N-57]: the default stops at the first increase below max(exp(-6), 1e-6 N); row_tol=0
    is the thesis's absolute rule (which runs on past it), and small data keep that rule."""
    rng = np.random.default_rng(8)
    n = 20_000
    x = np.where(rng.random(n) < 0.7, rng.normal(0, 3, n), rng.normal(5, 6, n))
    fit = fit_mixture(x, 2, seed=0, outliers=None, max_iter=500)
    thesis = fit_mixture(x, 2, seed=0, outliers=None, max_iter=500, row_tol=0.0)
    tol = max(em.THESIS_TOL, 1e-6 * n)
    inc = _increase_at_stop(fit)
    assert fit.converged and inc[-1] < tol and np.all(inc[:-1] >= tol)
    assert thesis.num_iterations > fit.num_iterations
    inc0 = _increase_at_stop(thesis)
    assert thesis.converged and inc0[-1] < em.THESIS_TOL and np.all(inc0[:-1] >= em.THESIS_TOL)
    assert thesis.log_likelihood >= fit.log_likelihood
    assert thesis.log_likelihood - fit.log_likelihood < 1e-6 * n * 100   # 100 * the threshold
    explicit = fit_mixture(x, 2, seed=0, outliers=None, max_iter=500, tol=em.THESIS_TOL)
    assert explicit.log_likelihood == thesis.log_likelihood               # a tol alone rules
    small = x[:2000]                                                    # below 2,479 rows
    a = fit_mixture(small, 2, seed=0, outliers=None)
    b = fit_mixture(small, 2, seed=0, outliers=None, row_tol=0.0)
    assert a.num_iterations == b.num_iterations and a.log_likelihood == b.log_likelihood


def test_large_fit_starts_from_a_subsample_and_keeps_rare_outliers():
    """[N-58]: from 65,536 rows the restarts run on 32,768 rows and the best continues on all;
    EM's ascent from the subsample's start, a likelihood within the stopping threshold of
    scikit-learn's converged one (the same per-row rule), and a few gross outliers (absent from
    the subsample's fit) still go to the background."""
    rng = np.random.default_rng(9)
    n = em.LARGE_ROWS + 4000
    x = np.where(rng.random(n) < 0.6, rng.normal(0, 3, n), rng.normal(20, 8, n))
    x[rng.choice(n, 6, replace=False)] = 3e5                         # a counter wrap, 6 rows
    fit = fit_mixture(x, 2, seed=0)
    sub = fit.info["subsample"]
    assert sub["rows"] == em.SUBSAMPLE_ROWS and len(sub["restart_log_likelihoods"]) == 4
    assert len(fit.info["restart_log_likelihoods"]) == 1
    assert fit.background.weight == pytest.approx(6 / n, rel=0.05)
    assert fit_mixture(x, 2, seed=0).log_likelihood == fit.log_likelihood   # deterministic
    inliers = x[x < 1e5]
    gm = GaussianMixture(2, tol=1e-6, max_iter=1000, random_state=0).fit(inliers[:, None])
    plain = fit_mixture(inliers, 2, seed=0, outliers=None)
    assert "subsample" in plain.info
    # both stop at an increase below 1e-6 per row: equal within that threshold
    assert plain.log_likelihood >= gm.score(inliers[:, None]) * len(inliers) - 1e-6 * len(inliers)
    trace = _increase_at_stop(plain)
    assert np.all(trace >= -1e-7 * len(inliers))                     # EM never goes down
    full = fit_mixture(inliers, 2, seed=0, outliers=None, start_rows=0)
    assert "subsample" not in full.info and len(full.info["restart_log_likelihoods"]) == 4
    np.testing.assert_allclose(np.sort(plain.means[:, 0]), np.sort(full.means[:, 0]), atol=0.05)
    with pytest.raises(ValueError, match="start_rows"):
        fit_mixture(inliers, 2, start_rows=-1)
    with pytest.raises(ValueError, match="pad_rows must be >= the"):  # [N-79]
        em.fit_mixture_em(inliers[:, None], 2, pad_rows=len(inliers) - 1)


@pytest.mark.parametrize("background", [False, True])
def test_screened_restarts_continue_the_leader_exactly(data1d, background):
    """[N-59]: with screening the result is the uninterrupted run of the start that leads after
    s iterations (same parameters, objective, iterations and trace), and without it every start
    runs to the end."""
    x = jnp.asarray(data1d)[:, None]
    bg = jitted(em.default_background)(x) if background else None
    inits = em.init_batch_jit(jax.random.PRNGKey(3), x, 3, 6, "mixed")
    tol = em.THESIS_TOL
    # every start run alone to the end, and each such run's settled result
    full, settled = jitted(_uninterrupted_runs)(x, inits, bg)
    # the first iteration and the default [N-59]; with the background the default alone: the
    # screening (which start leads at s) is the same code with and without it, and each s
    # compiles its own program
    for s in ((10,) if background else (1, 10)):
        best, runs = RESTARTS(x, inits, max_iter=60, tol=tol, background=bg, screen_iter=s)
        at_s = np.asarray(full.objective_trace)[:, s]
        done = np.asarray(full.num_iterations) < s
        at_s = np.where(done, np.asarray(full.objective), at_s)
        lead = int(np.argmax(at_s))
        ref = jax.tree.map(lambda a, lead=lead: np.asarray(a)[lead], settled)
        assert int(best.num_iterations) == int(ref.num_iterations)
        np.testing.assert_allclose(np.asarray(best.objective_trace),
                                   np.asarray(ref.objective_trace), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(best.params.means), np.asarray(ref.params.means),
                                   rtol=1e-12, atol=1e-12)
        assert float(best.objective) == pytest.approx(float(ref.objective), rel=1e-12)
        assert float(runs.objective[lead]) == pytest.approx(float(ref.objective), rel=1e-12)
    plain, _ = RESTARTS(x, inits, max_iter=60, tol=tol, background=bg, screen_iter=0)
    assert float(plain.objective) == pytest.approx(float(np.max(settled.objective)), rel=1e-12)


RESTARTS = jax.jit(em.run_restarts, static_argnames=("max_iter", "screen_iter"))


def _uninterrupted_runs(x, inits, bg):
    """Each start of ``inits`` run alone (no screening) and then finished as the fitters finish
    it (the background settled and EM continued, [N-75]), as two batches."""
    full = jax.vmap(lambda p: em.run_em(x, p, max_iter=60, tol=em.THESIS_TOL, background=bg))(
        inits)
    return full, jax.vmap(lambda r: em.refit_settled(r, x, max_iter=60, tol=em.THESIS_TOL))(full)
