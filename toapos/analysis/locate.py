"""``toapos.locate``: per-epoch snapshot positions from field-log tables.

The interface: docs/interfaces.md, "Python API" and "Command line".

The pandas side of positioning: :func:`epochs_from_log` turns the normalised measurement table of
:func:`toapos.io.read_log` into fixed-size, masked arrays (one epoch = one ``(ue, time_s)``), and
:func:`locate` runs a snapshot estimator of :mod:`toapos.inference.snapshot` on every epoch
(``vmap``, in fixed-size chunks so one compilation serves any log length).

Noise models
------------
Default per-kind error standard deviations (:data:`DEFAULT_SIGMA`, override with ``sigma=``):
toa 10 m, tof 14 m (round trip, ~sqrt(2) x a one-way link), tdoa 14 m, aoa 0.05 rad, rss 6 dB.

* Gaussian (``wls``, ``sd``, ``gn``, ``dgn``, and ``ml`` without an error model): independent rows,
  except that the TDOAs of an epoch that share a reference station are correlated as in [A-8]:
  each is e_j - e_ref with one-way link std sigma_tdoa / sqrt(2), so
  R = (sigma_tdoa^2 / 2)(I + 11^T).  Correlations across kinds are not modelled.
* ``error_model`` (``ml`` only): a fit.json path, its dict or a fitted mixture; each row gets a
  1-D density as :mod:`toapos.analysis.error_models` documents (kind groups, role groups, the
  exact TOF round-trip and TDOA difference densities, Gaussian rows otherwise), with the model's
  uniform outlier background when it has one.  With ``group_by="station"`` (or ``"cell"``) the
  model has one group per station (e.g. ``fits.parquet`` of ``toapos fit --group-by station``)
  and each row gets its station's density; the stations without one are listed in
  ``out.attrs["unmodelled_stations"]`` (their rows use the Gaussian sigma).

Kinds
-----
``kinds=None`` uses the toa, tof and aoa rows, and the tdoa rows only when the log has no toa
rows: TDOAs formed from the same links as the TOAs carry no extra information (in the campaign
simulator they are exact differences), and stacking both double-counts them.  RSS rows need a
path-loss model (``rss_model={"p0": dBm, "eta": exponent, "d0": m}``) and are only used when it is
given and ``"rss"`` is in ``kinds``.

Initialisation: linear WLS (2.10) on the epoch's range rows (toa, tof/2) when it succeeds, else the
centroid of the epoch's stations.  ML under a mixture starts from the Gaussian (GN) estimate; an
epoch whose GN residuals do not look Gaussian under the model (some row off its LOS core) is
multi-started from the GN estimate and the two best LOS-hypothesis starts
(:func:`toapos.inference.snapshot.subset_starts`) [N-39].  Every (epoch, start) stops on its own
in a work queue (:func:`toapos.inference.snapshot.solve_batch`).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from toapos.analysis.error_models import (
    check_groups,
    load_error_model,
    row_densities,
    row_noise,
    unmodelled_stations,
)
from toapos.inference import snapshot as st
from toapos.io import FieldLog, InputError
from toapos.models import measurements as mm
from toapos.models.noise import GaussianNoise

__all__ = [
    "DEFAULT_SIGMA",
    "ESTIMATORS",
    "Epochs",
    "epochs_from_log",
    "gauss_newton_fixes",
    "load_error_model",
    "checked_sigma",
    "estimate",
    "locate",
]

#: Default per-kind error std (toa/tof/tdoa [m], aoa [rad], rss [dB]); not from the thesis [N-4].
DEFAULT_SIGMA = {"toa": 10.0, "tof": 14.0, "tdoa": 14.0, "aoa": 0.05, "rss": 6.0}
#: The estimators of :func:`locate`.
ESTIMATORS = ("wls", "sd", "gn", "dgn", "ml")
_CHUNK = 1024
_SEARCH_CHUNK = 256  # epochs per grid-search chunk
_QUEUE = 8192  # (epoch, start) problems per call of the robust-ML solves (memory stays flat)
_POOL = 1024  # slots of their work queue (toapos.inference.snapshot.solve_batch)
_TAIL = 32  # stragglers' batch of the per-problem-convergence solve


class Epochs(NamedTuple):
    """A field log as fixed-size, masked arrays; one row per epoch (``ue``, ``time_s``).

    Epochs are sorted by ``ue`` then ``time_s``; within an epoch rows keep file order.  Shapes:
    E = number of epochs, M = the most measurements of any epoch (shorter epochs are padded with
    masked rows), S = number of stations.

    Attributes:
        ue: ``(E,)`` object array of device ids.
        time_s: ``(E,)`` report times [s].
        y: ``(E, M)`` measured values (metres for timing kinds; padding 0).
        spec: :class:`~toapos.models.measurements.MeasurementSpec` with a leading epoch axis
            (``station_id``/``ref_id`` index ``station_ids``; rss rows carry ``rss_model``).
        truth: ``(E, 2)`` ground-truth position [m] (NaN when absent).
        serving: ``(E,)`` index of the epoch's serving station (-1 when undetermined): the TOF
            station, else the TDOA reference, else the station nearest to the truth, else the
            station with the smallest TOA.
        serving_row: ``(E, M)`` bool, the row's ``station`` is the serving station.
        source_row: ``(E, M)`` int, spreadsheet row of each measurement (-1 padding).
        num_measurements: ``(E,)`` valid rows per epoch.
        station_ids: ``(S,)`` object array of station ids (the order of ``stations``).
        station_xy: ``(S, 2)`` station positions [m].
    """

    ue: np.ndarray
    time_s: np.ndarray
    y: np.ndarray
    spec: mm.MeasurementSpec
    truth: np.ndarray
    serving: np.ndarray
    serving_row: np.ndarray
    source_row: np.ndarray
    num_measurements: np.ndarray
    station_ids: np.ndarray
    station_xy: np.ndarray


def epochs_from_log(
    measurements: pd.DataFrame | FieldLog,
    stations: pd.DataFrame | None = None,
    *,
    kinds=None,
    rss_model: dict | None = None,
) -> Epochs:
    """Convert normalised field-log tables to per-epoch masked arrays (:class:`Epochs`).

    Args:
        measurements: the measurement table of :func:`toapos.io.read_log` (columns ``time_s,
            kind, station, ref_station, value, ue, true_x_m, true_y_m, row``; ``ue`` and the
            truth columns optional), or a :class:`~toapos.io.FieldLog`.
        stations: the stations table (``station, x_m, y_m``); taken from the FieldLog if omitted.
        kinds: kinds to keep (default: see the module docstring); other rows are dropped.
        rss_model: ``{"p0", "eta", "d0"}`` of the log-distance law for rss rows.

    Returns:
        :class:`Epochs`.  The arrays are NumPy except ``spec`` (JAX).

    Raises:
        InputError: an unknown kind in ``kinds``, a station id missing from the stations table,
            rss rows requested without ``rss_model``, or no rows left.

    Example:
        >>> ep = epochs_from_log(log)                       # doctest: +SKIP
        >>> jax.vmap(mm.predict)(ep.truth, ep.spec)         # noise-free values, (E, M)
    """
    if isinstance(measurements, FieldLog):
        stations = measurements.stations if stations is None else stations
        measurements = measurements.measurements
    if stations is None:
        raise InputError("epochs_from_log needs the stations table")
    m = measurements
    present = set(m["kind"].unique())
    if kinds is None:
        kinds = [k for k in ("toa", "tof", "aoa") if k in present]
        if "toa" not in present and "tdoa" in present:
            kinds.append("tdoa")
        if rss_model is not None and "rss" in present:
            kinds.append("rss")
    kinds = list(kinds)
    bad = [k for k in kinds if k not in mm.KIND_CODES or k == "doppler"]
    if bad:
        raise InputError(f"unknown kind {bad[0]!r}; expected some of toa, tof, tdoa, aoa, rss")
    if "rss" in kinds and rss_model is None:
        raise InputError("rss rows need a path-loss model (rss_model p0, eta, d0)")
    m = m[m["kind"].isin(kinds)]
    if len(m) == 0:
        raise InputError(f"no measurements of the kinds {', '.join(kinds)}")
    if "ue" not in m.columns:
        m = m.assign(ue="0")
    st_ids = stations["station"].astype(str).to_numpy(dtype=object)
    st_xy = stations[["x_m", "y_m"]].to_numpy(dtype=np.float64)
    index = {s: i for i, s in enumerate(st_ids)}
    for column in ("station", "ref_station"):
        ids = m[column].astype(str)
        if column == "ref_station":
            ids = ids[m["kind"] == "tdoa"]
        unknown = ~ids.isin(list(index))
        if unknown.any():
            i = ids.index[int(np.argmax(unknown.to_numpy()))]
            row = int(m.loc[i, "row"]) if "row" in m.columns else None
            raise InputError(f"station {ids.loc[i]!r} is not in the stations table",
                             row=row, column=column)

    m = m.sort_values(["ue", "time_s"], kind="stable")
    epoch = m.groupby(["ue", "time_s"], sort=False).ngroup().to_numpy()
    pos = m.groupby(["ue", "time_s"], sort=False).cumcount().to_numpy()
    num_e = int(epoch.max()) + 1
    num_m = int(pos.max()) + 1

    kind = m["kind"].map(mm.KIND_CODES).to_numpy(dtype=np.int32)
    sid = m["station"].astype(str).map(index).to_numpy(dtype=np.int32)
    is_tdoa = kind == mm.TDOA
    rid = np.where(is_tdoa, m["ref_station"].astype(str).map(index).fillna(-1).to_numpy(), -1)
    rid = rid.astype(np.int32)

    def grid(values, fill, dtype):
        out = np.full((num_e, num_m) + np.shape(values)[1:], fill, dtype=dtype)
        out[epoch, pos] = values
        return out

    kind_g = grid(kind, 0, np.int32)
    sid_g = grid(sid, 0, np.int32)
    rid_g = grid(rid, -1, np.int32)
    mask_g = grid(np.ones(len(m), bool), False, bool)
    y_g = grid(m["value"].to_numpy(dtype=np.float64), 0.0, np.float64)
    row_g = grid(m["row"].to_numpy(dtype=np.int64) if "row" in m.columns
                 else np.arange(len(m)) + 2, -1, np.int64)
    station_g = st_xy[sid_g]
    ref_g = st_xy[np.where(rid_g >= 0, rid_g, 0)]
    ref_g = np.where((rid_g >= 0)[..., None], ref_g, 0.0)

    first = np.zeros(num_e, dtype=np.int64)
    first[epoch[::-1]] = np.arange(len(m))[::-1]
    ue = m["ue"].astype(str).to_numpy(dtype=object)[first]
    time_s = m["time_s"].to_numpy(dtype=np.float64)[first]
    if {"true_x_m", "true_y_m"} <= set(m.columns):
        truth = m[["true_x_m", "true_y_m"]].to_numpy(dtype=np.float64)[first]
    else:
        truth = np.full((num_e, 2), np.nan)

    # serving station: tof station > tdoa reference > nearest to truth > smallest toa
    serving = np.full(num_e, -1, dtype=np.int64)
    for code, ids in ((mm.TOF, sid_g), (mm.TDOA, rid_g)):
        hit = mask_g & (kind_g == code) & (ids >= 0)
        has = hit.any(axis=1) & (serving < 0)
        serving[has] = ids[has, np.argmax(hit[has], axis=1)]
    need = serving < 0
    if need.any():
        d = np.linalg.norm(truth[:, None, :] - st_xy[None], axis=-1)  # (E, S)
        near = np.where(np.isfinite(d).all(axis=1), np.argmin(np.nan_to_num(d, nan=np.inf), 1), -1)
        serving[need] = near[need]
        need = serving < 0
        toa_r = np.where(mask_g & (kind_g == mm.TOA), y_g, np.inf)
        has = need & np.isfinite(toa_r).any(axis=1)
        serving[has] = sid_g[has, np.argmin(toa_r[has], axis=1)]
    serving_row = mask_g & (sid_g == serving[:, None])

    rss = rss_model or {}
    spec = mm.MeasurementSpec(
        kind=jnp.asarray(kind_g),
        station=jnp.asarray(station_g),
        ref_station=jnp.asarray(ref_g),
        mask=jnp.asarray(mask_g),
        station_id=jnp.asarray(sid_g),
        ref_id=jnp.asarray(rid_g),
        p0=jnp.asarray(np.full((num_e, num_m), float(rss.get("p0", 0.0)))),
        eta=jnp.asarray(np.full((num_e, num_m), float(rss.get("eta", 3.5)))),
        d0=jnp.asarray(np.full((num_e, num_m), float(rss.get("d0", 1.0)))),
    )
    return Epochs(ue, time_s, y_g, spec, truth, serving, serving_row, row_g,
                  mask_g.sum(axis=1), st_ids, st_xy)


def _gaussian_cov(spec: mm.MeasurementSpec, sig: dict, num_stations: int):
    """(E, M, M) Gaussian covariances: independent rows; TDOAs sharing a reference correlated."""
    code_sigma = np.zeros(len(mm.KIND_CODES))
    for name, code in mm.KIND_CODES.items():
        code_sigma[code] = sig.get(name, 1.0)
    link = np.full(num_stations, sig["tdoa"] / math.sqrt(2.0))
    return _link_covariances(spec, jnp.asarray(code_sigma), jnp.asarray(link))


@jax.jit
def _link_covariances(spec: mm.MeasurementSpec, code_sigma, link):
    """One compiled program (run eagerly, every primitive would compile on its own)."""
    other = code_sigma[spec.kind]
    sid = jnp.where(spec.kind == mm.TDOA, spec.station_id, -1)
    tspec = spec._replace(station_id=sid)
    return jax.vmap(lambda s, o: mm.link_covariance(s, link, link * 0.0, o))(tspec, other)


# ---------------------------------------------------------------------------------------------
# Batched estimators
# ---------------------------------------------------------------------------------------------

#: Chunks of at most this many epochs are compiled with
#: :data:`_QUICK_OPTIONS` [N-50].
_QUICK_ROWS = 64
#: XLA options of the small chunks' programs: LLVM's optimisation passes off.  XLA's CPU
#: compile of these programs is almost all LLVM code generation of their ~100-200 distinct
#: small kernels; without the passes it takes ~40-50 % less CPU time and the programs run
#: ~2-3x slower: under a millisecond on a chunk of <= 64 epochs, against seconds of
#: compilation on every first run [N-50].  Larger chunks keep XLA's defaults.
_QUICK_OPTIONS = {"xla_backend_optimization_level": 0}


def _jit(fn=None, *, static_argnames=()):
    """``jax.jit`` of ``fn`` with two builds chosen by the leading size of its first argument:
    :data:`_QUICK_OPTIONS` for at most :data:`_QUICK_ROWS` rows, XLA's defaults above [N-50].

    The two builds agree to round-off (positions to ~1e-9 relative; [N-50]).
    """
    if fn is None:
        return partial(_jit, static_argnames=static_argnames)
    fast = jax.jit(fn, static_argnames=static_argnames)
    quick = jax.jit(fn, static_argnames=static_argnames, compiler_options=_QUICK_OPTIONS)

    def run(first, *args, **kw):
        return (quick if first.shape[0] <= _QUICK_ROWS else fast)(first, *args, **kw)

    run.__doc__, run.__name__, run.__wrapped__ = fn.__doc__, fn.__name__, fn
    return run


@_jit(static_argnames=("method", "stop", "fallback_step"))
def _run_gaussian(y, spec, cov, theta0, *, method, stop, fallback_step):
    return jax.vmap(lambda yy, ss, nn, t0: st.solve(
        yy, ss, GaussianNoise(nn), t0, method=method, stop=stop, fallback_step=fallback_step
    ))(y, spec, cov, theta0)


@_jit
def _run_looks_gaussian(y, spec, noise, theta0):
    """Whether each epoch's residuals at ``theta0`` look Gaussian under the model [N-39]."""
    return jax.vmap(st.looks_gaussian)(y, spec, noise, theta0)


@_jit(static_argnames=("stop",))
def _run_ml_local(y, spec, noise, theta0, active, *, stop):
    """One Newton solve per epoch from ``theta0`` (a work queue of ``_POOL`` slots)."""
    return st.solve_batch(y, spec, noise, theta0, method="ml", stop=stop, tail=_TAIL,
                          pool=_POOL, active=active)


@_jit(static_argnames=("stop", "num_grid", "num_best"))
def _run_ml_search(y, spec, noise, theta0, active, *, stop, num_grid, num_best):
    """Multi-start ML from the grid search of every epoch."""
    starts = jax.vmap(lambda yy, ss, nn, t0: st.grid_starts(
        yy, ss, nn, t0, num_grid=num_grid, num_best=num_best))(y, spec, noise, theta0)
    return st.maximum_likelihood_batch(y, spec, noise, starts, stop=stop, tail=_TAIL,
                                       pool=_POOL, active=active)


@_jit(static_argnames=("stop",))
def _run_ml_refine(y, spec, noise, theta0, active, *, stop):
    """Multi-start ML from ``theta0`` and the two best LOS-hypothesis starts; lowest J kept."""
    starts = jnp.concatenate([theta0[:, None], jax.vmap(st.subset_starts)(
        y, spec, noise, theta0)], axis=1)
    active = active[:, None] & jax.vmap(st.distinct_starts)(starts)
    return st.maximum_likelihood_batch(y, spec, noise, starts, stop=stop, tail=_TAIL,
                                       pool=_POOL, active=active)


def _robust_ml(y, spec, noise, theta0, *, stop, ml_grid, ml_search):
    """Robust ML (3.2a) of every epoch; the start search only where it is needed [N-39].

    ``ml_search="auto"``: the epochs whose Gauss-Newton residuals pass
    :func:`toapos.inference.snapshot.looks_gaussian` (LOS-like) get one Newton solve from their
    GN estimate; the others -- and the LOS-like ones whose solve did not converge -- get solves
    from the GN estimate and the two best LOS-hypothesis starts
    (:func:`toapos.inference.snapshot.subset_starts`: the fits with 0, 1 or 2 rows left out),
    and keep the lowest objective.  The two groups are solved apart, each as compacted work
    queues (:func:`~toapos.inference.snapshot.solve_batch` with ``pool`` slots): no epoch waits
    for another.  ``"all"``: the exhaustive solve of every epoch
    (:func:`~toapos.inference.snapshot.grid_starts` multi-start, ``ml_grid``); ``"none"``: the
    local solve only.  Chunks of fixed size (their padding inactive) keep memory flat and one
    compilation per chunk shape.
    """
    num = y.shape[0]
    everything = (y, spec, noise, theta0)
    if ml_search == "all":
        return _batched(_run_ml_search, everything, num, size=_SEARCH_CHUNK, active=True,
                        stop=stop, num_grid=ml_grid[0], num_best=ml_grid[1])
    if ml_search == "none":
        return _batched(_run_ml_local, everything, num, size=_QUEUE, active=True, stop=stop)
    gauss = _batched(_run_looks_gaussian, everything, num, size=_QUEUE)
    pick = lambda idx: jax.tree.map(lambda a: np.asarray(a)[idx], everything)  # noqa: E731
    los, out = np.flatnonzero(gauss), None
    if los.size:
        res = _batched(_run_ml_local, pick(los), los.size, size=_QUEUE, active=True, stop=stop)
        out = _scatter_rows(out, num, los, res)
    search = np.sort(np.concatenate([np.flatnonzero(~gauss), los[~out.converged[los]]])
                     if los.size else np.flatnonzero(~gauss))
    if search.size:
        res = _batched(_run_ml_refine, pick(search), search.size, size=_QUEUE // 4,
                       active=True, stop=stop)
        out = _scatter_rows(out, num, search, res)
    return out


def _scatter_rows(out, num, idx, res):
    """``out`` (or a new result of ``num`` rows) with rows ``idx`` set from ``res``."""
    if out is None:
        out = jax.tree.map(lambda a: np.zeros((num,) + a.shape[1:], a.dtype), res)
    return jax.tree.map(lambda a, b: _scatter(a, idx, b), out, res)


def _scatter(a, idx, b):
    a = np.array(a)
    a[idx] = b
    return a


@_jit(static_argnames=("weights",))
def _run_wls(y, spec, cov, sig_range, sig_aoa, *, weights):
    """Per-epoch WLS: ranges (toa, tof/2) if possible, else TDOA, else AOA; plus the centroid."""

    def one(yy, ss, cc, sig_range, sig_aoa):
        rng_rows = ss.mask & ((ss.kind == mm.TOA) | (ss.kind == mm.TOF))
        ranges = jnp.where(ss.kind == mm.TOF, 0.5 * yy, yy)
        r_toa = st.wls_toa(ranges, ss.station, sig_range, rng_rows, weights=weights)
        t_rows = ss.mask & (ss.kind == mm.TDOA)
        ref = ss.ref_station[jnp.argmax(t_rows)]
        r_tdoa = st.wls_tdoa(yy, ss.station, ref, cc, t_rows, weights=weights)
        a_rows = ss.mask & (ss.kind == mm.AOA)
        r_aoa = st.wls_aoa(yy, ss.station, sig_aoa, a_rows, weights=weights)
        pick = jnp.where(r_toa.converged, 0, jnp.where(r_tdoa.converged, 1, 2))
        return jax.tree.map(lambda a, b, c: jnp.stack([a, b, c])[pick], r_toa, r_tdoa, r_aoa)

    return jax.vmap(one)(y, spec, cov, sig_range, sig_aoa)


def _centroid(spec):
    w = np.asarray(spec.mask, float)
    st_xy = np.asarray(spec.station)
    return np.sum(w[..., None] * st_xy, axis=-2) / np.maximum(w.sum(-1), 1.0)[..., None]


def _chunks(num, size):
    for a in range(0, num, size):
        yield a, min(a + size, num)


def _pad_batch(tree, a, b, size):
    """Slice [a, b) of every leaf and pad (by repeating the first row) to ``size`` rows.

    On the host (NumPy): eager JAX slicing and concatenation would compile a small program per
    leaf and chunk shape (dozens per call, a large share of a short run's compile time).
    """

    def f(x):
        x = np.asarray(x)[a:b]
        if x.shape[0] < size:
            x = np.concatenate([x, np.repeat(x[:1], size - x.shape[0], axis=0)])
        return x

    return jax.tree.map(f, tree)


def _batched(fn, trees, num, size=_CHUNK, active=False, **kw):
    """``fn`` on chunks of a power-of-two size (at least 16; logs of similar length share one
    compilation), padded by repeating a row; with ``active`` ``fn`` also gets the ``(size,)``
    mask of the real rows (its padding costs nothing)."""
    size = min(size, max(16, 1 << (num - 1).bit_length()))
    parts = []
    for a, b in _chunks(num, size):
        extra = (np.arange(size) < b - a,) if active else ()
        res = fn(*[_pad_batch(t, a, b, size) for t in trees], *extra, **kw)
        parts.append(jax.tree.map(lambda x, n=b - a: np.asarray(x)[:n], res))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def checked_sigma(sigma: dict | None) -> dict:
    """:data:`DEFAULT_SIGMA` overridden by ``sigma`` (checked: known kinds, positive stds)."""
    sig = dict(DEFAULT_SIGMA)
    for k, v in (sigma or {}).items():
        if k not in sig:
            raise InputError(f"sigma for unknown kind {k!r}")
        if not (float(v) > 0 and math.isfinite(float(v))):
            raise InputError(f"sigma of {k} must be a positive number, got {v!r}")
        sig[k] = float(v)
    return sig


def estimate(ep: Epochs, *, estimator: str = "gn", model: dict | None = None,
             sigma: dict | None = None, weights: str = "thesis", max_iter: int | None = None,
             fallback_step: float | None = 0.125, ml_grid: tuple[int, int] = (31, 6),
             ml_search: str = "auto", theta0=None, group_by: str | None = None) -> st.StaticResult:
    """The estimator of :func:`locate` on every epoch of ``ep`` (options as there, checked).

    ``model`` is a :func:`load_error_model` dict (``ml`` only; per station with ``group_by``
    ``"station"``/``"cell"`` [N-41]); ``sigma`` the full per-kind table (:func:`checked_sigma`);
    ``theta0`` ``(E, 2)`` [m] replaces the WLS/GN start of
    robust ML (e.g. the previous positions of a self-calibration).  Returns the batched
    :class:`~toapos.inference.snapshot.StaticResult` (NumPy arrays, leading axis E).
    """
    sig = dict(DEFAULT_SIGMA) if sigma is None else sigma
    num_e = len(ep.time_s)
    y = jnp.asarray(ep.y)
    cov = _gaussian_cov(ep.spec, sig, len(ep.station_ids))
    stop = st.StopRule(max_iter=max_iter or (500 if estimator == "sd" else 50))
    kind = np.asarray(ep.spec.kind)
    sig_range = jnp.asarray(np.where(kind == mm.TOF, 0.5 * sig["tof"], sig["toa"]))
    sig_aoa = jnp.full(kind.shape, sig["aoa"])
    if estimator == "ml" and model is not None and theta0 is not None:
        start = np.asarray(theta0)
    else:
        wls = _batched(_run_wls, (y, ep.spec, cov, sig_range, sig_aoa), num_e, weights=weights)
        if estimator == "wls":
            return wls
        start = np.where(wls.converged[:, None], wls.theta, np.asarray(_centroid(ep.spec)))
        if not (estimator == "ml" and model is not None):
            return _batched(_run_gaussian, (y, ep.spec, cov, jnp.asarray(start)), num_e,
                            method=estimator, stop=stop, fallback_step=fallback_step)
        gn = _batched(_run_gaussian, (y, ep.spec, cov, jnp.asarray(start)), num_e, method="gn",
                      stop=stop, fallback_step=fallback_step)
        start = np.where(gn.converged[:, None], gn.theta, start)
    table, idx = row_densities(ep, model, sig, group_by)
    noise = row_noise(table, idx)
    return _robust_ml(y, ep.spec, noise, jnp.asarray(start), stop=stop, ml_grid=ml_grid,
                      ml_search=ml_search)


def locate(
    measurements: pd.DataFrame | FieldLog,
    stations: pd.DataFrame | None = None,
    *,
    estimator: str = "gn",
    error_model=None,
    group_by: str | None = None,
    kinds=None,
    sigma: dict | None = None,
    rss_model: dict | None = None,
    weights: str = "thesis",
    max_iter: int | None = None,
    fallback_step: float | None = 0.125,
    ml_grid: tuple[int, int] = (31, 6),
    ml_search: str = "auto",
) -> pd.DataFrame:
    """Per-epoch snapshot positions from field-log tables (docs/interfaces.md, "Python API").

    Args:
        measurements: normalised measurement table (:func:`toapos.io.read_log`) or a FieldLog.
        stations: the stations table (from the FieldLog when omitted).
        estimator: ``wls`` (2.10-2.12), ``sd`` (3.5), ``gn`` (3.6), ``dgn`` (3.7) or ``ml``
            (3.2a; with ``error_model`` the robust mixture likelihood, else Gaussian).
        error_model: fit.json or fits.parquet path, its dict or a fitted mixture (module
            docstring); ``ml`` only.
        group_by: ``"station"`` or ``"cell"`` (the same): the model is grouped by station id
            (one density per cell); None: by kind or role, or not grouped.
        kinds: kinds to use (default: see the module docstring).
        sigma: per-kind error std overriding :data:`DEFAULT_SIGMA`.
        rss_model: path-loss model for rss rows (``p0`` dBm, ``eta``, ``d0`` m).
        weights: WLS weighting [A-3] (``thesis``, ``identity``, ``propagated``).
        max_iter: iteration cap (default 50; 500 for ``sd``).
        fallback_step: damped-GN step when no trial step decreases J [A-5] (None: stop).
        ml_grid: ``(num_grid, num_best)`` of the grid search that multi-starts robust ML
            (:func:`toapos.inference.snapshot.grid_starts`).
        ml_search: which epochs robust ML start-searches [N-39]: ``auto`` (those whose
            Gauss-Newton residuals do not look Gaussian under the model's core components, or
            whose local solve fails), ``all`` (every epoch: the exhaustive solve) or ``none``.

    Returns:
        DataFrame, one row per epoch: ``ue, time_s, x_m, y_m, cov_xx, cov_xy, cov_yy, converged,
        status, iterations, num_measurements`` and, with ground truth, ``true_x_m, true_y_m,
        error_m`` (horizontal error [m]).  With ``group_by``, ``attrs["unmodelled_stations"]``
        ``(station ids, rows)`` names the stations that had no density.  ``status`` is ``ok`` or
        why the epoch could not be positioned (``too_few``, ``collinear``, ``singular``,
        ``max_iter``, ``diverged``; see :mod:`toapos.inference.snapshot`); x_m/y_m of such rows
        are the last iterate and must not be used as positions.

    Raises:
        InputError: an unknown estimator, an error model with another estimator than ``ml``, a
            bad error model, or bad tables (see :func:`epochs_from_log`).
    """
    if estimator not in ESTIMATORS:
        raise InputError(f"unknown estimator {estimator!r}; expected one of "
                         f"{', '.join(ESTIMATORS)}")
    if error_model is not None and estimator != "ml":
        raise InputError(f"an error model needs --estimator ml (got {estimator})")
    if group_by is not None and error_model is None:
        raise InputError("--group-by goes with --error-model (a model per station)")
    if weights not in ("thesis", "identity", "propagated"):
        raise InputError(f"weights must be thesis, identity or propagated, got {weights!r}")
    if ml_search not in ("auto", "all", "none"):
        raise InputError(f"ml_search must be auto, all or none, got {ml_search!r}")
    sig = checked_sigma(sigma)
    model = load_error_model(error_model) if error_model is not None else None
    if model is not None and group_by is None:
        check_groups(model)
    ep = epochs_from_log(measurements, stations, kinds=kinds, rss_model=rss_model)
    if model is not None and group_by is not None:
        check_groups(model, group_by, ep.station_ids)
    res = estimate(ep, estimator=estimator, model=model, sigma=sig, weights=weights,
                   max_iter=max_iter, fallback_step=fallback_step, ml_grid=ml_grid,
                   ml_search=ml_search, group_by=group_by)

    out = pd.DataFrame({
        "ue": pd.Series(ep.ue.astype(str), dtype=str),
        "time_s": ep.time_s,
        "x_m": res.theta[:, 0],
        "y_m": res.theta[:, 1],
        "cov_xx": res.cov[:, 0, 0],
        "cov_xy": res.cov[:, 0, 1],
        "cov_yy": res.cov[:, 1, 1],
        "converged": np.asarray(res.converged, bool),
        "status": pd.Series([st.STATUS_NAMES[int(s)] for s in res.status], dtype=str),
        "iterations": np.asarray(res.iterations, np.int64),
        "num_measurements": np.asarray(ep.num_measurements, np.int64),
    })
    if np.isfinite(ep.truth).all(axis=1).any():
        out["true_x_m"] = ep.truth[:, 0]
        out["true_y_m"] = ep.truth[:, 1]
        out["error_m"] = np.hypot(res.theta[:, 0] - ep.truth[:, 0],
                                  res.theta[:, 1] - ep.truth[:, 1])
    if model is not None and group_by is not None:
        out.attrs["unmodelled_stations"] = unmodelled_stations(ep, model)
    return out


def gauss_newton_fixes(ep: Epochs, cov, *, max_iter: int = 50) -> st.StaticResult:
    """Per-epoch Gauss-Newton snapshot fixes of :class:`Epochs` under a given row covariance.

    The Gaussian path of :func:`locate` (WLS start, else the centroid; GN (3.6)) with the
    covariance given per epoch instead of built from per-kind sigmas: used by ``toapos.track``
    to start its filters from the data and to re-seed them.

    Args:
        ep: the epochs.
        cov: ``(E, M, M)`` row covariances [row units^2] (padding rows: identity).
        max_iter: GN iteration cap.

    Returns:
        :class:`~toapos.inference.snapshot.StaticResult` with NumPy leaves of leading axis E.
    """
    num_e = len(ep.time_s)
    y = np.asarray(ep.y)
    cov = np.asarray(cov)
    sd = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))
    kind = np.asarray(ep.spec.kind)
    sig_range = np.where(kind == mm.TOF, 0.5 * sd, sd)
    wls = _batched(_run_wls, (y, ep.spec, cov, sig_range, sd), num_e, weights="thesis")
    theta0 = np.where(wls.converged[:, None], wls.theta, _centroid(ep.spec))
    return _batched(_run_gaussian, (y, ep.spec, cov, theta0), num_e, method="gn",
                    stop=st.StopRule(max_iter=max_iter), fallback_step=0.125)
