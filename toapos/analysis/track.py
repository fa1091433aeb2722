"""``toapos.track``: tracking of field logs with the EKF or the two-station filter bank.

The field log (docs/field-logs.md) is turned into fixed-size, masked per-epoch arrays by
:func:`toapos.analysis.locate.epochs_from_log` (one epoch = one ``(ue, time_s)``; the same inputs as
``toapos.locate``), laid out per device, padded to the longest device, and handed to the pure JAX
filters, ``vmap``-ed over devices (no Python loop per device):

* ``method="ekf"``: the extended Kalman filter (Algorithm 2) with the CV model (3.22) on every
  station's measurements of each epoch.  By default the TOF to the serving station and the TOA to
  every station are used (the TDOAs of the campaign are differences of the same TOAs, so using
  both would count each link twice: ``kinds`` overrides this).

  - Without an error model: Gaussian errors, the covariance of each epoch from shared one-way
    link errors (``link_covariance``, eqs. 2.3-2.5, 5.3) and chi-square innovation gating
    ([N-5]) on by default.
  - With ``error_model`` (a fit.json path, its dict or a fitted mixture; the same model and
    groups as ``toapos locate --error-model``, :mod:`toapos.analysis.error_models`): the
    NLOS-aware EKF of :mod:`toapos.inference.nlos_kalman` -- every link's mixture component is a
    mode of a sticky Markov chain (eq. 3.23; stay probability ``nlos_stay``, leaving goes to the
    fitted weights), updated with the component-conditional likelihoods and merged by moments;
    the model's uniform outlier background is one more mode.  Rows are treated as independent
    given their modes (as ``locate`` does).

* ``method="filter-bank"``: the thesis's two-station fusion (Ch. 5): per epoch the serving TOF
  and one neighbour's TDOA against it (by default the neighbour whose pair gives the tightest
  solution, ``neighbour="geometry"`` [T-5]; ``"snr"``: the strongest), UT pseudo-measurements of
  both intersection solutions (Algorithm 3), the Kalman filter bank (Algorithm 4) and the delayed
  state selection at handovers (5.18).  An epoch with no TOF but a TOA to the serving station
  uses ``TOF = 2 TOA`` [A-26] (flagged in ``tof_from_toa``); an epoch with no usable pair is a
  prediction step.  With ``error_model`` the pair's error is the mixture of its links' component
  combinations [T-4], merged by moments per branch [T-6].

Start from the data [T-1]: the EKF starts at the first epoch's snapshot fix (Gauss-Newton on that
epoch, :func:`toapos.analysis.locate.gauss_newton_fixes`; P0 = the fix covariance plus
``p0_pos_std^2``, velocity 0 with ``p0_vel_std``); only when no epoch can be fixed does it start at
the first serving station.  The bank starts from both intersection solutions of its first usable
epoch (UT covariances, weight 1/2 each).  Both re-seed from the epoch's fix (the bank: both
solutions) after ``reseed_after`` consecutive epochs in which every hypothesis disagrees with the
data beyond the chi-square gate (status ``reseeded``).  Epochs without usable measurements are
predicted only (status ``predicted``).  ``smooth=True`` adds a Rauch-Tung-Striebel pass
(``x_smooth_m, y_smooth_m``; the bank: along the surviving branch).  Irregular epoch spacing is
handled by per-step CV matrices.
"""

from __future__ import annotations

import functools
import math
from functools import partial
from typing import NamedTuple

import numpy as np
import pandas as pd

from toapos.analysis.error_models import check_groups, load_error_model, row_densities
from toapos.analysis.locate import Epochs, epochs_from_log, gauss_newton_fixes
from toapos.io import FieldLog, InputError

__all__ = ["track", "TRACK_METHODS", "STATUS_NAMES"]

TRACK_METHODS = ("ekf", "filter-bank")
#: ``status`` column values: updated, predicted only (no usable row), re-seeded from the fix,
#: every row rejected by the Gaussian EKF's gate, waiting for the bank's first usable pair.
STATUS_NAMES = {0: "ok", 1: "predicted", 2: "reseeded", 3: "rejected", 4: "waiting"}
_TIMING = ("toa", "tof", "tdoa")
#: Stay probabilities tried by ``nlos_stay="auto"`` [T-2].
STAY_GRID = (0.1, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99)


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------


def _resolve_sigma(sigma, sigma_dl, sigma_ul) -> tuple[float, float]:
    """One-way downlink and uplink std [m] from ``sigma`` (per kind) or the two scalars.

    ``sigma={"toa": s}`` sets the downlink, ``"tof"`` the round trip (uplink = sqrt(tof^2 -
    dl^2)), ``"tdoa"`` a difference of two downlinks (dl = tdoa / sqrt 2) when ``toa`` is absent.
    """
    dl, ul = sigma_dl, sigma_ul
    if sigma:
        bad = set(sigma) - set(_TIMING)
        if bad:
            raise InputError(f"track: sigma for unknown or non-timing kind {sorted(bad)[0]!r}")
        for k, v in sigma.items():
            if not (math.isfinite(float(v)) and float(v) > 0):
                raise InputError(f"track: sigma of {k} must be a positive number, got {v!r}")
        if "toa" in sigma:
            dl = float(sigma["toa"])
        elif "tdoa" in sigma:
            dl = float(sigma["tdoa"]) / math.sqrt(2.0)
        if "tof" in sigma:
            dl_ = 8.0 if dl is None else dl
            tof = float(sigma["tof"])
            if tof <= dl_:
                raise InputError(f"track: sigma of tof ({tof:g} m, a round trip) must exceed "
                                 f"the one-way sigma ({dl_:g} m)")
            ul = math.sqrt(tof**2 - dl_**2)
    dl = 8.0 if dl is None else float(dl)
    ul = 8.0 if ul is None else float(ul)
    return dl, ul


def _tables(log_or_measurements, stations) -> tuple[pd.DataFrame, pd.DataFrame]:
    if isinstance(log_or_measurements, FieldLog):
        stations = log_or_measurements.stations if stations is None else stations
        log_or_measurements = log_or_measurements.measurements
    if stations is None:
        raise InputError("track: the stations table is needed (or pass a FieldLog)")
    m = log_or_measurements.copy()
    if "ref_station" not in m:
        m["ref_station"] = ""
    for col in ("station", "ref_station", "ue"):
        if col in m:
            m[col] = m[col].fillna("").astype(str)
    if "ue" not in m:
        m["ue"] = "0"
    return m, stations


class _Devices(NamedTuple):
    """Per-device layout of the epochs: device d has ``length[d]`` grid epochs ``times[d, :]``.

    ``epoch[d, k]`` is the index of grid epoch k in the :class:`Epochs` arrays (-1: the epoch has
    no row of the used kinds; padding beyond ``length`` is -1 as well).
    """

    ue: np.ndarray
    times: np.ndarray
    length: np.ndarray
    epoch: np.ndarray


def _devices(m: pd.DataFrame, ep: Epochs) -> _Devices:
    """Every (ue, time_s) of the full table is a grid epoch, whichever kinds are used."""
    grid = m[["ue", "time_s"]].drop_duplicates().sort_values(["ue", "time_s"], kind="stable")
    ues, start, length = np.unique(grid["ue"].to_numpy(str), return_index=True,
                                   return_counts=True)
    short = ues[length < 2]
    if short.size:
        raise InputError(f"track: device {str(short[0])!r} has fewer than 2 epochs")
    T = _bucket(int(length.max()))
    times = np.zeros((len(ues), T))
    epoch = -np.ones((len(ues), T), np.int64)
    lookup = {(str(u), float(t)): i for i, (u, t) in enumerate(zip(ep.ue, ep.time_s,
                                                                   strict=True))}
    tgrid = grid["time_s"].to_numpy(float)
    ugrid = grid["ue"].to_numpy(str)
    for d in range(len(ues)):
        tt = tgrid[start[d]:start[d] + length[d]]
        # padding epochs continue the grid one second apart (prediction only, never output)
        times[d] = np.r_[tt, tt[-1] + np.arange(1, T - len(tt) + 1)]
        epoch[d, :len(tt)] = [lookup.get((ugrid[start[d]], float(t)), -1) for t in tt]
    # padding devices (no epochs, never output) up to a power of two: shared compilations
    U = 1 << (len(ues) - 1).bit_length()
    pad = U - len(ues)
    return _Devices(np.r_[ues, np.full(pad, "")], np.r_[times, np.tile(np.arange(T, dtype=float),
                    (pad, 1))], np.r_[length, np.zeros(pad, np.int64)],
                    np.r_[epoch, -np.ones((pad, T), np.int64)])


def _bucket(n: int) -> int:
    """Padded length: a power of two up to 256, then a multiple of 256 (shared compilations)."""
    return max(8, 1 << (n - 1).bit_length()) if n <= 256 else -(-n // 256) * 256


def _per_device(values: np.ndarray, dev: _Devices, fill) -> np.ndarray:
    """Gather per-epoch ``values (E, ...)`` into ``(U, T, ...)``; missing epochs get ``fill``."""
    out = values[np.clip(dev.epoch, 0, None)]
    missing = (dev.epoch < 0).reshape(dev.epoch.shape + (1,) * (values.ndim - 1))
    return np.where(missing, fill, out)


def _cv_matrices(times: np.ndarray, sigma_w: float):
    """Per-step CV ``F, Q`` ``(U, T, 4, 4)``: step k predicts from epoch k to epoch k + 1."""
    dt = np.diff(times, axis=-1, append=times[..., -1:] + 1.0)
    dt = np.where(dt > 0, dt, 1.0)
    F = np.broadcast_to(np.eye(4), dt.shape + (4, 4)).copy()
    F[..., 0, 2] = F[..., 1, 3] = dt
    q = sigma_w**2
    Q = np.zeros(dt.shape + (4, 4))
    for i in (0, 1):  # (5.10g): sigma_w^2 [T^2/2; T][T^2/2; T]^T per axis
        Q[..., i, i] = q * dt**4 / 4
        Q[..., i, i + 2] = Q[..., i + 2, i] = q * dt**3 / 2
        Q[..., i + 2, i + 2] = q * dt**2
    return F, Q


def _truth_per_device(ep: Epochs, m: pd.DataFrame, dev: _Devices) -> np.ndarray | None:
    if "true_x_m" not in m or m["true_x_m"].isna().all():
        return None
    t = (m.dropna(subset=["true_x_m", "true_y_m"])
         .groupby(["ue", "time_s"])[["true_x_m", "true_y_m"]].first())
    out = np.full(dev.epoch.shape + (2,), np.nan)
    for d, ue in enumerate(dev.ue):
        n = dev.length[d]
        idx = pd.MultiIndex.from_arrays([[str(ue)] * n, dev.times[d, :n]])
        out[d, :n] = t.reindex(idx).to_numpy(float)
    return out


def _serving_station(ep: Epochs, st_xy: np.ndarray) -> np.ndarray:
    """Position of each epoch's serving station ``(E, 2)`` (the centroid when unknown)."""
    serv = np.asarray(ep.serving)
    return np.where((serv >= 0)[:, None], st_xy[np.clip(serv, 0, None)], st_xy.mean(axis=0))


def _initial_states(fix, fix_cov, fix_ok, fallback, dev, p0_pos_std, p0_vel_std):
    """x0, P0 per device: the first grid epoch with a converged fix (else the fallback point)."""
    U, T = dev.epoch.shape
    x0 = np.zeros((U, 4))
    P0 = np.zeros((U, 4, 4))
    for d in range(U):
        ok = np.flatnonzero(fix_ok[d, :dev.length[d]])
        P0[d, 2, 2] = P0[d, 3, 3] = p0_vel_std**2
        if ok.size:
            k = ok[0]
            x0[d, :2] = fix[d, k]
            P0[d, :2, :2] = fix_cov[d, k] + p0_pos_std**2 * np.eye(2)
        else:
            first = np.flatnonzero(dev.epoch[d] >= 0)
            x0[d, :2] = fallback[d, first[0] if first.size else 0]
            P0[d, :2, :2] = p0_pos_std**2 * np.eye(2)
    return x0, P0


# ---------------------------------------------------------------------------------------------
# EKF
# ---------------------------------------------------------------------------------------------


def _ekf_kinds(m: pd.DataFrame, kinds):
    if kinds is None:
        present = set(m["kind"])
        return ("tof", "toa") if "toa" in present else ("tof", "tdoa", "toa")
    return tuple(kinds)


def _links(ep: Epochs, density: np.ndarray, dev: _Devices) -> tuple[np.ndarray, int]:
    """Link index per row, numbered per device: one link per (kind, station, ref, density)."""
    kind = np.asarray(ep.spec.kind)
    sid = np.asarray(ep.spec.station_id)
    rid = np.asarray(ep.spec.ref_id)
    mask = np.asarray(ep.spec.mask)
    dev_of = np.zeros(len(ep.time_s), np.int64)
    for d in range(len(dev.ue)):
        e = dev.epoch[d][dev.epoch[d] >= 0]
        dev_of[e] = d
    keys = np.stack([np.broadcast_to(dev_of[:, None], kind.shape), kind, sid, rid, density],
                    axis=-1)[mask]
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    first = np.searchsorted(uniq[:, 0], uniq[:, 0], side="left")
    local = np.arange(len(uniq)) - first
    link = np.zeros(kind.shape, np.int64)
    link[mask] = local[inv.reshape(-1)]
    num = int(local.max()) + 1 if len(local) else 1
    return link, num


def _mode_arrays(table, idx):
    """(E, M, C) log weights, means, variances and (E, M) log outlier density of the rows."""
    w = table.weights[idx]
    w0 = table.outlier_weight[idx]
    with np.errstate(divide="ignore"):
        logw = np.log(np.concatenate([w * (1.0 - w0)[..., None], w0[..., None]], axis=-1))
    means = np.concatenate([table.means[idx], np.zeros(idx.shape + (1,))], axis=-1)
    var = np.concatenate([table.variances[idx], np.ones(idx.shape + (1,))], axis=-1)
    width = np.maximum(table.outlier_high[idx] - table.outlier_low[idx], 1e-300)
    return logw, means, var, -np.log(width)


def _check_coverage(ep: Epochs, table, idx, mask, model) -> None:
    """Every used row must get its density from the model (no silent Gaussian fallback)."""
    from toapos.models import measurements as mm

    fallback = np.array([n.startswith("gauss-") for n in table.names])[idx] & mask
    if fallback.any():
        kind = np.asarray(ep.spec.kind)[fallback]
        kinds = sorted({mm.KIND_NAMES[int(k)] for k in kind})
        roles = set()
        if "toa" in kinds:
            roles = {"serving" if s else "neighbour" for s in ep.serving_row[fallback]}
        what = ", ".join(kinds) + (f" ({', '.join(sorted(roles))} role)" if roles else "")
        raise InputError(f"track: the error model (groups {', '.join(sorted(model))}) has no "
                         f"density for the {what} rows; fit those too or choose --kinds")


@functools.cache
def _ekf_programs(num_iter: int, gate_probability, gate, gate_max_misses, jitter: float):
    """The Gaussian EKF's compiled programs for these options, built once per process: the
    rows' link covariances and the filter over devices (a second ``track()`` of the same shapes
    and options compiles nothing; a new ``jax.jit(jax.vmap(closure))`` per call compiled both
    again)."""
    import jax
    import jax.numpy as jnp

    from toapos.inference.kalman import extended_kalman_filter
    from toapos.models import measurements as mm

    link_cov = jax.jit(jax.vmap(lambda sp, dl, ul: mm.link_covariance(
        sp, dl, ul, jnp.ones(sp.mask.shape[0]), jitter=jitter), in_axes=(0, None, None)))

    def run(x0_, P0_, dyn_, R_, y_, spec_, m_, g_):
        return extended_kalman_filter(
            x0_, P0_, dyn_, mm.predict, R_, y_, spec_, m_, num_iter=num_iter,
            gate_probability=gate_probability, gate=gate, gate_steps=g_,
            gate_max_misses=gate_max_misses)

    return link_cov, jax.jit(jax.vmap(run))


@functools.cache
def _smoother():
    """The RTS smoother over devices, compiled once per process."""
    import jax

    from toapos.inference.kalman import rts_smoother

    return jax.jit(jax.vmap(rts_smoother))


def _track_ekf(m, stations, dev, ep, sig_dl, sig_ul, model, opts) -> dict:
    import jax
    import jax.numpy as jnp

    from toapos.inference.nlos_kalman import LinkModes, nlos_ekf
    from toapos.models import measurements as mm
    from toapos.models.dynamics import LinearDynamics

    E, M = ep.y.shape
    S = len(ep.station_ids)
    mask = np.asarray(ep.spec.mask) & np.isfinite(ep.y)
    y = np.where(mask, ep.y, 0.0)
    spec = ep.spec._replace(mask=jnp.asarray(mask))
    ep = ep._replace(y=y, spec=spec)
    # one compiled program (run eagerly, each primitive of the covariance compiles alone)
    link_cov, ekf = _ekf_programs(opts["num_iter"], opts["gate_probability"], opts["gate"],
                                  opts["gate_max_misses"], opts["jitter"])
    R = np.asarray(link_cov(spec, jnp.asarray(np.full(S, sig_dl)),
                            jnp.asarray(np.full(S, sig_ul))))
    if model is not None:
        kind_sigma = {"toa": sig_dl, "tof": math.hypot(sig_dl, sig_ul),
                      "tdoa": math.sqrt(2.0) * sig_dl, "aoa": 0.05, "rss": 6.0}
        table, idx = row_densities(ep, model, kind_sigma)
        _check_coverage(ep, table, idx, mask, model)
        logw, mu, var, lout = _mode_arrays(table, idx)
        # fixes under the moment-matched row densities (mean-corrected values)
        w = np.exp(logw)
        mean = np.sum(w[..., :-1] * mu[..., :-1], -1) / np.maximum(w[..., :-1].sum(-1), 1e-300)
        second = np.sum(w[..., :-1] * (var[..., :-1] + mu[..., :-1] ** 2), -1) / np.maximum(
            w[..., :-1].sum(-1), 1e-300)
        fix_cov_rows = np.where(mask, second - mean**2, 1.0)
        fix_ep = ep._replace(y=np.where(mask, y - mean, 0.0))
        fix_R = np.eye(M)[None] * fix_cov_rows[:, :, None]
    else:
        fix_ep, fix_R = ep, R
    fx = gauss_newton_fixes(fix_ep, fix_R)
    fix = _per_device(np.asarray(fx.theta), dev, 0.0)
    fix_cov = _per_device(np.asarray(fx.cov), dev, np.eye(2))
    fix_ok = _per_device(np.asarray(fx.converged), dev, False) & (dev.epoch >= 0)
    fallback = _per_device(_serving_station(ep, np.asarray(ep.station_xy)), dev, 0.0)
    x0, P0 = _initial_states(fix, fix_cov, fix_ok, fallback, dev, opts["p0_pos_std"],
                             opts["p0_vel_std"])
    F, Q = _cv_matrices(dev.times, opts["sigma_w"])
    yd = _per_device(y, dev, 0.0)
    md = _per_device(mask, dev, False)
    specs = jax.tree.map(lambda a: jnp.asarray(_per_device(np.asarray(a), dev, 0)), spec)
    specs = specs._replace(mask=jnp.asarray(md))
    dyn = LinearDynamics(jnp.asarray(F), jnp.asarray(Q))
    if model is None:
        Rd = _per_device(R, dev, np.eye(M))
        T = dev.epoch.shape[1]
        gate_steps = jnp.broadcast_to(jnp.arange(T) >= opts["gate_warmup"], dev.epoch.shape)

        res = ekf(jnp.asarray(x0), jnp.asarray(P0), dyn, jnp.asarray(Rd), jnp.asarray(yd),
                  specs, jnp.asarray(md), gate_steps)
        acc = np.asarray(res.accepted)
        status = np.where(acc.any(-1), 0, np.where(md.any(-1), 3, 1))
        out = {"num_measurements": acc.sum(-1), "num_rejected": (md & ~acc).sum(-1)}
        breaks = np.zeros(dev.epoch.shape, bool)
    else:
        link, num_links = _links(ep, idx, dev)
        modes = LinkModes(*(jnp.asarray(_per_device(a, dev, f)) for a, f in (
            (link, 0), (logw, -np.inf), (mu, 0.0), (var, 1.0), (lout, 0.0))))
        reseed_after = int(opts["reseed_after"] or 0)

        def run(x0_, P0_, dyn_, y_, spec_, m_, modes_, fx_, fc_, fo_, stay):
            return nlos_ekf(x0_, P0_, dyn_, mm.predict, mm.residual, y_, spec_, m_, modes_,
                            num_links=num_links, stay=stay, fixes=fx_,
                            fix_covs=fc_, fix_valid=fo_, reseed_after=reseed_after)

        args = (jnp.asarray(x0), jnp.asarray(P0), dyn, jnp.asarray(yd), specs,
                jnp.asarray(md), modes, jnp.asarray(fix), jnp.asarray(fix_cov),
                jnp.asarray(fix_ok))
        if opts["nlos_stay"] == "auto":
            # the stay of each device that maximises its predictive log-likelihood [T-2]
            grid = jnp.asarray(STAY_GRID)
            lls = jax.jit(jax.vmap(lambda s, a: jax.vmap(partial(run, stay=s))(*a).log_likelihood,
                                   in_axes=(0, None)))(grid, args)
            chosen = np.asarray(grid)[np.argmax(np.asarray(lls), axis=0)]
        else:
            chosen = np.full(len(dev.ue), float(opts["nlos_stay"]))
        res = jax.jit(jax.vmap(run))(*args, stay=jnp.asarray(chosen))
        status = np.asarray(res.status)
        probs = np.asarray(res.mode_probs)
        # rows whose most probable mode is not the component with the smallest |mean|
        los_col = np.argmin(np.where(np.isfinite(_per_device(logw, dev, -np.inf)),
                                     np.abs(_per_device(mu, dev, 0.0)), np.inf), axis=-1)
        best = np.argmax(probs, axis=-1)
        out = {"num_measurements": md.sum(-1), "num_nlos": (md & (best != los_col)).sum(-1),
               "nlos_stay": np.broadcast_to(chosen[:, None], dev.epoch.shape)}
        breaks = status == 2
    result = {"mean": np.asarray(res.filtered_means), "cov": np.asarray(res.filtered_covs),
              "status": status, **out}
    if opts["smooth"]:
        sm = _smoother()(res.filtered_means, res.filtered_covs, res.predicted_means,
                         res.predicted_covs, jnp.asarray(F), jnp.asarray(breaks))
        result["smooth"] = np.asarray(sm.smoothed_means)
    return result


# ---------------------------------------------------------------------------------------------
# Filter bank
# ---------------------------------------------------------------------------------------------


def _station_table(stations: pd.DataFrame) -> tuple[dict[str, int], np.ndarray]:
    ids = [str(s) for s in stations["station"]]
    xy = stations[["x_m", "y_m"]].to_numpy(dtype=np.float64)
    return {s: i for i, s in enumerate(ids)}, xy


def _pairs(m: pd.DataFrame, sid: dict, dev: _Devices, score=None):
    """Per grid epoch: the serving TOF (or 2 x TOA) and the most favourable neighbour's TDOA.

    Returns ``(z (U, T, 2), serving (U, T), neighbour (U, T), from_toa (U, T))`` with -1 where
    an epoch has no usable pair.  Serving = the TOF station, else the station with the smallest
    TOA; neighbour = the TDOA against the serving station with the largest ``snr_db`` (without
    SNR the smallest TDOA), or, with ``score(z (n, 2), serving (n,), neighbour (n,)) -> (n,)``,
    the candidate with the smallest score.
    """
    key = ["ue", "time_s"]
    v = m[np.isfinite(m["value"].to_numpy(float))]
    tof = v[v["kind"] == "tof"].drop_duplicates(key)[key + ["station", "value"]]
    toa = v[v["kind"] == "toa"].sort_values("value", kind="stable").drop_duplicates(key)
    toa = toa[key + ["station", "value"]].assign(value=lambda d: 2.0 * d["value"])
    serv = pd.concat([tof.assign(from_toa=False), toa.assign(from_toa=True)])
    serv = serv.drop_duplicates(key, keep="first").rename(
        columns={"station": "serving", "value": "z1"})
    td = v[v["kind"] == "tdoa"].merge(serv[key + ["serving", "z1"]], on=key)
    td = td[(td["ref_station"] == td["serving"]) & (td["station"] != td["serving"])]
    if score is not None and len(td):
        s_of = td["serving"].map(sid).to_numpy(np.int64)
        n_of = td["station"].astype(str).map(sid).to_numpy(np.int64)
        zz = np.stack([td["z1"].to_numpy(float), td["value"].to_numpy(float)], axis=1)
        td = td.assign(_rank=np.asarray(score(zz, s_of, n_of)))
    elif "snr_db" in td and td["snr_db"].notna().any():
        td = td.assign(_rank=-td["snr_db"].fillna(-np.inf))
    else:
        td = td.assign(_rank=td["value"])
    td = td.sort_values("_rank", kind="stable").drop_duplicates(key)
    pairs = serv.merge(td[key + ["station", "value"]], on=key).rename(
        columns={"station": "neighbour", "value": "z2"})
    U, T = dev.epoch.shape
    z = np.zeros((U, T, 2))
    s_idx = -np.ones((U, T), np.int64)
    n_idx = -np.ones((U, T), np.int64)
    from_toa = np.zeros((U, T), bool)
    pos = {(str(u), float(tt)): (d, k) for d, u in enumerate(dev.ue)
           for k, tt in enumerate(dev.times[d, :dev.length[d]])}
    for row in pairs.itertuples(index=False):
        d, k = pos[(str(row.ue), float(row.time_s))]
        z[d, k] = (row.z1, row.z2)
        s_idx[d, k], n_idx[d, k] = sid[str(row.serving)], sid[str(row.neighbour)]
        from_toa[d, k] = row.from_toa
    bad = s_idx == n_idx
    s_idx[bad] = n_idx[bad] = -1
    return z, s_idx, n_idx, from_toa


def _with_background(density: dict) -> dict:
    """The uniform outlier background as one more, moment-matched Gaussian component [T-6]."""
    w0, a, b = density["outliers"]
    if w0 <= 0:
        return density
    return {"weights": np.r_[(1.0 - w0) * density["weights"], w0],
            "means": np.r_[density["means"], 0.5 * (a + b)],
            "variances": np.r_[density["variances"], (b - a) ** 2 / 12.0],
            "outliers": (0.0, 0.0, 1.0)}


def _pair_components(model, sig_dl, sig_ul):
    """Error combinations of a (TOF, TDOA) pair: log weights ``(C,)``, means ``(C, 2)``,
    covariances ``(C, 2, 2)`` [m, m^2].

    With one-way link densities (role groups or ungrouped) a combination is (serving
    component, neighbour component); the serving link's downlink and uplink share its component
    [T-4], so TOF error ~ N(2 mu_s, 2 v_s), TDOA error ~ N(mu_n - mu_s, v_n + v_s), covariance
    -v_s (the (5.3) structure per combination).  With kind groups (tof, tdoa) the two rows are
    independent: N(mu_tof, v_tof) x N(mu_tdoa, v_tdoa).  Without a model: one combination, zero
    mean, the covariance (5.3) of sigma_dl, sigma_ul.  A density's outlier background enters as
    one more component (:func:`_with_background`).
    """
    if model is None:
        R = np.array([[sig_dl**2 + sig_ul**2, -(sig_dl**2)], [-(sig_dl**2), 2.0 * sig_dl**2]])
        return np.zeros(1), np.zeros((1, 2)), R[None], 1
    if {"tof", "tdoa"} <= set(model):
        a, b = _with_background(model["tof"]), _with_background(model["tdoa"])
        w = np.outer(a["weights"], b["weights"]).ravel()
        mu = np.stack(np.broadcast_arrays(a["means"][:, None], b["means"][None, :]), -1)
        var = np.stack(np.broadcast_arrays(a["variances"][:, None], b["variances"][None, :]), -1)
        cov = np.zeros(var.shape[:2] + (2, 2))
        cov[..., 0, 0], cov[..., 1, 1] = var[..., 0], var[..., 1]
        return np.log(w), mu.reshape(-1, 2), cov.reshape(-1, 2, 2), len(a["weights"])
    sv = model.get("serving", model.get("all"))
    nb = model.get("neighbour", model.get("all"))
    if sv is None or nb is None:
        raise InputError(f"track: the filter bank needs densities for both roles (serving and "
                         f"neighbour), an ungrouped model, or tof and tdoa kind groups; the error "
                         f"model has groups {', '.join(sorted(model))}")
    sv, nb = _with_background(sv), _with_background(nb)
    ws, ms, vs = sv["weights"], sv["means"], sv["variances"]
    wn, mn, vn = nb["weights"], nb["means"], nb["variances"]
    w = np.outer(ws, wn).ravel()
    mu = np.stack([np.broadcast_to(2 * ms[:, None], (len(ws), len(wn))),
                   mn[None, :] - ms[:, None]], -1).reshape(-1, 2)
    cov = np.zeros((len(ws), len(wn), 2, 2))
    cov[..., 0, 0] = 2 * vs[:, None]
    cov[..., 0, 1] = cov[..., 1, 0] = -vs[:, None]
    cov[..., 1, 1] = vs[:, None] + vn[None, :]
    with np.errstate(divide="ignore"):
        return np.log(w), mu, cov.reshape(-1, 2, 2), len(ws)


def _moments(logw, mu, cov):
    """Mean ``(2,)`` and covariance ``(2, 2)`` of the pair-error mixture."""
    w = np.exp(logw)
    mbar = w @ mu
    d = mu - mbar
    return mbar, np.einsum("c,cij->ij", w, cov) + np.einsum("c,ci,cj->ij", w, d, d)


def _transition_table(logw, K_s, stay_delta, stay_comp):
    """The 8 distinct ``(2C, 2C)`` log transitions of the bank's modes (solution x combination).

    Index ``4 changed + 2 keep_s + keep_n``: the solution's transition is uniform where the pair
    changed, else sticky with ``stay_delta`` (None = uniform) [A-12]; a link keeps its component
    with ``stay_comp`` (leaving goes to the weights) while it is the same station in the same
    role (``keep_*``), else it starts afresh from the weights.
    """
    C = len(logw)
    K_n = C // K_s
    w = np.exp(logw).reshape(K_s, K_n)
    ws, wn = w.sum(1), w.sum(0)
    # the solution's part: filter_bank.transition_matrices for "pair kept" and "pair changed"
    from toapos.inference.filter_bank import transition_matrices

    sticky, uniform = np.exp(np.asarray(transition_matrices(np.array([False, True]),
                                                            stay_delta), dtype=float))
    comp = {(ks, kn): np.kron(stay_comp * np.eye(K_s) + (1 - stay_comp) * ws if ks else
                              np.broadcast_to(ws, (K_s, K_s)),
                              stay_comp * np.eye(K_n) + (1 - stay_comp) * wn if kn else
                              np.broadcast_to(wn, (K_n, K_n)))
            for ks in (0, 1) for kn in (0, 1)}
    table = np.stack([np.kron(uniform if ch else sticky, comp[ks, kn])
                      for ch in (0, 1) for ks in (0, 1) for kn in (0, 1)])
    with np.errstate(divide="ignore"):
        return np.log(table)


def _track_bank(m, stations, dev, sig_dl, sig_ul, model, opts) -> dict:
    import jax
    import jax.numpy as jnp

    from toapos.inference import filter_bank as fb
    from toapos.models.dynamics import LinearDynamics, position_selector

    sid, st_xy = _station_table(stations)
    if len(st_xy) < 2:
        raise InputError("track: filter-bank needs at least two stations")
    logw, cmu, ccov, K_s = _pair_components(model, sig_dl, sig_ul)
    mbar, Rbar = _moments(logw, cmu, ccov)
    lam = opts["ut_lambda"]
    score = None
    if opts["neighbour"] == "geometry":
        # the neighbour whose pair gives the tightest solution: trace of the UT covariance of
        # the moment-matched pseudo-measurement (both mirror images have the same) [T-5]
        ut = jax.jit(jax.vmap(lambda zz, s, n: jnp.trace(fb.pseudo_measurements(
            zz - jnp.asarray(mbar), jnp.asarray(Rbar), s, n, lam=lam)[1][0])))

        def score(zz, s_of, n_of):
            return np.asarray(ut(jnp.asarray(zz), jnp.asarray(st_xy[s_of]),
                                 jnp.asarray(st_xy[n_of])))

    z, s_idx, n_idx, from_toa = _pairs(m, sid, dev, score)
    valid = (s_idx >= 0) & (n_idx >= 0)
    U, T = valid.shape
    no_pair = ~valid.any(axis=1) & (dev.length > 0)
    if no_pair.any():
        raise InputError(f"track: filter-bank needs at least one epoch with a serving TOF (or "
                         f"TOA) and a TDOA against that station (device "
                         f"{str(dev.ue[np.argmax(no_pair)])!r} has none)")
    if opts["bank_components"] == "moments":
        logw, cmu, ccov, K_s = np.zeros(1), mbar[None], Rbar[None], 1
    C = len(logw)
    # every device starts at its first valid epoch (earlier epochs: no estimate yet)
    first = np.argmax(valid, axis=1)
    shift = lambda a: np.stack([np.roll(a[d], -first[d], axis=0) for d in range(U)])  # noqa: E731
    z_s, s_s, n_s, v_s = shift(z), shift(s_idx), shift(n_idx), shift(valid)
    v_s &= (np.arange(T)[None, :] < (dev.length - first)[:, None])
    # carry the last valid pair through invalid epochs (dummy but feasible geometry)
    last = np.maximum.accumulate(np.where(v_s, np.arange(T)[None, :], 0), axis=1)
    s_f = np.take_along_axis(s_s, last, axis=1)
    n_f = np.take_along_axis(n_s, last, axis=1)
    dummy = np.stack([2.0 * np.linalg.norm(st_xy[n_f] - st_xy[s_f], axis=-1),
                      np.zeros((U, T))], axis=-1)
    z_f = np.where(v_s[..., None], z_s, dummy)
    prev_s = np.concatenate([s_f[:, :1], s_f[:, :-1]], axis=1)
    prev_n = np.concatenate([n_f[:, :1], n_f[:, :-1]], axis=1)
    same = (np.minimum(s_f, n_f) == np.minimum(prev_s, prev_n)) & (
        np.maximum(s_f, n_f) == np.maximum(prev_s, prev_n))
    changed = ~same
    swap = same & (s_f != prev_s)
    changed[:, 0] = swap[:, 0] = False
    # the first valid step after the start: component memory starts from the weights
    second = np.zeros_like(v_s)
    later = v_s.copy()
    later[:, 0] = False
    has = later.any(axis=1)
    second[np.flatnonzero(has), np.argmax(later, axis=1)[has]] = True
    # "auto": the merged bank draws the combinations afresh each epoch, the pruned one keeps
    # them with 0.95 [T-6]
    comp_stay = ({"merged": 0.0}.get(opts["bank_components"], 0.95)
                 if opts["nlos_stay"] == "auto" else float(opts["nlos_stay"]))
    keep_s = (s_f == prev_s) & ~second & ~swap
    keep_n = (n_f == prev_n) & ~second & ~swap
    log_table = _transition_table(logw, K_s, opts["stay"], comp_stay)
    tr_index = (4 * changed + 2 * keep_s + keep_n).astype(np.int32)
    serving = jnp.asarray(st_xy[s_f])
    neighbour = jnp.asarray(st_xy[n_f])

    def pseudo(zz, s, n, mu, R):
        return fb.pseudo_measurements(zz - mu, R, s, n, lam=lam)

    per_comp = jax.vmap(pseudo, in_axes=(None, None, None, 0, 0))  # over combinations
    pm, pc, status = jax.jit(jax.vmap(jax.vmap(per_comp, in_axes=(0, 0, 0, None, None)),
                                      in_axes=(0, 0, 0, None, None)))(
        jnp.asarray(z_f), serving, neighbour, jnp.asarray(cmu), jnp.asarray(ccov))
    # (U, T, C, 2, p) -> modes s = d C + c
    pm = jnp.swapaxes(pm, 2, 3).reshape(U, T, 2 * C, 2)
    pc = jnp.swapaxes(pc, 2, 3).reshape(U, T, 2 * C, 2, 2)
    # log |det dg/dz| per mode from the Gauss relation Lambda = J R J^T [T-4]
    _, logdet_lam = np.linalg.slogdet(np.asarray(pc))
    _, logdet_r = np.linalg.slogdet(ccov)
    log_jac = jnp.asarray(0.5 * (logdet_lam - np.tile(logdet_r, 2)[None, None, :]))
    # the moment-matched solutions: start and re-seed
    sm, sc, _ = jax.jit(jax.vmap(jax.vmap(lambda zz, s, n: fb.pseudo_measurements(
        zz - jnp.asarray(mbar), jnp.asarray(Rbar), s, n, lam=lam))))(
        jnp.asarray(z_f), serving, neighbour)
    F, Q = _cv_matrices(np.stack([np.roll(dev.times[d], -first[d]) for d in range(U)]),
                        opts["sigma_w"])
    n = 4
    x0 = np.zeros((U, 2, n))
    P0 = np.zeros((U, 2, n, n))
    x0[:, :, :2] = np.asarray(sm[:, 0])
    P0[:, :, :2, :2] = np.asarray(sc[:, 0])
    P0[:, :, 2, 2] = P0[:, :, 3, 3] = opts["p0_vel_std"] ** 2
    # both solutions in the most probable combination of that epoch (the component memory is
    # reset at the next valid step anyway)
    init_modes = np.array([0, C])
    reseed_after = int(opts["reseed_after"] or 0)

    def run(x0_, P0_, F_, Q_, pm_, pc_, ti_, sw_, v_, sm_, sc_, lj_):
        return fb.filter_bank(
            x0_, P0_, LinearDynamics(F_, Q_), position_selector(4), pm_, pc_,
            jnp.asarray(log_table), sw_, v_, transition_index=ti_,
            num_branches=opts["num_branches"], num_components=C,
            initial_log_weights=jnp.log(jnp.array([0.5, 0.5])), initial_modes=init_modes,
            reseed_means=sm_, reseed_covs=sc_, reseed_after=reseed_after,
            pseudo_log_jacobians=lj_, keep_both=opts["num_branches"] % 2 == 0,
            merge_components=opts["bank_components"] == "merged" and C > 1)

    res = jax.jit(jax.vmap(run))(jnp.asarray(x0), jnp.asarray(P0), jnp.asarray(F),
                                 jnp.asarray(Q), pm, pc, jnp.asarray(tr_index),
                                 jnp.asarray(swap), jnp.asarray(v_s), sm, sc, log_jac)
    sel = jax.jit(jax.vmap(fb.select_states))(res, jnp.asarray(changed))
    alt_mean, alt_w = jax.jit(jax.vmap(fb.alternative))(res)
    out = {
        "mean": np.asarray(res.mmse_mean), "cov": np.asarray(res.mmse_cov),
        "sel": np.asarray(sel.mean), "sel_mode": np.asarray(sel.modes),
        "weight_best": np.exp(np.asarray(res.log_weights)).max(axis=-1),
        "alt": np.asarray(alt_mean), "weight_alt": np.asarray(alt_w),
        "num_measurements": np.where(v_s, 2, 0),
        "serving_idx": np.where(v_s, s_s, -1), "neighbour_idx": np.where(v_s, n_s, -1),
        "pair_changed": changed, "tof_from_toa": shift(from_toa) & v_s,
        "status": np.where(np.asarray(res.reseeded), 2, np.where(v_s, 0, 1)),
        "intersection_status": np.where(v_s, np.asarray(status)[:, :, 0], -1),
    }
    if opts["smooth"]:
        dyn = LinearDynamics(jnp.asarray(F), jnp.asarray(Q))
        _, smr = jax.jit(jax.vmap(fb.smooth_lineage))(res, dyn)
        out["smooth"] = np.asarray(smr.smoothed_means)
    # undo the shift; epochs before the start have no estimate (status "waiting")
    for key, val in out.items():
        rolled = np.stack([np.roll(val[d], first[d], axis=0) for d in range(U)])
        before = np.arange(T)[None, :] < first[:, None]
        if key == "status":
            rolled = np.where(before, 4, rolled)
        elif rolled.dtype.kind == "f":
            rolled = np.where(before.reshape(before.shape + (1,) * (rolled.ndim - 2)), np.nan,
                              rolled)
        elif key in ("serving_idx", "neighbour_idx", "intersection_status"):
            rolled = np.where(before, -1, rolled)
        elif rolled.dtype == bool:
            rolled = rolled & ~before
        out[key] = rolled
    names = list(sid)
    out["serving"] = np.array([[names[i] if i >= 0 else "" for i in r]
                               for r in out.pop("serving_idx")])
    out["neighbour"] = np.array([[names[i] if i >= 0 else "" for i in r]
                                 for r in out.pop("neighbour_idx")])
    return out


# ---------------------------------------------------------------------------------------------
# The public function
# ---------------------------------------------------------------------------------------------


def track(
    log_or_measurements: pd.DataFrame | FieldLog,
    stations: pd.DataFrame | None = None,
    *,
    method: str = "ekf",
    error_model=None,
    sigma: dict | None = None,
    sigma_dl: float | None = None,
    sigma_ul: float | None = None,
    sigma_w: float = 1.0,
    p0_pos_std: float = 10.0,
    p0_vel_std: float = 1.0,
    gate_probability: float | None = 0.99,
    gate: str = "vector",
    gate_warmup: int = 10,
    gate_max_misses: int | None = 1,
    kinds: tuple[str, ...] | None = None,
    num_iter: int = 1,
    jitter: float = 1e-6,
    num_branches: int = 2,
    ut_lambda: float = 1.0,
    stay: float | None = None,
    nlos_stay: float | str = "auto",
    reseed_after: int | None = 5,
    smooth: bool = False,
    bank_components: str = "merged",
    neighbour: str = "geometry",
) -> pd.DataFrame:
    """Track every device of a field log; one row per (ue, epoch).

    Args:
        log_or_measurements: a :class:`~toapos.io.FieldLog`, or the normalised measurement table
            (:func:`toapos.io.read_measurements`) with ``stations``.
        stations: the stations table (taken from the FieldLog when omitted).
        method: ``"ekf"`` or ``"filter-bank"`` (module docstring).
        error_model: a fit.json path, its dict, a fits.parquet path or a fitted mixture
            (``MixtureFit``): the NLOS-aware EKF, or the NLOS-aware bank (role or kind groups).
        sigma: per-kind Gaussian error std [m] (``toa`` one-way, ``tof`` round trip, ``tdoa``),
            as ``toapos.locate`` takes it; overrides ``sigma_dl``/``sigma_ul``.
        sigma_dl, sigma_ul: one-way downlink / uplink error std [m] (R of eqs. 5.3 / 2.3-2.5;
            default 8 each).
        sigma_w: CV process noise [m/s^2].
        p0_pos_std, p0_vel_std: initial standard deviations [m], [m/s] (the EKF adds the first
            fix's covariance to ``p0_pos_std^2``).
        gate_probability: Gaussian EKF chi-square gate probability ([N-5]); None = no gating.
        gate: ``"vector"`` (reject the epoch) or ``"component"`` (reject single rows).
        gate_warmup: epochs without gating at the start [N-5].
        gate_max_misses: after this many consecutive fully rejected epochs the next epoch is
            accepted whole (track-loss guard [N-5]); None = never.
        kinds: EKF measurement kinds (default: tof + toa, or everything when no toa).
        num_iter: Gaussian EKF linearisation passes (> 1: iterated EKF).
        jitter: diagonal regularisation of R [m^2].
        num_branches: filter-bank M.
        ut_lambda: UT λ.
        stay: filter-bank sticky transition probability of the intersection mode (None =
            uniform) [A-12].
        nlos_stay: probability that a link keeps its error component from one epoch to the
            next, in (0, 1), or ``"auto"``: the EKF takes per device the value of
            :data:`STAY_GRID` with the highest predictive log-likelihood [T-2]; the merged bank
            draws the components afresh each epoch [T-6].
        reseed_after: NLOS-aware EKF: consecutive epochs of fix/prediction disagreement before
            a re-seed from the fix (None or 0 = never) [T-1].
        bank_components: filter bank with an error model: ``"merged"`` (the component
            combinations of the (TOF, TDOA) pair merged by moments per branch, [T-6]),
            ``"moments"`` (one Gaussian with the pair mixture's mean and covariance) or
            ``"mixture"`` (every combination a mode of its own) [T-4].
        neighbour: filter bank: the neighbour of each epoch's pair, ``"snr"`` (the strongest,
            [A-26]) or ``"geometry"`` (the tightest two-station solution) [T-5].
        smooth: add the Rauch-Tung-Striebel smoothed positions ``x_smooth_m, y_smooth_m`` (EKF).

    Returns:
        DataFrame with ``ue, time_s, x_m, y_m, vx_mps, vy_mps, cov_xx, cov_xy, cov_yy,
        num_measurements, status`` (+ ``num_rejected`` for the Gaussian EKF, ``num_nlos`` for
        the NLOS-aware EKF: rows whose most probable component is not the one with the smallest
        |mean|; ``x_sel_m, y_sel_m, mode_sel, weight_best, serving, neighbour, pair_changed,
        tof_from_toa, intersection_status`` for the filter bank; ``x_smooth_m, y_smooth_m`` with
        ``smooth``) and, when the log has ground truth, ``true_x_m, true_y_m, error_m`` (+
        ``error_sel_m``, ``error_smooth_m``).

    Raises:
        InputError: a bad option value, an unusable error model, unknown stations, or a device
            with fewer than two epochs.
    """
    if method not in TRACK_METHODS:
        raise InputError(f"track: method must be one of {', '.join(TRACK_METHODS)}, got {method!r}")
    sig_dl, sig_ul = _resolve_sigma(sigma, sigma_dl, sigma_ul)
    for name, v in (("sigma_dl", sig_dl), ("sigma_ul", sig_ul), ("sigma_w", sigma_w),
                    ("p0_pos_std", p0_pos_std), ("p0_vel_std", p0_vel_std)):  # fmt: skip
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"track: {name} must be a positive number, got {v}")
    if neighbour not in ("snr", "geometry"):
        raise InputError(f"track: neighbour must be snr or geometry, got {neighbour!r}")
    if bank_components not in ("moments", "mixture", "merged"):
        raise InputError(f"track: bank_components must be moments, mixture or merged, got "
                         f"{bank_components!r}")
    if nlos_stay != "auto" and not (0.0 < float(nlos_stay) < 1.0):
        raise InputError(f"track: nlos_stay must be a probability in (0, 1) or 'auto', got "
                         f"{nlos_stay}")
    if kinds is not None and not set(kinds) <= set(_TIMING):
        raise InputError(f"track: kinds must be timing kinds (toa, tof, tdoa), got {kinds}")
    model = None
    if error_model is not None:
        model = load_error_model(error_model)
        check_groups(model)
    m, stations = _tables(log_or_measurements, stations)
    opts = dict(sigma_w=sigma_w, p0_pos_std=p0_pos_std, p0_vel_std=p0_vel_std,
                gate_probability=gate_probability, gate=gate, gate_warmup=gate_warmup,
                gate_max_misses=gate_max_misses, num_iter=num_iter, jitter=jitter,
                num_branches=num_branches, ut_lambda=ut_lambda, stay=stay,
                nlos_stay=nlos_stay, reseed_after=reseed_after, smooth=smooth,
                bank_components=bank_components, neighbour=neighbour)  # fmt: skip
    if method == "ekf":
        ep = epochs_from_log(m, stations, kinds=list(_ekf_kinds(m, kinds)))
        dev = _devices(m, ep)
        out = _track_ekf(m, stations, dev, ep, sig_dl, sig_ul, model, opts)
        truth = _truth_per_device(ep, m, dev)
        return _table(dev, out, truth, method)
    ep = epochs_from_log(m, stations, kinds=[k for k in _TIMING if k in set(m["kind"])])
    dev = _devices(m, ep)
    out = _track_bank(m, stations, dev, sig_dl, sig_ul, model, opts)
    truth = _truth_per_device(ep, m, dev)
    return _table(dev, out, truth, method)


def _table(dev: _Devices, out: dict, truth, method: str) -> pd.DataFrame:
    """Assemble the output table (valid grid epochs of every device, in device order)."""
    keep = np.arange(dev.epoch.shape[1])[None, :] < dev.length[:, None]
    mean, cov = out["mean"][keep], out["cov"][keep]
    df = pd.DataFrame({
        "ue": np.repeat(dev.ue.astype(str), dev.length),
        "time_s": dev.times[keep],
        "x_m": mean[:, 0], "y_m": mean[:, 1], "vx_mps": mean[:, 2], "vy_mps": mean[:, 3],
        "cov_xx": cov[:, 0, 0], "cov_xy": cov[:, 0, 1], "cov_yy": cov[:, 1, 1],
        "num_measurements": out["num_measurements"][keep].astype(np.int64),
        "status": [STATUS_NAMES[int(s)] for s in out["status"][keep]],
    })
    for col in ("num_rejected", "num_nlos", "nlos_stay"):
        if col in out:
            df[col] = out[col][keep] if col == "nlos_stay" else out[col][keep].astype(np.int64)
    if method != "ekf":
        df["x_sel_m"] = out["sel"][keep][:, 0]
        df["y_sel_m"] = out["sel"][keep][:, 1]
        df["mode_sel"] = out["sel_mode"][keep].astype(np.int64)
        df["weight_best"] = out["weight_best"][keep]
        df["serving"] = out["serving"][keep]
        df["neighbour"] = out["neighbour"][keep]
        df["pair_changed"] = out["pair_changed"][keep]
        df["tof_from_toa"] = out["tof_from_toa"][keep]
        df["intersection_status"] = out["intersection_status"][keep].astype(np.int64)
        df["x_alt_m"] = out["alt"][keep][:, 0]
        df["y_alt_m"] = out["alt"][keep][:, 1]
        df["weight_alt"] = out["weight_alt"][keep]
    if "smooth" in out:
        df["x_smooth_m"] = out["smooth"][keep][:, 0]
        df["y_smooth_m"] = out["smooth"][keep][:, 1]
    if truth is not None:
        tr = truth[keep]
        df["true_x_m"], df["true_y_m"] = tr[:, 0], tr[:, 1]
        df["error_m"] = np.hypot(df["x_m"] - tr[:, 0], df["y_m"] - tr[:, 1])
        if method != "ekf":
            df["error_sel_m"] = np.hypot(df["x_sel_m"] - tr[:, 0], df["y_sel_m"] - tr[:, 1])
        if "smooth" in out:
            df["error_smooth_m"] = np.hypot(df["x_smooth_m"] - tr[:, 0],
                                            df["y_smooth_m"] - tr[:, 1])
    return df
