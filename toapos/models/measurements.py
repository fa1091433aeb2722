"""Measurement models h(theta, stations) for TOA, TDOA, TOF, AOA, RSS and Doppler (Sec. 2.1.1).

All functions are pure JAX, range kinds in metres (timing values are converted to metres with c at
the edge, :mod:`toapos.io`).  The *state* is ``(state_dim,)`` with the position in the first two
entries; a constant-velocity state ``(x, y, vx, vy)`` works everywhere (the velocity only enters
Doppler).  Station positions are ``(2,)`` [m].

Per-kind models (one measurement each, eqs. 2.3-2.8, table 2.9):

=========  =====================================  ==========================================
kind        h (range units)                       dh/dtheta (row, w.r.t. position)
=========  =====================================  ==========================================
toa         r_s = ||theta - l_s||                  u_s^T
tof         2 r_s (round trip)                     2 u_s^T
tdoa        r_s - r_ref (field-log convention:     u_s^T - u_ref^T
            station j minus reference i)
aoa         atan2(dy, dx) from the station [rad]   (-dy, dx) / r_s^2
rss         P0 - 10 eta log10(r_s / d0) [dBm]      -(10 eta / ln 10) (theta - l_s)^T / r_s^2
doppler     (theta - l_s)^T v / r_s [m/s]          (v - rdot u_s)^T / r_s  (and u_s^T w.r.t. v)
=========  =====================================  ==========================================

u_s = (theta - l_s) / r_s.  RSS uses the standard log-distance law with the minus sign [A-1].
The TDOA sign follows the field logs (docs/field-logs.md: ``value = r_station - r_ref``); the
thesis's (2.4) is the same function with i and j named the other way round [A-7].

Mixed kinds stack into one fixed-size, masked model, :class:`MeasurementSpec`: every row carries an
integer kind code, its station (and reference station) position and a mask, so ragged epochs pad to
one ``num_measurements`` and ``vmap`` over epochs:

>>> spec = make_spec(["tof", "tdoa", "toa"], [[0, 0], [500, 0], [0, 500]],
...                  ref_station=[[0, 0], [0, 0], [0, 0]])
>>> predict(jnp.array([100.0, 100.0]), spec).shape
(3,)

Noise covariances: :func:`tdoa_covariance` (TDOAs sharing one reference, R = sigma^2 (I + 11^T) in
the equal-sigma case, [A-8]) and :func:`link_covariance` (any stack of TOA/TOF/TDOA rows
built from per-station one-way link errors, plus independent errors for the other kinds).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = [
    "KIND_CODES",
    "KIND_NAMES",
    "TOA",
    "TDOA",
    "TOF",
    "AOA",
    "RSS",
    "DOPPLER",
    "MeasurementSpec",
    "make_spec",
    "toa",
    "tof",
    "tdoa",
    "aoa",
    "rss",
    "doppler",
    "predict",
    "residual",
    "jacobian",
    "jacobian_analytic",
    "weighted_curvature",
    "wrap_angle",
    "tdoa_covariance",
    "diagonal_covariance",
    "link_covariance",
]

TOA, TDOA, TOF, AOA, RSS, DOPPLER = 0, 1, 2, 3, 4, 5
#: Integer code of each kind name (the field-log ``kind`` strings plus ``doppler``).
KIND_CODES = {"toa": TOA, "tdoa": TDOA, "tof": TOF, "aoa": AOA, "rss": RSS, "doppler": DOPPLER}
#: Kind name of each integer code.
KIND_NAMES = {v: k for k, v in KIND_CODES.items()}


# ---------------------------------------------------------------------------------------------
# Single-measurement models
# ---------------------------------------------------------------------------------------------


def _safe_norm(d: Array) -> Array:
    """||d|| with a finite (zero) gradient at d = 0 (double-``where``), ``(..., 2) -> (...)``."""
    dd = jnp.sum(d * d, axis=-1)
    pos = dd > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, dd, 1.0)), 0.0)


def _range(state: Array, station: Array) -> Array:
    return _safe_norm(state[..., :2] - station)


def toa(state: Array, station: Array) -> Array:
    """One-way range r = ||theta - l|| [m] (eq. 2.3 in range units).

    Args:
        state: ``(state_dim,)``, position [m] first.
        station: ``(2,)`` station position [m].
    """
    return _range(state, station)


def tof(state: Array, station: Array) -> Array:
    """Round-trip range 2 r [m] of the timing advance (eq. 2.5)."""
    return 2.0 * _range(state, station)


def tdoa(state: Array, station: Array, ref_station: Array) -> Array:
    """Range difference r_station - r_ref [m] (eq. 2.4; field-log sign, docs/field-logs.md)."""
    return _range(state, station) - _range(state, ref_station)


def aoa(state: Array, station: Array) -> Array:
    """Bearing atan2(theta_y - l_y, theta_x - l_x) from the station [rad] (eq. 2.6)."""
    d = state[..., :2] - station
    return jnp.arctan2(d[..., 1], d[..., 0])


def rss(
    state: Array, station: Array, p0: Array | float = 0.0, eta: Array | float = 3.5,
    d0: Array | float = 1.0,
) -> Array:
    """Log-distance received power P0 - 10 eta log10(r / d0) [dBm] (eq. 2.7b, minus sign [A-1]).

    Args:
        p0: power at the reference distance ``d0`` [dBm].
        eta: path-loss exponent (> 0 means power falls with distance).
        d0: reference distance [m].
    The range is floored at 1e-9 * d0 to keep the logarithm finite at the station itself.
    """
    r = jnp.maximum(_range(state, station), 1e-9 * d0)
    return p0 - 10.0 * eta * jnp.log10(r / d0)


def doppler(state: Array, station: Array) -> Array:
    """Range rate (theta - l)^T v / r [m/s] for a static station (eq. 2.8).

    ``state`` must be ``(x, y, vx, vy, ...)``; with a position-only state the velocity is zero.
    """
    d = state[..., :2] - station
    v = state[..., 2:4] if state.shape[-1] >= 4 else jnp.zeros_like(d)
    r = _safe_norm(d)
    return jnp.sum(d * v, axis=-1) / jnp.where(r > 0, r, 1.0)


def wrap_angle(a: Array) -> Array:
    """Wrap angles to [-pi, pi) [rad]."""
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


# ---------------------------------------------------------------------------------------------
# Stacked, masked model for mixed kinds
# ---------------------------------------------------------------------------------------------


class MeasurementSpec(NamedTuple):
    """The fixed-size description of one epoch's (mixed-kind) measurement vector.

    Attributes:
        kind: ``(num_measurements,)`` int kind codes (:data:`KIND_CODES`).
        station: ``(num_measurements, 2)`` measured station position [m] (TDOA: the station j).
        ref_station: ``(num_measurements, 2)`` reference station position [m] (TDOA only; ignored
            for the other kinds).
        mask: ``(num_measurements,)`` bool; ``False`` rows are padding and predict/residual 0.
        station_id: ``(num_measurements,)`` int id of ``station`` (links sharing an id share the
            one-way link error in :func:`link_covariance`); -1 = a link of its own.
        ref_id: ``(num_measurements,)`` int id of ``ref_station``; -1 when none.
        p0: ``(num_measurements,)`` RSS power at ``d0`` [dBm] (RSS rows only).
        eta: ``(num_measurements,)`` RSS path-loss exponent.
        d0: ``(num_measurements,)`` RSS reference distance [m].
    """

    kind: Array
    station: Array
    ref_station: Array
    mask: Array
    station_id: Array
    ref_id: Array
    p0: Array
    eta: Array
    d0: Array


def make_spec(
    kind,
    station,
    ref_station=None,
    mask=None,
    *,
    station_id=None,
    ref_id=None,
    p0=0.0,
    eta=3.5,
    d0=1.0,
    dtype=None,
) -> MeasurementSpec:
    """Build a :class:`MeasurementSpec` from kind names/codes and station positions.

    Args:
        kind: ``(M,)`` kind names (``"toa"`` ...) or int codes.
        station: ``(M, 2)`` station positions [m].
        ref_station: ``(M, 2)`` reference positions [m] (needed for TDOA rows; default zeros).
        mask: ``(M,)`` bool (default all ``True``).
        station_id, ref_id: ``(M,)`` int link ids (default -1: every row its own link).
        p0, eta, d0: RSS parameters, scalars or ``(M,)``.
        dtype: float dtype of the position arrays (default: JAX's default float).
    """
    if isinstance(kind, jax.Array) or (isinstance(kind, np.ndarray) and kind.dtype.kind in "iu"):
        kind = jnp.asarray(kind, dtype=jnp.int32)  # codes already (possibly traced)
    else:
        kind = [KIND_CODES[k] if isinstance(k, str) else int(k) for k in np.atleast_1d(kind)]
        kind = jnp.asarray(kind, dtype=jnp.int32)
    m = kind.shape[0]
    ftype = dtype or jnp.zeros(()).dtype
    station = jnp.asarray(station, dtype=ftype).reshape(m, 2)
    ref_station = (
        jnp.zeros_like(station) if ref_station is None
        else jnp.asarray(ref_station, dtype=ftype).reshape(m, 2)
    )
    mask = jnp.ones(m, dtype=bool) if mask is None else jnp.asarray(mask, dtype=bool)
    sid = -jnp.ones(m, jnp.int32) if station_id is None else jnp.asarray(station_id, jnp.int32)
    rid = -jnp.ones(m, jnp.int32) if ref_id is None else jnp.asarray(ref_id, jnp.int32)
    full = lambda v: jnp.broadcast_to(jnp.asarray(v, dtype=ftype), (m,))  # noqa: E731
    return MeasurementSpec(
        kind, station, ref_station, mask, sid, rid, full(p0), full(eta), full(d0)
    )


def _predict_rows(state: Array, spec: MeasurementSpec) -> Array:
    """All six models evaluated on every row, then selected by kind: ``(M,)``."""
    one = lambda s, rs, p0, eta, d0: jnp.stack([  # noqa: E731
        toa(state, s),
        tdoa(state, s, rs),
        tof(state, s),
        aoa(state, s),
        rss(state, s, p0, eta, d0),
        doppler(state, s),
    ])
    table = jax.vmap(one)(spec.station, spec.ref_station, spec.p0, spec.eta, spec.d0)  # (M, 6)
    return jnp.take_along_axis(table, spec.kind[:, None], axis=1)[:, 0]


def predict(state: Array, spec: MeasurementSpec) -> Array:
    """Stacked noise-free measurement vector h(state) ``(num_measurements,)`` (eq. 2.9).

    Padding rows (``mask`` False) return 0.  Units per row as in the module table.
    """
    return jnp.where(spec.mask, _predict_rows(state, spec), 0.0)


def residual(y: Array, state: Array, spec: MeasurementSpec) -> Array:
    """Residual y - h(state) ``(num_measurements,)``; AOA rows wrapped to [-pi, pi), padding 0."""
    e = y - _predict_rows(state, spec)
    e = jnp.where(spec.kind == AOA, wrap_angle(e), e)
    return jnp.where(spec.mask, e, 0.0)


def jacobian(state: Array, spec: MeasurementSpec) -> Array:
    """dh/dstate by ``jax.jacfwd``: ``(num_measurements, state_dim)``; padding rows are 0."""
    return jax.jacfwd(predict)(state, spec)


def jacobian_analytic(state: Array, spec: MeasurementSpec) -> Array:
    """dh/dstate from the derivatives of eqs. 2.3-2.8: ``(num_measurements, state_dim)``.

    For a CV state the velocity columns are zero except for Doppler (d rdot / dv = u^T).  Used to
    test :func:`jacobian`; the estimators use autodiff.
    """
    pos = state[:2]
    d = pos - spec.station
    dr = pos - spec.ref_station
    r = _safe_norm(d)
    rr = _safe_norm(dr)
    inv = lambda x: 1.0 / jnp.where(x > 0, x, 1.0)  # noqa: E731
    u = d * inv(r)[:, None]
    uref = dr * inv(rr)[:, None]
    v = state[2:4] if state.shape[0] >= 4 else jnp.zeros(2, state.dtype)
    rdot = d @ v * inv(r)
    g_aoa = jnp.stack([-d[:, 1], d[:, 0]], axis=1) * inv(r * r)[:, None]
    g_rss = -(10.0 * spec.eta / jnp.log(10.0))[:, None] * d * inv(r * r)[:, None]
    g_dop = (v[None, :] - rdot[:, None] * u) * inv(r)[:, None]
    rows = jnp.stack([u, u - uref, 2.0 * u, g_aoa, g_rss, g_dop], axis=1)  # (M, 6, 2)
    gpos = jnp.take_along_axis(rows, spec.kind[:, None, None], axis=1)[:, 0]
    m, n = spec.kind.shape[0], state.shape[0]
    if n >= 4:
        gvel = jnp.where((spec.kind == DOPPLER)[:, None], u, 0.0)
        out = jnp.concatenate([gpos, gvel, jnp.zeros((m, n - 4), gpos.dtype)], axis=1)
    else:
        out = jnp.concatenate([gpos, jnp.zeros((m, n - 2), gpos.dtype)], axis=1)
    return jnp.where(spec.mask[:, None], out, 0.0)


def weighted_curvature(state: Array, spec: MeasurementSpec, weights: Array) -> Array:
    """sum_m w_m nabla^2 h_m(theta) of a position-only state, in closed form ``(2, 2)``.

    With d = theta - l, r = ||d||, u = d / r, the Hessians of eqs. 2.3-2.7 are
    toa (I - u u^T) / r, tof twice that, tdoa the station's minus the reference's,
    aoa [[2 d_x d_y, d_y^2 - d_x^2], [d_y^2 - d_x^2, -2 d_x d_y]] / r^4 and
    rss -c (I - 2 u u^T) / r^2 (c = 10 eta / ln 10); Doppler rows of a position-only state are
    0 (no velocity).  A row at its station (r = 0) and padding rows contribute 0.  The second-order
    term of a Newton step on -sum_m log p_m(y_m - h_m) (``weights`` = d log p_m / de_m); equal to
    ``jax.hessian`` of ``weights @ predict`` (tested), without second-order autodiff.

    Args:
        state: ``(2,)`` position [m]; spec: the stack ``(M,)``; weights: ``(M,)`` [1 / row units].
    Returns:
        ``(2, 2)`` [row units x weights / m^2].
    """
    pos = state[:2]
    inv = lambda x: jnp.where(x > 0, 1.0 / jnp.where(x > 0, x, 1.0), 0.0)  # noqa: E731
    eye = jnp.eye(2, dtype=pos.dtype)

    def bend(d):  # (M, 2, 2): (I - u u^T) / r, and r
        r = _safe_norm(d)
        ir = inv(r)
        u = d * ir[:, None]
        return (eye - u[:, :, None] * u[:, None, :]) * ir[:, None, None], r, u

    d = pos - spec.station
    h_st, r, u = bend(d)
    h_ref, _, _ = bend(pos - spec.ref_station)
    ir2 = inv(r * r)
    dx, dy = d[:, 0], d[:, 1]
    off = (dy * dy - dx * dx) * ir2 * ir2
    diag = 2.0 * dx * dy * ir2 * ir2
    h_aoa = jnp.stack([jnp.stack([diag, off], -1), jnp.stack([off, -diag], -1)], -2)
    c = 10.0 * spec.eta / jnp.log(10.0)
    h_rss = -(c * ir2)[:, None, None] * (eye - 2.0 * u[:, :, None] * u[:, None, :])
    zero = jnp.zeros_like(h_st)
    table = jnp.stack([h_st, h_st - h_ref, 2.0 * h_st, h_aoa, h_rss, zero], axis=1)  # (M,6,2,2)
    rows = jnp.take_along_axis(table, spec.kind[:, None, None, None], axis=1)[:, 0]
    w = jnp.where(spec.mask, weights, 0.0)
    return jnp.einsum("m,mij->ij", w, rows)


# ---------------------------------------------------------------------------------------------
# Noise covariances
# ---------------------------------------------------------------------------------------------


def tdoa_covariance(sigma: Array, sigma_ref: Array) -> Array:
    """Covariance of TDOAs r_j - r_ref that share one reference link ([A-8]).

    Each TDOA is e_j - e_ref with independent one-way link errors, so
    R = diag(sigma_j^2) + sigma_ref^2 1 1^T; for sigma_j = sigma_ref = sigma this is
    sigma^2 (I + 1 1^T).

    Args:
        sigma: ``(num_measurements,)`` one-way error std of each neighbour link [m].
        sigma_ref: scalar std of the reference link [m].
    Returns:
        ``(num_measurements, num_measurements)`` covariance [m^2].
    """
    sigma = jnp.asarray(sigma)
    return jnp.diag(sigma**2) + jnp.asarray(sigma_ref) ** 2 * jnp.ones((sigma.shape[0],) * 2)


def diagonal_covariance(spec: MeasurementSpec, sigma: Array) -> Array:
    """Independent errors: diag(sigma^2), identity on padding rows; ``sigma`` ``(M,)``."""
    return jnp.diag(jnp.where(spec.mask, jnp.asarray(sigma) ** 2, 1.0))


def link_covariance(
    spec: MeasurementSpec,
    link_sigma: Array,
    uplink_sigma: Array,
    other_sigma: Array,
    *,
    jitter: float = 0.0,
) -> Array:
    """Covariance of a stacked measurement vector built from shared one-way link errors.

    The error of each row is a signed sum of latent, independent errors (eqs. 2.3-2.5, 5.2-5.3):

    * toa at station s:        e_dl[s]
    * tof at station s:        e_dl[s] + e_ul[s]          (the round trip, eq. 2.5)
    * tdoa (station j, ref i): e_dl[j] - e_dl[i]          (eq. 2.4)
    * aoa / rss / doppler:     an independent error of the row itself.

    With A ``(M, 2S)`` the coefficient matrix, R = A diag(link^2, uplink^2) A^T + diag(other^2).
    Rows with id -1 get a link of their own (independent).  Two TOF+TDOA rows on a station pair
    reproduce the thesis's (5.3): [[s_dl^2 + s_ul^2, -s_dl^2], [-s_dl^2, 2 s_dl^2]].  Note that TOAs
    to every station together with the TDOAs formed from them are linearly dependent, so R is then
    singular: pass ``jitter`` (added to the diagonal, [m^2]) or drop one kind.

    Args:
        spec: the stack; ``station_id``/``ref_id`` index ``link_sigma``/``uplink_sigma``.
        link_sigma: ``(num_stations,)`` one-way (downlink) error std per station id [m].
        uplink_sigma: ``(num_stations,)`` uplink error std per station id [m] (TOF only).
        other_sigma: ``(M,)`` std of the independent error of non-timing rows [row units].
        jitter: diagonal regularisation [squared row units].
    Returns:
        ``(M, M)`` covariance; padding rows/columns are those of the identity.
    """
    link_sigma = jnp.asarray(link_sigma)
    uplink_sigma = jnp.asarray(uplink_sigma)
    num_st = link_sigma.shape[0]
    m = spec.kind.shape[0]
    k = spec.kind
    timing = (k == TOA) | (k == TOF) | (k == TDOA)
    own = spec.station_id < 0
    # rows without an id get a private link: sigma from other_sigma via the "own" diagonal term.
    sid = jnp.where(own, 0, spec.station_id)
    rid = jnp.where(spec.ref_id < 0, 0, spec.ref_id)
    oh_s = jax.nn.one_hot(sid, num_st, dtype=link_sigma.dtype) * (timing & ~own)[:, None]
    oh_r = jax.nn.one_hot(rid, num_st, dtype=link_sigma.dtype) * (
        (k == TDOA) & (spec.ref_id >= 0)
    )[:, None]
    a_dl = oh_s - oh_r
    a_ul = jax.nn.one_hot(sid, num_st, dtype=link_sigma.dtype) * ((k == TOF) & ~own)[:, None]
    a = jnp.concatenate([a_dl, a_ul], axis=1)
    var = jnp.concatenate([link_sigma**2, uplink_sigma**2])
    own_var = jnp.where(~timing | own, jnp.asarray(other_sigma) ** 2, 0.0)
    r = (a * var) @ a.T + jnp.diag(own_var) + jitter * jnp.eye(m)
    keep = spec.mask[:, None] & spec.mask[None, :]
    return jnp.where(keep, r, jnp.eye(m, dtype=r.dtype))
