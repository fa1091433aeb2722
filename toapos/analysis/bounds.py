"""Cramer-Rao lower bounds for snapshot positioning (Sec. 5.1.3, eqs. 5.20-5.22) and CRLB maps.

* :func:`fisher_information` -- J(theta) for any mix of kinds (a
  :class:`~toapos.models.measurements.MeasurementSpec`) under Gaussian noise of any covariance,
  J = H^T R^-1 H (5.22), or under independent per-row mixture noise,
  J = sum_m I_m h_m^T h_m with I_m = E[(d/de log p_m(e))^2] the location Fisher information of
  row m's density (5.20), computed by quadrature (:func:`mixture_fisher_information`).
* :func:`crlb` -- J^-1 (5.21); :func:`crlb_rmse` -- sqrt(tr J^-1) [m].
* :func:`network_spec`, :func:`crlb_map` -- sqrt(tr CRLB) over an area for a network and a set
  of kinds (thesis Fig. 5.6 style; the figure: :func:`toapos.analysis.plots.plot_crlb_map`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from toapos.models import measurements as mm
from toapos.models.noise import GaussianNoise, MixtureNoise, MixtureParams, mixture_log_prob

__all__ = [
    "mixture_fisher_information",
    "fisher_information",
    "fisher_information_rows",
    "crlb",
    "crlb_rmse",
    "network_spec",
    "crlb_map",
    "posterior_crlb",
]


def mixture_fisher_information(params: MixtureParams, num_points: int = 4001) -> Array:
    """Location Fisher information I = int (d/dx log p(x))^2 p(x) dx of a 1-D mixture.

    Trapezoidal quadrature on a uniform grid covering every component's mean +- 12 std; for a
    Gaussian this returns 1/sigma^2 to ~1e-12 relative (tested), for a mixture a value between
    the precision of its widest and narrowest component.

    Args:
        params: 1-D :class:`MixtureParams` (weights ``(K,)``, means ``(K, 1)``, covariances
            ``(K, 1, 1)``) [row units].
        num_points: quadrature nodes (static).
    Returns:
        scalar I [row units^-2].
    """
    mu = params.means[:, 0]
    sd = jnp.sqrt(params.covariances[:, 0, 0])
    live = params.weights > 0
    lo = jnp.min(jnp.where(live, mu - 12.0 * sd, jnp.inf))
    hi = jnp.max(jnp.where(live, mu + 12.0 * sd, -jnp.inf))
    x = jnp.linspace(lo, hi, num_points)
    logp = lambda t: mixture_log_prob(params, t[None])  # noqa: E731
    score = jax.vmap(jax.grad(logp))(x)
    integrand = score**2 * jnp.exp(jax.vmap(logp)(x))
    return jnp.trapezoid(integrand, x)


@jax.jit
def _row_fisher_information(params: MixtureParams) -> Array:
    """:func:`mixture_fisher_information` of each row's mixture ``(M,)`` (compiled once)."""
    return jax.vmap(mixture_fisher_information)(params)


def fisher_information(theta: Array, spec: mm.MeasurementSpec, noise) -> Array:
    """Fisher information J(theta) ``(2, 2)`` of the position [m^-2] (5.20, 5.22).

    Args:
        theta: ``(2,)`` true position [m].
        spec: the measurement stack.
        noise: :class:`~toapos.models.noise.GaussianNoise` (R independent of theta, 5.22) or
            :class:`~toapos.models.noise.MixtureNoise` (independent rows; the density of each
            row's error is a location family, so J = sum_m I_m h_m^T h_m).
    """
    h = mm.jacobian(jnp.asarray(theta), spec)
    if isinstance(noise, GaussianNoise):
        chol = jnp.linalg.cholesky(noise.cov)
        hw = jax.scipy.linalg.solve_triangular(chol, h, lower=True)
        return hw.T @ hw
    if isinstance(noise, MixtureNoise):
        return fisher_information_rows(theta, spec, _row_fisher_information(noise.params))
    raise TypeError(f"noise must be GaussianNoise or MixtureNoise, got {type(noise).__name__}")


def fisher_information_rows(theta: Array, spec: mm.MeasurementSpec, row_information) -> Array:
    """J(theta) = sum_m I_m h_m^T h_m ``(2, 2)`` [m^-2] from each row's location information.

    For many epochs that share a few error densities, compute
    :func:`mixture_fisher_information` once per density and pass ``I_m`` ``(M,)`` [row
    units^-2] here: the quadrature is then not repeated (nor held in memory) for every row.
    """
    h = mm.jacobian(jnp.asarray(theta), spec)
    info = jnp.where(spec.mask, row_information, 0.0)
    return (h * info[:, None]).T @ h


def crlb(theta: Array, spec: mm.MeasurementSpec, noise) -> Array:
    """CRLB J(theta)^-1 ``(2, 2)`` [m^2] (5.21); inf entries when J is singular."""
    j = fisher_information(theta, spec, noise)
    det = j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0]
    adj = jnp.array([[j[1, 1], -j[0, 1]], [-j[1, 0], j[0, 0]]])
    ok = det > 1e-12 * jnp.maximum(jnp.trace(j) ** 2, jnp.finfo(j.dtype).tiny)
    return jnp.where(ok, adj / jnp.where(ok, det, 1.0), jnp.inf)


def crlb_rmse(theta: Array, spec: mm.MeasurementSpec, noise) -> Array:
    """sqrt(tr J^-1) [m], the bound on the position RMSE (thesis eq. 5.21)."""
    return jnp.sqrt(jnp.trace(crlb(theta, spec, noise)))


def network_spec(
    stations: np.ndarray,
    kinds=("toa",),
    *,
    serving: int = 0,
    sigma: dict | None = None,
):
    """A stack and its Gaussian link covariance for a network and a set of kinds.

    Rows: ``toa`` -- every station; ``tof`` -- the serving station; ``tdoa`` -- every other
    station against the serving one; ``aoa`` -- every station.  The covariance is
    :func:`~toapos.models.measurements.link_covariance` with one-way link std ``sigma["toa"]``
    (default 8 m), uplink std ``sigma["ul"]`` (default = the link std; thesis Ch. 5: sigma_dl =
    sigma_ul = 8 m [A-13]) and AOA std ``sigma["aoa"]`` (default 0.05 rad).  TOA and TDOA together
    are linearly dependent, so a 1e-9 m^2 jitter keeps R positive definite.

    Returns:
        ``(spec, noise)`` with ``noise`` a :class:`GaussianNoise`.
    """
    st = np.asarray(stations, float)
    sig = {"toa": 8.0, "aoa": 0.05} | (sigma or {})
    sig.setdefault("ul", sig["toa"])
    kind, s_pos, r_pos, sid, rid = [], [], [], [], []
    n = len(st)
    for k in kinds:
        if k == "toa" or k == "aoa":
            idx = list(range(n))
        elif k == "tof":
            idx = [serving]
        elif k == "tdoa":
            idx = [i for i in range(n) if i != serving]
        else:
            raise ValueError(f"network_spec supports toa, tof, tdoa, aoa; got {k!r}")
        for i in idx:
            kind.append(k)
            s_pos.append(st[i])
            r_pos.append(st[serving])
            sid.append(i if k != "aoa" else -1)
            rid.append(serving if k == "tdoa" else -1)
    spec = mm.make_spec(kind, np.array(s_pos), np.array(r_pos), station_id=sid, ref_id=rid)
    other = np.where(np.array(kind) == "aoa", sig["aoa"], 0.0)
    cov = mm.link_covariance(
        spec, jnp.full(n, sig["toa"]), jnp.full(n, sig["ul"]), jnp.asarray(other), jitter=1e-9
    )
    return spec, GaussianNoise(cov)


def crlb_map(spec_fn, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """sqrt(tr CRLB) [m] on the grid ``xs x ys``: ``(len(ys), len(xs))``.

    Args:
        spec_fn: ``theta -> (spec, noise)``, or a fixed ``(spec, noise)`` tuple.
    """
    if isinstance(spec_fn, tuple):
        spec, noise = spec_fn
        gx, gy = np.meshgrid(xs, ys)
        pts = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], axis=1))
        vals = jax.jit(jax.vmap(lambda t: crlb_rmse(t, spec, noise)))(pts)
        return np.asarray(vals).reshape(len(ys), len(xs))
    out = np.empty((len(ys), len(xs)))
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            spec, noise = spec_fn(np.array([x, y]))
            out[i, j] = float(crlb_rmse(jnp.array([x, y]), spec, noise))
    return out


@jax.jit
def posterior_crlb(measurement_information, F, Q, initial_cov):
    """Posterior CRLB of a tracker: the Tichavsky recursion over a CV model.

    ``J_1 = P_0^-1 + J_z(1)``, ``J_{t+1} = (Q_t + F_t J_t^-1 F_t^T)^-1 + J_z(t+1)`` with the
    measurement information ``J_z(t)`` of the position embedded in the state's position block
    (linear Gaussian dynamics; the information of each epoch's measurements at the true position,
    e.g. :func:`fisher_information` with a mixture per row).

    Args:
        measurement_information: ``(T, 2, 2)`` J_z of the position [m^-2].
        F, Q: ``(T, n, n)``; step t predicts t -> t + 1.
        initial_cov: ``(n, n)`` P_0 of the first epoch.

    Returns:
        ``(T,)`` sqrt(tr) of the position block of J_t^-1 [m]: the bound on the RMSE.
    """
    n = initial_cov.shape[-1]

    def embed(jz):
        return jnp.zeros((n, n), jz.dtype).at[:2, :2].set(jz)

    def step(J, inp):
        jz, F_t, Q_t = inp
        J = J + embed(jz)
        P = jnp.linalg.inv(J)
        bound = jnp.sqrt(jnp.trace(P[:2, :2]))
        pred = F_t @ P @ F_t.T + Q_t
        return jnp.linalg.inv(0.5 * (pred + pred.T)), bound

    _, out = jax.lax.scan(step, jnp.linalg.inv(initial_cov), (measurement_information, F, Q))
    return out


def __getattr__(name):
    # the figure lives with the other figures (analysis/plots.py), imported on use
    if name == "plot_crlb_map":
        from toapos.analysis.plots import plot_crlb_map

        return plot_crlb_map
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
