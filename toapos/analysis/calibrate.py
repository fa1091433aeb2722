"""``toapos.calibrate``: error mixtures from a field log without ground truth (self-calibration).

The thesis's stated next step (Ch. 7.4): estimate the error density and the positions jointly.
:func:`calibrate` alternates

1. positions: robust ML (3.2a) of every usable epoch under the current density (the machinery of
   :func:`toapos.analysis.locate.estimate`: per-row densities of
   :mod:`toapos.analysis.error_models`, one Newton solve from the previous position, the start
   search where the residuals do not look Gaussian [N-39]); the first round starts from
   Gauss-Newton with the default per-kind sigmas;
2. density: a K-component mixture fit (:func:`toapos.fit_mixture`, EM, with per-row weights) per
   group on the residuals e_m = y_m - h_m(theta_hat), corrected for what the positions absorb
   [N-40]: each residual is divided by sqrt(1 - l_m), l_m the leverage of row m in the robust fit,

       l_m = w_m H_m (H^T W H)^-1 H_m^T,   W = diag(w),   w_m = max(0, -d^2/de^2 log p_m(e_m)),

   (H the Jacobian at theta_hat; round 0: w_m = 1 / sigma_m^2).  A least-squares fit of the two
   coordinates leaves each row only 1 - l_m of its error variance (the l_m sum to 2 over an
   epoch: the incidental-parameter bias of joint ML, which shrinks a fitted LOS component by
   (n - 2) / n); dividing by sqrt(1 - l_m) restores it.  Rows the robust fit ignores (NLOS tails,
   w_m ~ 0) keep their residual.  Rows with l_m > 0.95 carry almost no information about their own
   error and get weight 0;

until the objective -- the mean -log p per fitted row of the corrected residuals under the density
fitted to them -- improves by less than ``tol`` nats; the best round is kept.

Usable epochs have more measurements than the 2 unknowns of the position and a geometry that
determines it; the others are skipped (counted in :attr:`Calibration.num_usable`).

Groups: none (one density fitted on the toa rows, read by ``locate`` as a one-way link density;
tof/tdoa rows then use its exact round-trip/difference), ``role`` (the toa rows of the serving
and of the neighbour stations) or ``kind`` (each kind's own rows).  The result is a fit.json
record that ``locate``/``track --error-model`` read unchanged.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from toapos.analysis.error_models import row_densities, row_noise
from toapos.analysis.locate import Epochs, checked_sigma, epochs_from_log, estimate
from toapos.inference import snapshot as st
from toapos.inference.mixture_fit import fit_mixture, fit_record
from toapos.io import FieldLog, InputError
from toapos.models import measurements as mm
from toapos.models.noise import mixture_log_prob_derivatives_1d

__all__ = ["Calibration", "calibrate"]

#: Rows whose leverage exceeds this get weight 0 in the mixture fit [N-40].
MAX_LEVERAGE = 0.95


class Calibration(NamedTuple):
    """Result of :func:`calibrate`.

    Attributes:
        model: the fit.json record (``{"groups": {...}}`` with a ``group_by``), the round with the
            lowest objective.
        positions: one row per epoch: ``ue, time_s, x_m, y_m, converged, status, usable,
            num_measurements`` (the robust ML positions under ``model``).
        objective: mean -log p per fitted row after each round [nats] (round 0 = the fit on the
            Gauss-Newton residuals).
        num_epochs: epochs in the log; num_usable: epochs used.
        num_rows: fitted rows per group.
        converged: the objective stopped improving before ``max_rounds``.
    """

    model: dict
    positions: pd.DataFrame
    objective: list[float]
    num_epochs: int
    num_usable: int
    num_rows: dict[str, int]
    converged: bool


def _row_groups(ep: Epochs, group_by: str | None) -> np.ndarray:
    """``(E, M)`` object array: the group of every row (None for rows not fitted)."""
    kind = np.asarray(ep.spec.kind)
    mask = np.asarray(ep.spec.mask)
    out = np.full(kind.shape, None, dtype=object)
    if group_by is None:
        out[mask & (kind == mm.TOA)] = "all"
    elif group_by == "role":
        toa = mask & (kind == mm.TOA)
        out[toa & ep.serving_row] = "serving"
        out[toa & ~ep.serving_row] = "neighbour"
    else:
        for code, name in mm.KIND_NAMES.items():
            if name in ("toa", "tof", "tdoa", "aoa"):
                out[mask & (kind == code)] = name
    return out


@jax.jit
def _residual_leverage(y, spec, noise, theta):
    """Residuals, leverages l_m and log p_m of every row (batched over epochs) [N-40]."""

    def one(yy, ss, nn, th):
        e = mm.residual(yy, th, ss)
        h = mm.jacobian(th, ss)
        lp, _, d2 = mixture_log_prob_derivatives_1d(nn.params, e, nn.background)
        w = jnp.where(ss.mask, jnp.maximum(-d2, 0.0), 0.0)
        info = (h * w[:, None]).T @ h
        info = info + jnp.finfo(e.dtype).eps * jnp.trace(info) * jnp.eye(2)
        lev = w * jnp.einsum("mi,ij,mj->m", h, jnp.linalg.inv(info), h)
        return e, jnp.where(ss.mask, lev, 0.0), lp

    return jax.vmap(one)(y, spec, noise, theta)


def _gaussian_model(sig: dict) -> dict:
    """Round 0's density: every row Gaussian with its kind's sigma (kind groups)."""
    return {k: {"weights": np.ones(1), "means": np.zeros(1), "variances": np.array([v**2]),
                "outliers": (0.0, 0.0, 1.0)}
            for k, v in sig.items() if k in ("toa", "tof", "tdoa", "aoa")}


def _subset(ep: Epochs, sel: np.ndarray) -> Epochs:
    """The epochs ``sel`` (bool ``(E,)``) of ``ep``; station tables unchanged."""
    per_epoch = ("ue", "time_s", "y", "spec", "truth", "serving", "serving_row", "source_row",
                 "num_measurements")
    return ep._replace(**{f: jax.tree.map(lambda a: a[sel], getattr(ep, f)) for f in per_epoch})


def _load(record: dict) -> dict:
    from toapos.analysis.error_models import load_error_model

    return load_error_model(record)


def calibrate(
    measurements: pd.DataFrame | FieldLog,
    stations: pd.DataFrame | None = None,
    *,
    num_components: int,
    group_by: str | None = None,
    kinds=None,
    sigma: dict | None = None,
    seed: int = 0,
    max_rounds: int = 10,
    tol: float = 1e-3,
    progress=None,
) -> Calibration:
    """Fit the error mixtures of a log without ground truth (module docstring; [N-40]).

    Args:
        measurements, stations: the log (as :func:`toapos.locate`; truth columns are ignored).
        num_components: K Gaussian components per group.
        group_by: ``None``, ``"role"`` or ``"kind"``.
        kinds: kinds to use (default as :func:`toapos.locate`).
        sigma: per-kind Gaussian std of round 0 (default
            :data:`toapos.analysis.locate.DEFAULT_SIGMA`).
        seed: seed of the mixture fits.
        max_rounds: most position/density rounds after round 0.
        tol: stop when the objective improves by less than this [nats per row].
        progress: optional callable ``progress(round, objective)`` called after every round.

    Returns:
        :class:`Calibration`.

    Raises:
        InputError: bad options, no usable epoch (every epoch has at most 2 measurements or a
            degenerate geometry), a group with fewer usable rows than its mixture has
            parameters, or a fit that fails.
    """
    if group_by not in (None, "role", "kind"):
        raise InputError(f"--group-by must be role or kind, got {group_by!r}")
    if not (isinstance(num_components, int) and num_components >= 1):
        raise InputError(f"--components: expected a positive integer, found {num_components}")
    if max_rounds < 1:
        raise InputError(f"max_rounds must be at least 1, got {max_rounds}")
    sig = checked_sigma(sigma)
    if isinstance(measurements, FieldLog):
        stations = measurements.stations if stations is None else stations
        measurements = measurements.measurements
    measurements = measurements.drop(columns=["true_x_m", "true_y_m"], errors="ignore")
    ep = epochs_from_log(measurements, stations, kinds=kinds)
    num_e = len(ep.time_s)
    geo = np.asarray(jax.vmap(st.geometry_status)(ep.spec))
    usable = (np.asarray(ep.num_measurements) > 2) & (geo == st.OK)
    if not usable.any():
        most = int(np.max(ep.num_measurements))
        raise InputError(f"no usable epoch: calibration needs epochs with more measurements than "
                         f"the 2 unknowns of their position and stations not on one line (the "
                         f"log's epochs have at most {most} measurement(s))")
    groups = _row_groups(ep, group_by)
    groups[~usable] = None
    names = sorted({g for g in groups.ravel() if g is not None})
    if not names:
        what = {None: "toa rows (use --group-by kind for other kinds)", "role": "toa rows",
                "kind": "rows"}[group_by]
        raise InputError(f"no {what} in the usable epochs to fit")
    num_params = 3 * num_components - 1
    counts = {g: int(np.sum(groups == g)) for g in names}
    for g, n in counts.items():
        if n <= num_params:
            where = f"group {g}: " if group_by else ""
            raise InputError(f"{where}{n} usable rows cannot fit {num_components} components "
                             f"({num_params} parameters); use fewer --components")

    sub = _subset(ep, usable)
    y = jnp.asarray(sub.y)
    rows = groups[usable]

    def fit_round(theta, density_model):
        """Corrected residuals at ``theta`` -> (record, objective, per-group fits)."""
        table, idx = row_densities(sub, density_model, sig)
        e, lev, _ = _residual_leverage(y, sub.spec, row_noise(table, idx), jnp.asarray(theta))
        e, lev = np.asarray(e), np.asarray(lev)
        corrected = e / np.sqrt(np.clip(1.0 - lev, 1.0 - MAX_LEVERAGE, 1.0))
        weight = (lev <= MAX_LEVERAGE).astype(float)
        records, total, n = {}, 0.0, 0.0
        for g in names:
            sel = rows == g
            x, w = corrected[sel], weight[sel]
            if w.sum() <= num_params:
                raise InputError(f"{'group ' + g + ': ' if group_by else ''}only {int(w.sum())} "
                                 f"rows with leverage <= {MAX_LEVERAGE} to fit "
                                 f"{num_components} components")
            scale = 1.4826 * float(np.median(np.abs(x - np.median(x))))
            # floor: (1e-3 row units)^2 keeps a noise-free log fittable (residuals all ~0)
            reg = max(1e-6 * scale**2, 1e-6)
            try:
                fit = fit_mixture(x, num_components, method="em", seed=seed, weights=w,
                                  reg_covar=reg)
            except ValueError as err:
                raise InputError(f"cannot fit{' group ' + g if group_by else ''}: {err}") \
                    from None
            rec = fit_record(fit)
            records[g] = rec
            total += float(fit.log_likelihood)
            n += float(w.sum())
        record = {"groups": records} if group_by else records["all"]
        return record, -total / n

    # round 0: Gauss-Newton positions, Gaussian rows
    gn = estimate(sub, estimator="gn", sigma=sig)
    theta = np.asarray(gn.theta)
    record, obj = fit_round(theta, _gaussian_model(sig))
    objective = [obj]
    best = (obj, record, theta)
    if progress is not None:
        progress(0, obj)
    converged = False
    for r in range(1, max_rounds + 1):
        res = estimate(sub, estimator="ml", model=_load(record), sigma=sig, theta0=theta)
        theta = np.where(np.asarray(res.converged)[:, None], np.asarray(res.theta), theta)
        record, obj = fit_round(theta, _load(record))
        objective.append(obj)
        if progress is not None:
            progress(r, obj)
        improved = obj < best[0] - tol
        if obj < best[0]:
            best = (obj, record, theta)
        if not improved:
            converged = True
            break

    obj, record, _ = best
    final = estimate(ep, estimator="ml", model=_load(record), sigma=sig)
    positions = pd.DataFrame({
        "ue": pd.Series(ep.ue.astype(str), dtype=str),
        "time_s": ep.time_s,
        "x_m": final.theta[:, 0],
        "y_m": final.theta[:, 1],
        "converged": np.asarray(final.converged, bool),
        "status": pd.Series([st.STATUS_NAMES[int(s)] for s in final.status], dtype=str),
        "usable": usable,
        "num_measurements": np.asarray(ep.num_measurements, np.int64),
    })
    return Calibration(record, positions, objective, num_e, int(usable.sum()), counts, converged)
