"""CRLB (thesis Sec. 5.1.3, eqs. 5.20-5.22) for Gaussian and mixture noise; the CRLB map figure."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from toapos.analysis import bounds
from toapos.models import measurements as mm
from toapos.models.noise import GaussianNoise, MixtureNoise, los_nlos_params, mixture_params

# the bounds compiled as one program each (eager, every primitive of them would compile on its
# own, per shape)
CRLB = jax.jit(bounds.crlb)
FISHER_ROWS = jax.jit(bounds.fisher_information_rows)


@pytest.mark.parametrize("n", [3, 4, 7])
def test_circle_of_toa_stations_trace_is_4_sigma2_over_n(n):
    """N TOA stations evenly spaced on a circle around the device: tr CRLB = 4 sigma^2 / N.

    Derivation: with i.i.d. N(0, sigma^2) range errors, (5.22) gives
    J = (1/sigma^2) sum_i u_i u_i^T, u_i = (cos a_i, sin a_i) the unit vectors towards the device.
    For a_i = a_0 + 2 pi i / N and N >= 3, sum cos^2 a_i = sum sin^2 a_i = N/2 and
    sum cos a_i sin a_i = (1/2) sum sin 2a_i = 0, so J = (N / (2 sigma^2)) I,
    J^-1 = (2 sigma^2 / N) I and tr J^-1 = 4 sigma^2 / N (independent of the radius and a_0).
    """
    sigma, radius, a0 = 7.0, 850.0, 0.3
    theta = np.array([120.0, -40.0])
    a = a0 + 2 * np.pi * np.arange(n) / n
    stations = theta + radius * np.stack([np.cos(a), np.sin(a)], 1)
    spec = mm.make_spec(["toa"] * n, stations)
    c = CRLB(jnp.asarray(theta), spec, GaussianNoise(jnp.asarray(sigma**2 * np.eye(n))))
    assert float(np.trace(np.asarray(c))) == pytest.approx(4 * sigma**2 / n, rel=1e-10)
    np.testing.assert_allclose(c, 2 * sigma**2 / n * np.eye(2), atol=1e-10)


def test_tof_tdoa_two_station_crlb_matches_eq_5_22():
    """Two-BS TOF + TDOA (thesis Ch. 5, [A-13]): mu = (2 r_1, r_21), R of (5.3), sigma = 8 m."""
    l1, l2 = np.array([0.0, 0.0]), np.array([600.0, 0.0])
    theta = np.array([250.0, 180.0])
    u1 = (theta - l1) / np.linalg.norm(theta - l1)
    u2 = (theta - l2) / np.linalg.norm(theta - l2)
    h = np.stack([2 * u1, u2 - u1])
    r = np.array([[128.0, -64.0], [-64.0, 128.0]])
    expected = np.linalg.inv(h.T @ np.linalg.solve(r, h))
    spec, noise = bounds.network_spec(np.stack([l1, l2]), ("tof", "tdoa"), sigma={"toa": 8.0})
    np.testing.assert_allclose(noise.cov, r, atol=1e-6)
    np.testing.assert_allclose(CRLB(jnp.asarray(theta), spec, noise), expected, rtol=1e-6)
    # on the baseline u1 || u2: singular information -> inf bound
    on_line = jax.jit(bounds.crlb_rmse)(jnp.array([900.0, 0.0]), spec, noise)
    assert not np.isfinite(float(on_line))


def test_mixture_fisher_information_vs_scipy_quadrature():
    g = mixture_params([1.0], [[3.0]], [[[4.0]]])
    info = jax.jit(bounds.mixture_fisher_information)
    assert float(info(g)) == pytest.approx(0.25, rel=1e-10)
    w, mu, sd = np.array([0.7, 0.3]), np.array([0.0, 40.0]), np.array([5.0, 20.0])
    p = mixture_params(w, mu[:, None], (sd**2)[:, None, None])

    def pdf(x):
        return np.sum(w * stats.norm.pdf(x, mu, sd))

    def dpdf(x):
        return np.sum(-w * (x - mu) / sd**2 * stats.norm.pdf(x, mu, sd))

    ref, _ = integrate.quad(lambda x: dpdf(x) ** 2 / pdf(x), -200, 300, limit=400, epsabs=1e-13)
    assert float(info(p)) == pytest.approx(ref, rel=1e-6)
    assert 1 / 20.0**2 < ref < 1 / 5.0**2


def test_mixture_crlb_reduces_to_gaussian_and_is_tighter_than_variance_bound():
    stations = np.array([[0.0, 0.0], [900.0, 0.0], [400.0, 800.0]])
    spec = mm.make_spec(["toa"] * 3, stations)
    theta = jnp.array([300.0, 200.0])
    one = mixture_params([1.0], [[0.0]], [[[25.0]]])
    rows = lambda p: MixtureNoise(jax_bcast(p, 3))  # noqa: E731
    np.testing.assert_allclose(CRLB(theta, spec, rows(one)),
                               CRLB(theta, spec, GaussianNoise(jnp.asarray(25.0 * np.eye(3)))),
                               rtol=1e-8)
    mix = los_nlos_params(5.0, 0.2, 100.0, 50.0)
    var = float(np.sum(mix.weights * (mix.covariances[:, 0, 0] + mix.means[:, 0] ** 2))
                - np.sum(mix.weights * mix.means[:, 0]) ** 2)
    c_mix = CRLB(theta, spec, rows(mix))
    c_var = CRLB(theta, spec, GaussianNoise(jnp.asarray(var * np.eye(3))))
    # a Gaussian is the least informative density of a given variance: I >= 1 / var
    assert np.trace(np.asarray(c_mix)) < np.trace(np.asarray(c_var))


def test_information_per_row_equals_the_mixture_rows():
    """Per-density information computed once and indexed per row == the per-row MixtureNoise
    path (the same quadrature), with masked rows contributing nothing."""
    stations = np.array([[0.0, 0.0], [900.0, 0.0], [400.0, 800.0]])
    spec = mm.make_spec(["toa"] * 3, stations)
    spec = spec._replace(mask=jnp.asarray(np.array([True, True, False])))
    theta = jnp.array([300.0, 200.0])
    dens = [los_nlos_params(5.0, 0.2, 100.0, 50.0), los_nlos_params(3.0, 0.4, 60.0, 20.0)]
    idx = np.array([1, 0, 1])
    params = jax.tree.map(lambda *a: jnp.asarray(np.stack(a)[idx]), *dens)
    info = jax.jit(bounds.mixture_fisher_information)
    per_density = np.stack([float(info(d)) for d in dens])
    np.testing.assert_allclose(FISHER_ROWS(theta, spec, per_density[idx]),
                               jax.jit(bounds.fisher_information)(theta, spec,
                                                                  MixtureNoise(params)),
                               rtol=1e-12)
    h = np.asarray(jax.jit(mm.jacobian)(theta, spec))
    expected = sum(float(per_density[idx[m]]) * np.outer(h[m], h[m]) for m in (0, 1))
    np.testing.assert_allclose(FISHER_ROWS(theta, spec, per_density[idx]), expected, rtol=1e-10)


def jax_bcast(p, m):
    return jax.tree.map(lambda a: jnp.asarray(np.broadcast_to(a, (m,) + a.shape)), p)


def test_plot_crlb_map_draws_the_closed_form_bound():
    """TOA with i.i.d. errors: every cell of the map is sqrt(tr (H^T H / sigma^2)^-1), H the unit
    vectors to the stations (5.22, here in NumPy); at the centre of 4 stations on a circle
    2 sigma / sqrt(4) (the circle case above); the stations are marked where they are."""
    import matplotlib.pyplot as plt

    sigma, n = 8.0, 4
    a = 2 * np.pi * np.arange(n) / n + 0.4
    st = 500.0 * np.stack([np.cos(a), np.sin(a)], 1)
    fig = bounds.plot_crlb_map(st, ("toa",), sigma={"toa": sigma}, resolution=21,
                               extent=(-400.0, 400.0, -300.0, 300.0), vmax=1e4)
    ax = fig.axes[0]
    xs, ys = np.linspace(-400.0, 400.0, 21), np.linspace(-300.0, 300.0, 21)
    gx, gy = np.meshgrid(xs, ys)
    u = np.stack([gx, gy], -1)[..., None, :] - st  # (ny, nx, N, 2)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    info = np.einsum("...ni,...nj->...ij", u, u) / sigma**2
    want = np.sqrt(np.trace(np.linalg.inv(info), axis1=-2, axis2=-1))
    np.testing.assert_allclose(np.asarray(ax.collections[0].get_array()).reshape(21, 21), want,
                               rtol=1e-6)
    assert want[10, 10] == pytest.approx(2 * sigma / np.sqrt(n), rel=1e-12)
    np.testing.assert_allclose(ax.lines[0].get_xydata(), st)
    plt.close(fig)


def test_posterior_crlb_equals_kalman_riccati_on_a_linear_model():
    # linear Gaussian: direct position measurements z = H x + v, v ~ N(0, R_t); the posterior
    # CRLB is exactly the Kalman filter's covariance (Tichavsky et al. 1998)
    rng = np.random.default_rng(3)
    T, dt, q = 12, 1.0, 0.7
    F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    G = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
    Q = q**2 * G @ G.T + 1e-9 * np.eye(4)
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    P0 = np.diag([100.0, 100.0, 4.0, 4.0])
    Rs = []
    for _ in range(T):
        A = rng.normal(size=(2, 2))
        Rs.append(A @ A.T + 0.5 * np.eye(2))
    info = np.stack([np.linalg.inv(R) for R in Rs])
    got = bounds.posterior_crlb(jnp.asarray(info), jnp.asarray(np.repeat(F[None], T, 0)),
                                jnp.asarray(np.repeat(Q[None], T, 0)), jnp.asarray(P0))
    P, want = P0, []
    for t in range(T):
        S = H @ P @ H.T + Rs[t]
        K = P @ H.T @ np.linalg.inv(S)
        P = (np.eye(4) - K @ H) @ P
        want.append(np.sqrt(np.trace(P[:2, :2])))
        P = F @ P @ F.T + Q
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-9)
