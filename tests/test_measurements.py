"""Measurement models (eqs. 2.3-2.8): closed forms, analytic vs autodiff Jacobians, covariances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.models import measurements as mm

STATIONS = np.array([[0.0, 0.0], [800.0, 50.0], [300.0, 900.0], [-400.0, 300.0]])


def _mixed_spec():
    kinds = ["toa", "tof", "tdoa", "aoa", "rss", "doppler", "tdoa", "toa"]
    st = STATIONS[[0, 1, 2, 3, 1, 2, 3, 0]]
    ref = STATIONS[[0, 0, 0, 0, 0, 0, 1, 0]]
    mask = [True] * 7 + [False]
    return mm.make_spec(kinds, st, ref, mask, p0=-40.0, eta=3.2, d0=10.0)


def test_single_models_closed_form():
    th = jnp.array([120.0, -35.0, 3.0, -4.0])
    s, ref = jnp.array(STATIONS[1]), jnp.array(STATIONS[2])
    d = np.array([120.0, -35.0]) - STATIONS[1]
    r = np.hypot(*d)
    r_ref = np.hypot(*(np.array([120.0, -35.0]) - STATIONS[2]))
    assert mm.toa(th, s) == pytest.approx(r, rel=1e-14)
    assert mm.tof(th, s) == pytest.approx(2 * r, rel=1e-14)
    assert mm.tdoa(th, s, ref) == pytest.approx(r - r_ref, rel=1e-12)
    assert mm.aoa(th, s) == pytest.approx(np.arctan2(d[1], d[0]), rel=1e-14)
    # RSS, standard minus sign: 10x the distance loses 10*eta dB
    p_near = mm.rss(jnp.array([10.0, 0.0]), jnp.zeros(2), -30.0, 3.0, 1.0)
    p_far = mm.rss(jnp.array([100.0, 0.0]), jnp.zeros(2), -30.0, 3.0, 1.0)
    assert p_near == pytest.approx(-30.0 - 30.0)
    assert p_near - p_far == pytest.approx(30.0)
    assert mm.doppler(th, s) == pytest.approx(d @ np.array([3.0, -4.0]) / r, rel=1e-12)
    assert mm.doppler(th[:2], s) == 0.0


def test_stacked_predict_matches_single_models():
    spec = _mixed_spec()
    th = jnp.array([150.0, 220.0, 2.0, 1.0])
    h = np.asarray(mm.predict(th, spec))
    st = np.asarray(spec.station)
    ref = np.asarray(spec.ref_station)
    expected = [
        mm.toa(th, st[0]), mm.tof(th, st[1]), mm.tdoa(th, st[2], ref[2]), mm.aoa(th, st[3]),
        mm.rss(th, st[4], -40.0, 3.2, 10.0), mm.doppler(th, st[5]), mm.tdoa(th, st[6], ref[6]),
        0.0,
    ]
    np.testing.assert_allclose(h, np.asarray(expected, float), rtol=1e-12)


@pytest.mark.parametrize("state_dim", [2, 4])
def test_analytic_jacobian_equals_autodiff(state_dim, rng):
    spec = _mixed_spec()
    for _ in range(5):
        th = jnp.asarray(rng.uniform(-500, 900, state_dim))
        if state_dim == 4:
            th = th.at[2:].set(rng.normal(0, 5, 2))
        np.testing.assert_allclose(
            mm.jacobian_analytic(th, spec), mm.jacobian(th, spec), rtol=1e-10, atol=1e-13
        )


def test_weighted_curvature_equals_autodiff_hessian(rng):
    """Closed-form sum_m w_m nabla^2 h_m = jax.hessian(w @ predict) for every kind (the Doppler
    row of a position-only state is 0), and finite (0) for a row at its station."""
    spec = _mixed_spec()
    f = jax.jit(mm.weighted_curvature)
    hessian = jax.jit(lambda t, w: jax.hessian(lambda tt: w @ mm.predict(tt, spec))(t))
    for _ in range(5):
        th = jnp.asarray(rng.uniform(-500, 900, 2))
        w = jnp.asarray(rng.normal(size=8))
        np.testing.assert_allclose(f(th, spec, w), hessian(th, w), rtol=1e-10, atol=1e-14)
    at_station = mm.make_spec(["toa", "aoa", "rss"], [[0, 0], [0, 0], [0, 0]], p0=-40.0)
    assert np.all(np.asarray(f(jnp.zeros(2), at_station, jnp.ones(3))) == 0)


def test_jacobian_finite_at_station_and_padding():
    spec = mm.make_spec(["toa", "toa"], [[0, 0], [0, 0]], mask=[True, False])
    j = mm.jacobian(jnp.zeros(2), spec)
    assert np.all(np.isfinite(np.asarray(j)))
    assert np.all(np.asarray(j[1]) == 0.0)


def test_residual_wraps_aoa():
    spec = mm.make_spec(["aoa"], [[0.0, 0.0]])
    th = jnp.array([-100.0, 1e-3])  # bearing ~ +pi
    y = jnp.array([-np.pi + 0.01])
    e = mm.residual(y, th, spec)
    assert abs(float(e[0])) < 0.02


def test_tdoa_covariance_common_reference():
    r = mm.tdoa_covariance(jnp.full(3, 2.0), 2.0)
    np.testing.assert_allclose(r, 4.0 * (np.eye(3) + np.ones((3, 3))))


def test_link_covariance_matches_monte_carlo_of_link_errors(rng):
    """R from the link structure equals the covariance of explicitly simulated link errors."""
    kinds = ["tof", "tdoa", "tdoa", "toa", "aoa", "toa"]
    sid = [0, 1, 2, 1, -1, 0]
    rid = [-1, 0, 0, -1, -1, -1]
    spec = mm.make_spec(kinds, STATIONS[[0, 1, 2, 1, 3, 0]], STATIONS[[0, 0, 0, 0, 0, 0]],
                        mask=[True] * 5 + [False], station_id=sid, ref_id=rid)
    dl = np.array([3.0, 5.0, 7.0, 1.0])
    ul = np.array([4.0, 1.0, 1.0, 1.0])
    other = np.array([0, 0, 0, 0, 0.1, 0])
    r = np.asarray(mm.link_covariance(spec, dl, ul, other))
    # the exact construction by hand: e = (dl0+ul0, dl1-dl0, dl2-dl0, dl1, a)
    a = np.zeros((5, 9))
    a[0, [0, 4]] = 1
    a[1, 1], a[1, 0] = 1, -1
    a[2, 2], a[2, 0] = 1, -1
    a[3, 1] = 1
    a[4, 8] = 1
    var = np.r_[dl**2, ul**2, 0.1**2]
    np.testing.assert_allclose(r[:5, :5], (a * var) @ a.T, rtol=1e-12)
    np.testing.assert_allclose(r[5], np.eye(6)[5])
    # thesis (5.3): TOF + TDOA on one pair
    spec2 = mm.make_spec(["tof", "tdoa"], STATIONS[:2][[0, 1]], STATIONS[[0, 0]],
                         station_id=[0, 1], ref_id=[-1, 0])
    r2 = mm.link_covariance(spec2, jnp.array([8.0, 8.0]), jnp.array([8.0, 8.0]), jnp.zeros(2))
    np.testing.assert_allclose(r2, [[128.0, -64.0], [-64.0, 128.0]])


def test_predict_jit_vmap():
    spec = _mixed_spec()
    th = jnp.array([[10.0, 20.0, 1.0, 0.0], [300.0, -50.0, 0.0, 2.0]])
    batched = jax.jit(jax.vmap(mm.predict, in_axes=(0, None)))(th, spec)
    loop = np.stack([mm.predict(t, spec) for t in th])
    np.testing.assert_allclose(batched, loop, rtol=1e-13)
