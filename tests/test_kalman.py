"""Kalman family against oracles: dense joint Gaussian, filterpy, EKF = KF, UT exactness."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.inference.kalman import (
    condition_on,
    extended_kalman_filter,
    kalman_filter,
    unscented_transform,
)
from toapos.models.dynamics import constant_position, constant_velocity, position_selector

sys.path.insert(0, str(Path(__file__).parent))
from reference.dense_kalman import dense_filter  # noqa: E402

T = 12


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(5)
    dyn = constant_velocity(1.0, 0.7)
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.5, 0.5, 0.3, 0.0]])
    A = rng.normal(size=(3, 3))
    R = A @ A.T + 2.0 * np.eye(3)
    m1 = np.array([1.0, -2.0, 0.5, 0.3])
    P1 = np.diag([4.0, 9.0, 1.0, 1.0])
    ys = rng.normal(size=(T, 3)) * 3.0 + np.arange(T)[:, None]
    masks = rng.random((T, 3)) > 0.3
    masks[4] = False  # a fully masked step: prediction only
    return dyn, H, R, m1, P1, ys, masks


def test_kf_matches_dense_joint_gaussian(problem):
    dyn, H, R, m1, P1, ys, masks = problem
    res = kalman_filter(m1, P1, dyn, H, R, ys, masks)
    means, covs, ll = dense_filter(m1, P1, np.asarray(dyn.F), np.asarray(dyn.Q), H, R, ys, masks)
    np.testing.assert_allclose(res.filtered_means, means, atol=1e-8, rtol=1e-8)
    np.testing.assert_allclose(res.filtered_covs, covs, atol=1e-8, rtol=1e-8)
    np.testing.assert_allclose(res.log_likelihood, ll, atol=1e-8, rtol=1e-10)
    np.testing.assert_array_equal(res.accepted, masks)
    # fully masked step: filtered = predicted
    np.testing.assert_allclose(res.filtered_means[4], res.predicted_means[4], atol=1e-12)
    assert float(res.step_log_likelihoods[4]) == 0.0


def test_kf_matches_filterpy(problem):
    from filterpy.kalman import KalmanFilter

    dyn, H, R, m1, P1, ys, _ = problem
    kf = KalmanFilter(dim_x=4, dim_z=3)
    kf.x, kf.P = m1.copy(), P1.copy()
    kf.F, kf.Q, kf.H, kf.R = np.asarray(dyn.F), np.asarray(dyn.Q), H, R
    means, covs, lls = [], [], []
    for y in ys:
        kf.update(y)
        means.append(kf.x.copy())
        covs.append(kf.P.copy())
        lls.append(kf.log_likelihood)
        kf.predict()
    res = kalman_filter(m1, P1, dyn, H, R, ys)
    np.testing.assert_allclose(res.filtered_means, np.array(means), atol=1e-8)
    np.testing.assert_allclose(res.filtered_covs, np.array(covs), atol=1e-8)
    np.testing.assert_allclose(res.step_log_likelihoods, np.array(lls), atol=1e-8)


def _linear_h(x, spec):
    return spec @ x


def test_ekf_equals_kf_on_linear_model(problem):
    dyn, H, R, m1, P1, ys, masks = problem
    kf = kalman_filter(m1, P1, dyn, H, R, ys, masks)
    specs = jnp.broadcast_to(jnp.asarray(H), (T, *H.shape))
    ekf = extended_kalman_filter(m1, P1, dyn, _linear_h, R, ys, specs, masks)
    iekf = extended_kalman_filter(m1, P1, dyn, _linear_h, R, ys, specs, masks, num_iter=10)
    for res in (ekf, iekf):
        np.testing.assert_allclose(res.filtered_means, kf.filtered_means, atol=1e-9)
        np.testing.assert_allclose(res.filtered_covs, kf.filtered_covs, atol=1e-9)
        np.testing.assert_allclose(res.log_likelihood, kf.log_likelihood, atol=1e-9)
    # the IEKF stops after the second pass on a linear model (no change)
    assert int(np.max(iekf.num_iterations)) <= 2


def _range_h(x, spec):
    return jnp.linalg.norm(x[None, :2] - spec, axis=-1)


def test_iekf_update_reaches_map_on_one_range():
    # one step, CP prior, 3 ranges: the IEKF update is the Gauss-Newton MAP estimate
    stations = jnp.array([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0]])
    truth = jnp.array([40.0, 30.0])
    y = jax.jit(_range_h)(truth, stations)[None] + jnp.array([[1.0, -2.0, 0.5]])
    m0, P0 = jnp.array([55.0, 20.0]), 400.0 * jnp.eye(2)
    dyn = constant_position(1.0, 1.0)
    R = 4.0 * jnp.eye(3)
    res = extended_kalman_filter(m0, P0, dyn, _range_h, R, y, stations[None], num_iter=20)
    x = res.filtered_means[0]

    def grad_neg_log_post(z):
        r = y[0] - _range_h(z, stations)
        return 0.5 * r @ jnp.linalg.solve(R, r) + 0.5 * (z - m0) @ jnp.linalg.solve(P0, z - m0)

    g = jax.jit(jax.grad(grad_neg_log_post))(x)
    assert float(np.linalg.norm(np.asarray(g))) < 1e-3


def test_gating_rejects_outlier(problem):
    dyn, H, R, m1, P1, ys, _ = problem
    ys2 = np.array(ys)
    ys2[6, 1] += 1e4
    vec = kalman_filter(m1, P1, dyn, H, R, ys2, gate_probability=0.99, gate="vector")
    comp = kalman_filter(m1, P1, dyn, H, R, ys2, gate_probability=0.99, gate="component")
    assert not bool(vec.accepted[6].any())
    np.testing.assert_array_equal(comp.accepted[6], [True, False, True])
    # the component gate equals a KF with that component masked
    masks = np.asarray(comp.accepted)
    ref = kalman_filter(m1, P1, dyn, H, R, ys2, masks)
    np.testing.assert_allclose(comp.filtered_means, ref.filtered_means, atol=1e-10)


def test_joseph_update_psd_and_symmetric():
    P = jnp.diag(jnp.array([1e6, 1e-6, 1.0]))
    H = jnp.array([[1.0, 1.0, 0.0]])
    R = jnp.array([[1e-8]])
    _, P2, _, _ = jax.jit(condition_on)(jnp.zeros(3), P, H, R, jnp.array([1.0]))
    P2 = np.asarray(P2)
    np.testing.assert_allclose(P2, P2.T, atol=0)
    assert float(np.min(np.linalg.eigvalsh(P2))) > -1e-9


def test_jit_equals_eager_and_no_retrace(problem):
    dyn, H, R, m1, P1, ys, masks = problem
    # the undecorated function (its scan body still compiles, but nothing outside it)
    eager = kalman_filter.__wrapped__(m1, P1, dyn, H, R, ys, masks)
    jitted = kalman_filter(m1, P1, dyn, H, R, ys, masks)
    np.testing.assert_allclose(eager.filtered_means, jitted.filtered_means, atol=1e-10)
    before = kalman_filter._cache_size()
    kalman_filter(m1 + 1.0, P1, dyn, H, R, ys * 2.0, masks)
    assert kalman_filter._cache_size() == before


def test_ut_exact_for_affine_maps(rng):
    for n, p in ((2, 2), (3, 2), (4, 5)):
        A = rng.normal(size=(p, n))
        b = rng.normal(size=p)
        L = rng.normal(size=(n, n))
        cov = L @ L.T + 0.1 * np.eye(n)
        mean = rng.normal(size=n)
        for lam in (1.0, 2.5):
            ut = jax.jit(lambda m, c, A=A, b=b, lam=lam: unscented_transform(
                m, c, lambda x: A @ x + b, lam=lam))(mean, cov)  # one program per case
            np.testing.assert_allclose(ut.mean, A @ mean + b, atol=1e-10)
            np.testing.assert_allclose(ut.cov, A @ cov @ A.T, atol=1e-9)
            np.testing.assert_allclose(ut.cross_cov, cov @ A.T, atol=1e-9)


def test_ut_negative_lambda_repairs_psd():
    # a strongly nonlinear map with lam < 0 gives an indefinite weighted covariance
    g = lambda x: jnp.array([x[0] ** 2, x[0] ** 2 + 1e-3 * x[1]])
    ut = unscented_transform(jnp.zeros(2), jnp.eye(2), g, lam=-1.5, min_eigenvalue=1e-9)
    assert bool(ut.repaired)
    assert float(jnp.min(jnp.linalg.eigvalsh(ut.cov))) >= 1e-9 * 0.999
    with pytest.raises(ValueError):
        unscented_transform(jnp.zeros(2), jnp.eye(2), g, lam=-2.0)


def test_ut_quadratic_second_moment():
    # g(x) = x^2 for x ~ N(mu, s^2): E = mu^2 + s^2 exactly for any lam (UT matches 2nd order)
    mu, s = 1.5, 0.7
    ut = unscented_transform(jnp.array([mu]), jnp.array([[s**2]]), lambda x: x**2, lam=2.0)
    np.testing.assert_allclose(ut.mean[0], mu**2 + s**2, atol=1e-12)
    # with n + lam = 3 the 4th moment is matched too: Var = 4 mu^2 s^2 + 2 s^4
    np.testing.assert_allclose(ut.cov[0, 0], 4 * mu**2 * s**2 + 2 * s**4, atol=1e-12)


def test_dynamics_models():
    cp = constant_position(2.0, 3.0)
    np.testing.assert_allclose(cp.Q, 36.0 * np.eye(2))
    cv = constant_velocity(2.0, 3.0)
    np.testing.assert_allclose(cv.Q[0, 0], 9.0 * 4.0)  # sigma^2 T^4 / 4
    np.testing.assert_allclose(cv.Q[0, 2], 9.0 * 4.0)  # sigma^2 T^3 / 2
    np.testing.assert_allclose(cv.Q[2, 2], 9.0 * 4.0)  # sigma^2 T^2
    np.testing.assert_allclose(cv.F @ np.array([1.0, 2.0, 3.0, 4.0]), [7.0, 10.0, 3.0, 4.0])
    np.testing.assert_array_equal(position_selector(4), np.eye(2, 4))


def test_gate_warmup_and_track_loss_guard():
    # a prior far from the truth with a tight covariance: a plain gate locks everything out
    dyn = constant_position(1.0, 0.5)
    H, R = np.eye(2), np.eye(2)
    ys = np.tile([100.0, 0.0], (8, 1))
    m0, P0 = np.zeros(2), np.eye(2)
    locked = kalman_filter(m0, P0, dyn, H, R, ys, gate_probability=0.99)
    assert not bool(locked.accepted.any())
    guarded = kalman_filter(m0, P0, dyn, H, R, ys, gate_probability=0.99, gate_max_misses=2)
    acc = np.asarray(guarded.accepted).any(axis=1)
    assert not acc[0] and not acc[1] and acc[2]  # forced after two misses
    warm = kalman_filter(m0, P0, dyn, H, R, ys, gate_probability=0.99,
                         gate_steps=np.arange(8) >= 3)  # fmt: skip
    assert np.asarray(warm.accepted)[:3].all()
    assert float(warm.filtered_means[2, 0]) > 50.0  # the warm-up pulled the state towards 100
