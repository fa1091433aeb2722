"""Snapshot estimators (thesis Sec. 3.1): exact recovery, CRLB efficiency, geometry status,
robustness."""

from functools import cache, partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.analysis.bounds import crlb
from toapos.inference import snapshot as st
from toapos.models import measurements as mm
from toapos.models.noise import (
    GaussianNoise,
    MixtureNoise,
    los_nlos_params,
    mixture_log_prob_1d,
    mixture_params,
)
from toapos.models.position import negative_log_likelihood

# the data and the bounds computed once per shape (eager, each of their primitives would
# compile on its own)
PREDICT = jax.jit(mm.predict)
CRLB = jax.jit(crlb)

STATIONS = np.array([[0.0, 0.0], [1000.0, 0.0], [500.0, 900.0], [-200.0, 700.0], [900.0, 800.0]])
TRUTH = jnp.array([320.0, 270.0])
START = jnp.array([650.0, 620.0])


def _gpad(cov, pad_to=6):
    """Gaussian noise with the covariance padded by identity rows."""
    m = cov.shape[0]
    full = np.eye(pad_to)
    full[:m, :m] = np.asarray(cov)
    return GaussianNoise(jnp.asarray(full))


def _spec(kind, n=5, pad_to=None):
    """A stack of one kind (or the mixed one), optionally padded with masked rows to ``pad_to``."""
    if kind == "tdoa":
        spec = mm.make_spec(["tdoa"] * (n - 1), STATIONS[1:n], np.repeat(STATIONS[:1], n - 1, 0),
                            station_id=range(1, n), ref_id=[0] * (n - 1))
    elif kind == "mixed":
        spec = mm.make_spec(["tof", "tdoa", "tdoa", "aoa", "toa", "rss"],
                            STATIONS[[0, 1, 2, 3, 4, 1]], np.repeat(STATIONS[:1], 6, 0),
                            p0=-30.0, eta=3.0)
    else:
        spec = mm.make_spec([kind] * n, STATIONS[:n], p0=-30.0, eta=3.0)
    return spec if pad_to is None else _pad(spec, pad_to)


def _pad(spec, pad_to=6):
    """Append masked rows so the stack has ``pad_to`` rows."""
    m = spec.kind.shape[0]
    if m == pad_to:
        return spec
    extra = pad_to - m
    spec = mm.MeasurementSpec(*(np.asarray(a) for a in spec))  # padded in NumPy, not eagerly
    padded = mm.MeasurementSpec(*[
        np.concatenate([a, np.zeros((extra,) + a.shape[1:], a.dtype)]) for a in spec
    ])._replace(eta=np.concatenate([spec.eta, np.ones(extra)]),
                d0=np.concatenate([spec.d0, np.ones(extra)]))
    return mm.MeasurementSpec(*(jnp.asarray(a) for a in padded))


M = 6  # every stack in this file is padded to 6 rows so compiled functions are reused
STOP = st.StopRule(step_tol=1e-6, max_iter=50)
SD_STOP = st.StopRule(step_tol=1e-6, max_iter=3000)


N_MC = 200  # every batched call uses this batch size, so each batched function compiles once


def _single(method):
    stop = SD_STOP if method == "sd" else STOP
    return jax.jit(partial(st.solve, method=method, stop=stop))


SOLVE = {m: _single(m) for m in ("sd", "gn", "dgn", "ml")}
VSOLVE = {m: jax.jit(jax.vmap(partial(st.solve, method=m, stop=STOP))) for m in ("gn", "ml")}


@jax.jit
def ML1(y, spec, noise, theta0):
    """Grid-started multi-start ML for one epoch."""
    return st.maximum_likelihood(y, spec, noise, st.grid_starts(y, spec, noise, theta0))




def _stack(trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def _bcast(tree, n):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), tree)


KINDS = ["toa", "tof", "tdoa", "aoa", "rss", "mixed"]


def _sigma(kind):
    return {"aoa": 0.01, "rss": 2.0}.get(kind, 5.0)


def _row_mixtures(m, p):
    """One mixture per row, float64 strong-typed so every call hits the same compilation."""
    return MixtureNoise(jax.tree.map(
        lambda a: jnp.array(jnp.broadcast_to(a, (m,) + a.shape), dtype=jnp.float64), p))


@pytest.mark.parametrize("method", ["sd", "gn", "dgn", "ml", "ml-mixture"])
def test_exact_recovery_iterative(method):
    """Noise-free data of every kind (and the mixed stack) are recovered exactly."""
    for kind in KINDS:
        spec = _spec(kind, pad_to=M)
        y = PREDICT(TRUTH, spec)
        sig = jnp.asarray([_sigma(mm.KIND_NAMES[int(k)]) for k in spec.kind])
        if method == "ml-mixture":
            # symmetric scale mixture: its mode is at 0, so noise-free data are recovered exactly
            prm = _row_mixtures(M, mixture_params([0.8, 0.2], [[0.0], [0.0]],
                                                  [[[1.0]], [[25.0]]])).params
            cov = prm.covariances * sig[:, None, None, None] ** 2
            res = ML1(y, spec, MixtureNoise(prm._replace(covariances=cov)), START)
        else:
            noise = GaussianNoise(mm.diagonal_covariance(spec, sig))
            res = SOLVE[method](y, spec, noise, START)
        assert bool(res.converged), (kind, st.STATUS_NAMES[int(res.status)])
        np.testing.assert_allclose(res.theta, TRUTH, atol=1e-3 if method == "sd" else 1e-6,
                                   err_msg=kind)


@pytest.mark.parametrize("weights", ["thesis", "identity", "propagated"])
def test_exact_recovery_wls(weights):
    y = PREDICT(TRUTH, _spec("toa"))
    r = jax.jit(partial(st.wls_toa, weights=weights))(y, STATIONS, 5.0)
    np.testing.assert_allclose(r.theta, TRUTH, atol=1e-8)
    yd = PREDICT(TRUTH, _spec("tdoa"))
    rd = jax.jit(partial(st.wls_tdoa, weights=weights))(
        yd, STATIONS[1:], STATIONS[0], mm.tdoa_covariance(jnp.full(4, 5.0), 5.0))
    np.testing.assert_allclose(rd.theta, TRUTH, atol=1e-8)
    ya = PREDICT(TRUTH, _spec("aoa"))
    ra = jax.jit(partial(st.wls_aoa, weights=weights))(ya, STATIONS, 0.01)
    np.testing.assert_allclose(ra.theta, TRUTH, atol=1e-8)
    assert bool(r.converged) and bool(rd.converged) and bool(ra.converged)


def test_wls_sandwich_covariance_matches_monte_carlo(rng):
    """The first-order WLS covariance matches the Monte Carlo covariance at high SNR."""
    n = 4000
    sigma = 0.5
    y0 = np.asarray(PREDICT(TRUTH, _spec("toa")))
    ys = y0 + sigma * rng.standard_normal((n, 5))
    for w in ("thesis", "propagated"):
        res = jax.jit(jax.vmap(lambda y, w=w: st.wls_toa(y, STATIONS, sigma, weights=w)))(
            jnp.asarray(ys))
        s = np.cov(np.asarray(res.theta).T)
        c = np.asarray(res.cov[0])
        se = np.sqrt(2 * np.trace(c @ c) / (n - 1))
        assert abs(np.trace(s) - np.trace(c)) < 3 * se


def _mc_trace_check(thetas, truth, bound):
    """|tr S - tr C| within 3 standard errors, Var(tr S) = 2 tr(C^2) / (n - 1) (Wishart)."""
    err = np.asarray(thetas) - np.asarray(truth)
    n = err.shape[0]
    s = err.T @ err / n  # truth known: mean-square error matrix
    se = np.sqrt(2 * np.trace(bound @ bound) / n)
    assert abs(np.trace(s) - np.trace(bound)) < 3 * se, (np.trace(s), np.trace(bound), se)


def test_gn_and_ml_reach_crlb_at_high_snr(key):
    """GN (independent TOA) and ML (correlated TDOA, Gaussian) attain the CRLB at high SNR.

    At sigma = 0.5 m against ~500 m ranges the model is linear over the error cloud, so the
    estimator covariance equals J^-1; the tolerance is 3 standard errors of the trace of a
    Wishart estimate, sqrt(2 tr(C^2) / n).
    """
    n = N_MC
    k1, k2 = jax.random.split(key)
    spec = _spec("toa", pad_to=M)
    cov = mm.diagonal_covariance(spec, jnp.full(M, 0.5))
    y = PREDICT(TRUTH, spec) + 0.5 * jax.random.normal(k1, (n, M)) * spec.mask
    start = jnp.broadcast_to(START, (n, 2))
    res = VSOLVE["gn"](y, _bcast(spec, n), _bcast(GaussianNoise(cov), n), start)
    assert bool(jnp.all(res.converged))
    _mc_trace_check(res.theta, TRUTH, np.asarray(CRLB(TRUTH, spec, GaussianNoise(cov))))

    spec_d = _spec("tdoa", pad_to=M)
    r = jnp.eye(M).at[:4, :4].set(mm.tdoa_covariance(jnp.full(4, 0.5), 0.5))
    yd = PREDICT(TRUTH, spec_d) + jax.random.multivariate_normal(k2, jnp.zeros(M), r, (n,))
    res_d = VSOLVE["ml"](yd, _bcast(spec_d, n), _bcast(GaussianNoise(r), n), start)
    assert bool(jnp.all(res_d.converged))
    bound = np.asarray(CRLB(TRUTH, spec_d, GaussianNoise(r)))
    _mc_trace_check(res_d.theta, TRUTH, bound)
    # the reported covariance is the CRLB at the estimate
    np.testing.assert_allclose(res_d.cov[0], bound, rtol=0.01)


@pytest.mark.slow
def test_ml_mixture_near_crlb_many_stations(key):
    """ML under a scale mixture with 32 stations: MSE trace within [CRLB - 3 SE, 1.1 CRLB].

    ML is only asymptotically efficient (measured: 1.07 x CRLB with 16 rows, 0.99 with 64);
    it is multi-started around the Gaussian (GN) estimate as in ``toapos.locate``.
    """
    n, m = 1000, 32
    ang = np.linspace(0, 2 * np.pi, m, endpoint=False)
    stations = 800 * np.stack([np.cos(ang), np.sin(ang)], 1)
    spec = mm.make_spec(["toa"] * m, stations)
    p = mixture_params([0.8, 0.2], [[0.0], [0.0]], [[[1.0]], [[100.0]]])
    noise = _row_mixtures(m, p)
    k1, k2 = jax.random.split(key)
    lab = jax.random.bernoulli(k1, 0.2, (n, m))
    e = jnp.where(lab, 10.0, 1.0) * jax.random.normal(k2, (n, m))
    truth = jnp.array([100.0, -50.0])
    y = PREDICT(truth, spec) + e
    gauss = GaussianNoise(20.8 * jnp.eye(m))  # the mixture's variance
    gn = jax.vmap(lambda yy: st.gauss_newton(yy, spec, gauss, jnp.zeros(2)))(y)
    res = jax.jit(jax.vmap(lambda yy, t0: st.maximum_likelihood(
        yy, spec, noise, st.spread_starts(t0, spec, 2))))(y, gn.theta)
    bound = np.asarray(crlb(truth, spec, noise))
    err = np.asarray(res.theta) - np.asarray(truth)
    tr = np.trace(err.T @ err / n)
    se = np.sqrt(2 * np.trace(bound @ bound) / n)
    assert np.trace(bound) - 3 * se < tr < 1.1 * np.trace(bound), (tr, np.trace(bound))


def test_geometry_status_rules():
    gn = SOLVE["gn"]
    g = _gpad(jnp.eye(3))
    line = _pad(mm.make_spec(["toa"] * 3, [[0.0, 0.0], [500.0, 0.0], [1000.0, 0.0]]))
    r = gn(PREDICT(TRUTH, line), line, g, START)
    assert int(r.status) == st.COLLINEAR and not bool(r.converged)
    two = _pad(mm.make_spec(["toa", "toa", "tof"], STATIONS[[0, 1, 1]]))
    assert int(gn(PREDICT(TRUTH, two), two, g, START).status) == st.COLLINEAR
    one = _pad(mm.make_spec(["toa", "toa", "toa"], STATIONS[:3], mask=[True, False, False]))
    assert int(gn(PREDICT(TRUTH, one), one, g, START).status) == st.TOO_FEW
    # AOA + TOA from one station determines the position
    polar = _pad(mm.make_spec(["aoa", "toa"], STATIONS[[0, 0]]))
    gp = _gpad(jnp.diag(jnp.array([0.01, 5.0]) ** 2))
    rp = gn(PREDICT(TRUTH, polar), polar, gp, START)
    assert bool(rp.converged)
    np.testing.assert_allclose(rp.theta, TRUTH, atol=1e-6)
    # parallel bearings (device on the line of both stations): singular information
    par = mm.make_spec(["aoa", "aoa"], [[0.0, 0.0], [100.0, 0.0]])
    ra = jax.jit(st.wls_aoa)(PREDICT(jnp.array([300.0, 0.0]), par), par.station, 0.01)
    assert int(ra.status) == st.SINGULAR
    # non-finite data: diverged, estimate stays finite
    y = PREDICT(TRUTH, _spec("toa", pad_to=M)).at[2].set(jnp.nan)
    rn = gn(y, _spec("toa", pad_to=M), _gpad(jnp.eye(5)), START)
    assert int(rn.status) == st.DIVERGED and bool(jnp.all(jnp.isfinite(rn.theta)))
    # WLS minimum counts
    assert int(jax.jit(st.wls_toa)(np.full(2, 500.0), STATIONS[:2], 5.0).status) == st.TOO_FEW
    rd = jax.jit(st.wls_tdoa)(np.ones(2), STATIONS[1:3], STATIONS[0], np.eye(2))
    assert int(rd.status) == st.TOO_FEW


def test_damped_gn_fallback_step_and_max_iter():
    spec = _spec("toa", pad_to=M)
    y = PREDICT(TRUTH, spec)
    g = _gpad(jnp.eye(5) * 25.0)
    r = jax.jit(partial(st.damped_gauss_newton, stop=st.StopRule(max_iter=1)))(y, spec, g, START)
    assert int(r.status) == st.MAX_ITER and int(r.iterations) == 1
    r2 = jax.jit(partial(st.damped_gauss_newton, fallback_step=None))(y, spec, g, START)
    assert bool(r2.converged)
    np.testing.assert_allclose(r2.theta, TRUTH, atol=1e-6)


def test_robust_ml_beats_gaussian_nls_under_nlos(key):
    """20 % NLOS (positive bias ~ exp(mean 150 m)) on 6 TOAs: ML with the mixture, RMSE < 0.6 x NLS.

    (Measured: ratio ~0.4; median error 4 m against 27 m.)
    """
    n = N_MC
    stations = np.r_[STATIONS, [[300.0, -500.0]]]
    spec = mm.make_spec(["toa"] * M, stations)
    k1, k2, k3 = jax.random.split(key, 3)
    nlos = jax.random.bernoulli(k1, 0.2, (n, M))
    e = 5.0 * jax.random.normal(k2, (n, M)) + nlos * 150.0 * jax.random.exponential(k3, (n, M))
    y = PREDICT(TRUTH, spec) + e
    start = jnp.broadcast_to(START, (n, 2))
    nls = VSOLVE["gn"](y, _bcast(spec, n), _bcast(GaussianNoise(jnp.eye(M) * 25.0), n), start)
    noise = _row_mixtures(M, los_nlos_params(5.0, 0.2, 150.0, 150.0))
    ml = _stack([ML1(y[i], spec, noise, nls.theta[i]) for i in range(n)])
    rmse = lambda t: float(jnp.sqrt(jnp.mean(jnp.sum((t - TRUTH) ** 2, 1))))  # noqa: E731
    assert rmse(ml.theta) < 0.6 * rmse(nls.theta), (rmse(ml.theta), rmse(nls.theta))
    assert float(jnp.mean(ml.converged)) > 0.95


def test_jit_eager_vmap_loop_and_no_retrace(rng):
    spec = _spec("toa", pad_to=M)
    g = GaussianNoise(jnp.eye(M) * 25.0)
    ys = jnp.asarray(np.asarray(PREDICT(TRUTH, spec)) + 5 * rng.standard_normal((3, M)))
    traces = []

    def f(y):
        traces.append(1)
        return st.gauss_newton(y, spec, g, START, stop=STOP)

    fj = jax.jit(jax.vmap(f))
    batched = fj(ys)
    fj(ys + 1.0)
    assert len(traces) == 1
    eager = st.gauss_newton(ys[0], spec, g, START, stop=STOP)
    np.testing.assert_allclose(batched.theta[0], eager.theta, rtol=1e-10)
    for i in range(3):
        single = SOLVE["gn"](ys[i], spec, g, START)
        np.testing.assert_allclose(batched.theta[i], single.theta, rtol=1e-10)
        np.testing.assert_allclose(batched.cov[i], single.cov, rtol=1e-8)
        assert int(batched.iterations[i]) == int(single.iterations)


def test_row_log_prob_equals_mixture_log_prob():
    from toapos.models.noise import mixture_log_prob

    p = los_nlos_params(5.0, 0.2, 100.0, 50.0)
    e = jnp.array([-7.0, 0.0, 3.0, 120.0])
    got = mixture_log_prob_1d(jax.tree.map(lambda a: jnp.broadcast_to(a, (4,) + a.shape), p), e)
    np.testing.assert_allclose(got, mixture_log_prob(p, e[:, None]), rtol=1e-12)


def test_ml_mixture_covariance_is_observed_information():
    spec = _spec("toa", pad_to=M)
    noise = _row_mixtures(M, los_nlos_params(5.0, 0.2, 100.0, 50.0))
    y = PREDICT(TRUTH, spec) + jnp.array([1.0, -2.0, 90.0, 0.5, 3.0, 0.0])
    r = ML1(y, spec, noise, START)
    hess = jax.jit(jax.hessian(negative_log_likelihood))(r.theta, y, spec, noise)
    assert int(r.cov_source) == 1
    np.testing.assert_allclose(r.cov @ hess, np.eye(2), atol=1e-8)
    np.testing.assert_allclose(jax.jit(jax.grad(negative_log_likelihood))(
        r.theta, y, spec, noise), 0.0, atol=1e-4)


def test_bad_arguments():
    spec = _spec("toa")
    noise = _row_mixtures(5, los_nlos_params(5.0, 0.2, 100.0, 50.0))
    with pytest.raises(ValueError, match="GaussianNoise"):
        st.solve(jnp.zeros(5), spec, noise, START, method="gn")
    with pytest.raises(ValueError, match="method"):
        st.solve(jnp.zeros(5), spec, noise, START, method="newton")
    with pytest.raises(ValueError, match="weights"):
        st.wls_toa(jnp.ones(5), STATIONS, 1.0, weights="inverse")


def test_runaway_estimate_is_reported_as_diverged():
    """A start far outside the network on a flat TDOA cost is a failure, not a fix."""
    from toapos.inference import snapshot as st
    from toapos.models import measurements as mm

    stations = jnp.asarray([[0.0, 0.0], [500.0, 0.0], [0.0, 500.0]])
    spec = mm.make_spec(["tdoa", "tdoa"], stations[1:], ref_station=stations[:1].repeat(2, 0))
    truth = jnp.asarray([100.0, 120.0])
    y = PREDICT(truth, spec)
    noise = GaussianNoise(jnp.eye(2) * 25.0)
    near = jax.jit(st.damped_gauss_newton)(y, spec, noise, jnp.asarray([50.0, 50.0]))
    assert bool(near.converged) and float(jnp.linalg.norm(near.theta - truth)) < 1e-3
    far = jax.jit(partial(st.solve, method="dgn", max_range_factor=10.0))(
        y, spec, noise, jnp.asarray([2.0e6, 1.5e6]))
    assert int(far.status) == st.DIVERGED and not bool(far.converged)


def test_mixture_derivatives_equal_autodiff(key):
    """Closed-form J, grad J, nabla^2 J of the mixture likelihood = jax.grad / jax.hessian."""
    from toapos.models.noise import UniformBackground

    spec = _spec("mixed", pad_to=M)
    sig = jnp.asarray([_sigma(mm.KIND_NAMES[int(k)]) for k in spec.kind])
    prm = _row_mixtures(M, los_nlos_params(1.0, 0.2, 30.0, 20.0)).params
    prm = prm._replace(means=prm.means * sig[:, None, None],
                       covariances=prm.covariances * sig[:, None, None, None] ** 2)
    y = PREDICT(TRUTH, spec) + sig * jax.random.normal(key, (M,))
    theta = TRUTH + jnp.array([7.0, -4.0])
    bg = UniformBackground(jnp.full(M, 0.02), jnp.full(M, -1e3), jnp.full(M, 1e3))
    for noise in (MixtureNoise(prm), MixtureNoise(prm, bg)):
        j, g, h = jax.jit(st.mixture_derivatives)(theta, y, spec, noise)
        np.testing.assert_allclose(j, jax.jit(negative_log_likelihood)(theta, y, spec, noise),
                                   rtol=1e-12)
        np.testing.assert_allclose(g, jax.jit(jax.grad(negative_log_likelihood))(
            theta, y, spec, noise), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(h, jax.jit(jax.hessian(negative_log_likelihood))(
            theta, y, spec, noise), rtol=1e-9, atol=1e-12)


# a third case, (16, None), took the code path of (1, None) with another straggler batch size
@pytest.mark.parametrize("tail,pool", [(1, None), (4, 24)])
def test_solve_batch_equals_vmapped_solve(key, tail, pool):
    """Per-problem convergence changes the schedule, not the iterates: every field of every
    problem equals ``vmap(solve)`` (mixture ML from far starts, so the backtracking line search,
    the work queue of ``pool`` slots and the stragglers' batch are all exercised)."""
    n = N_MC
    spec = _spec("toa", pad_to=M)
    k1, k2, k3 = jax.random.split(key, 3)
    nlos = jax.random.bernoulli(k1, 0.2, (n, M))
    e = 5.0 * jax.random.normal(k2, (n, M)) + nlos * 100.0 * jax.random.exponential(k3, (n, M))
    y = (PREDICT(TRUTH, spec) + e) * spec.mask
    noise = _bcast(_row_mixtures(M, los_nlos_params(5.0, 0.2, 100.0, 100.0)), n)
    starts = TRUTH + jax.random.uniform(k1, (n, 2), minval=-600.0, maxval=600.0)
    specs = _bcast(spec, n)
    want = VSOLVE["ml"](y, specs, noise, starts)
    got = jax.jit(partial(st.solve_batch, method="ml", stop=STOP, tail=tail, pool=pool))(
        y, specs, noise, starts)
    assert int(jnp.max(want.iterations)) > 3 * int(jnp.median(want.iterations))  # a real tail
    _assert_same_solves(got, want)


def _assert_same_solves(got, want, rows=slice(None)):
    """Every field equal; theta to 10x the step tolerance (the two compiled forms round the
    Newton steps differently, and the last accepted step is below ``STOP.step_tol``), and the
    covariance of flat likelihoods (1e3 m^2) amplifies those differences."""
    for name, a, b in zip(st.StaticResult._fields, got, want, strict=True):
        tol = {"theta": (1e-9, 10 * STOP.step_tol), "cov": (1e-4, 1e-6)}.get(name, (1e-9, 1e-9))
        np.testing.assert_allclose(np.asarray(a)[rows], np.asarray(b)[rows], err_msg=name,
                                   rtol=tol[0], atol=tol[1])


@pytest.mark.parametrize("method", ["gn", "dgn"])
def test_solve_batch_gaussian_methods_and_inactive_problems(key, method):
    """Gauss-Newton and damped GN (the fallback step taken where no trial step decreases J)
    through the work queue equal ``vmap(solve)``; an inactive problem costs nothing and returns
    its start, and the geometry rules still apply (a collinear problem starts done)."""
    n = N_MC
    spec = _spec("tdoa", pad_to=M)
    noise = _bcast(_gpad(25.0 * mm.tdoa_covariance(jnp.ones(4), 1.0)), n)
    y = (PREDICT(TRUTH, spec) + 5.0 * jax.random.normal(key, (n, M))) * spec.mask
    starts = TRUTH + jax.random.uniform(key, (n, 2), minval=-3000.0, maxval=3000.0)
    specs = _bcast(spec, n)
    specs = specs._replace(station=specs.station.at[0, :, 1].set(0.0),
                           ref_station=specs.ref_station.at[0, :, 1].set(0.0))  # collinear
    solve = jax.jit(jax.vmap(partial(st.solve, method=method, stop=STOP)))
    want = solve(y, specs, noise, starts)
    active = jnp.arange(n) % 7 != 3
    got = jax.jit(partial(st.solve_batch, method=method, stop=STOP, tail=4, pool=32))(
        y, specs, noise, starts, active=active)
    assert int(got.status[0]) == st.COLLINEAR
    a = np.asarray(active)
    np.testing.assert_array_equal(np.asarray(got.status)[a], np.asarray(want.status)[a])
    # runaway TDOA solves (status diverged, ~1e19 m) are chaotic: compare the others in full
    _assert_same_solves(got, want, a & np.asarray(want.status != st.DIVERGED))
    np.testing.assert_array_equal(np.asarray(got.theta)[~a], np.asarray(starts)[~a])
    np.testing.assert_array_equal(np.asarray(got.iterations)[~a], 0)


_VML = jax.jit(jax.vmap(partial(st.maximum_likelihood, stop=STOP)))


@cache
def _multistart_case():
    """40 mixture-ML problems of 3 starts each (20 % NLOS links) and ``vmap(maximum_likelihood)``
    over all three starts: shared by the two multi-start tests (one compile, one run)."""
    n, s = 40, 3
    spec = _spec("toa", pad_to=M)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(20261213), 3)  # the `key` fixture's seed
    nlos = jax.random.bernoulli(k1, 0.2, (n, M))
    e = 5.0 * jax.random.normal(k2, (n, M)) + nlos * 100.0 * jax.random.exponential(k3, (n, M))
    y = (PREDICT(TRUTH, spec) + e) * spec.mask
    noise = _bcast(_row_mixtures(M, los_nlos_params(5.0, 0.2, 100.0, 100.0)), n)
    starts = TRUTH + jax.random.uniform(k1, (n, s, 2), minval=-400.0, maxval=400.0)
    specs = _bcast(spec, n)
    return (y, specs, noise, starts), _VML(y, specs, noise, starts)


def test_maximum_likelihood_batch_equals_vmapped_multistart():
    """Per-start convergence and the best-start rule = ``vmap(maximum_likelihood)``."""
    (y, specs, noise, starts), want = _multistart_case()
    got = jax.jit(partial(st.maximum_likelihood_batch, stop=STOP, tail=8))(
        y, specs, noise, starts)
    np.testing.assert_allclose(got.theta, want.theta, atol=1e-8)
    np.testing.assert_allclose(got.cost, want.cost, rtol=1e-10)
    np.testing.assert_array_equal(got.status, want.status)


def test_looks_gaussian_and_subset_starts(key):
    """LOS residuals pass the core-component chi^2 test about 99 % of the time (binomial bound);
    one gross NLOS row fails it, and a LOS-hypothesis start (that row left out) is the
    least-squares fit of the others -- exact for noise-free LOS rows [N-39]."""
    n = N_MC
    spec = _spec("toa", pad_to=M)
    noise = _row_mixtures(M, los_nlos_params(5.0, 0.2, 100.0, 100.0))
    y = PREDICT(TRUTH, spec) + 5.0 * jax.random.normal(key, (n, M))
    looks_gaussian = jax.jit(st.looks_gaussian)
    ok = jax.jit(jax.vmap(lambda yy: st.looks_gaussian(yy * spec.mask, spec, noise, TRUTH)))(y)
    # n - 2 = 3 dof at the truth has 5 dof; the 99 % point of chi^2_3 is then passed less often
    # than 99 %, but by far most of the time (P(chi^2_5 <= 11.34) = 0.955)
    assert 0.90 <= float(jnp.mean(ok)) <= 1.0
    clean = PREDICT(TRUTH, spec) * spec.mask
    bad = clean.at[2].add(300.0)
    assert bool(looks_gaussian(clean, spec, noise, TRUTH))
    assert not bool(looks_gaussian(bad, spec, noise, TRUTH))
    origin = TRUTH + jnp.array([30.0, -20.0])
    for keep in (6, None):  # the best first steps continued, or every fit (the brute force)
        starts = jax.jit(partial(st.subset_starts, num_keep=keep))(bad, spec, noise, origin)
        assert float(jnp.min(jnp.linalg.norm(starts - TRUTH, axis=1))) < 1e-3
        # the second start is another basin, not a repeat of the first (or the origin)
        gap = float(jnp.linalg.norm(starts[0] - starts[1]))
        assert gap >= 1.0 or bool(jnp.all(starts[1] == origin))


def test_distinct_starts():
    """A start within min_separation of an earlier one is a repeat; the first never is."""
    starts = jnp.array([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0], [3.0, 0.9], [0.0, 0.0]])
    np.testing.assert_array_equal(st.distinct_starts(starts),
                                  [True, False, True, False, False])
    np.testing.assert_array_equal(st.distinct_starts(starts, 0.1), [True, True, True, True, False])


def test_maximum_likelihood_batch_skips_inactive_starts():
    """Starts marked inactive are neither solved nor candidates: the result equals the
    multi-start over the active starts alone (brute force: ``vmap(maximum_likelihood)``)."""
    (y, specs, noise, starts), all_three = _multistart_case()
    n = len(y)
    active = jnp.ones(starts.shape[:2], bool).at[:, 1].set(jnp.arange(n) % 2 == 0)
    # the inactive starts placed at the multi-start's optimum: were an unsolved start a
    # candidate (its cost at the start), it would win where start 1 won (problem 1)
    placed = starts.at[1::2, 1].set(all_three.theta[1::2])
    got = jax.jit(partial(st.maximum_likelihood_batch, stop=STOP, tail=8, pool=32))(
        y, specs, noise, placed, active=active)
    # the multi-start over starts 0 and 2 alone, as starts (0, 2, 2): a repeated start ties
    # with itself and the first of equal costs is kept, so the best is that of (0, 2), and the
    # three-start program of _multistart_case serves (a two-start one compiled on its own)
    odd = _VML(y, specs, noise, starts[:, [0, 2, 2]])
    want = jax.tree.map(lambda a, b: jnp.where(
        (jnp.arange(n) % 2 == 0).reshape((n,) + (1,) * (a.ndim - 1)), a, b), all_three, odd)
    np.testing.assert_allclose(got.theta, want.theta, atol=10 * STOP.step_tol)
    np.testing.assert_allclose(got.cost, want.cost, rtol=1e-9)
    np.testing.assert_array_equal(got.status, want.status)
