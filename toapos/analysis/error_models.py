"""Error models for positioning and tracking: a fitted density -> one 1-D density per row.

``toapos locate --error-model`` and ``toapos track --error-model`` read the same thing: a fit.json
(written by ``toapos fit``), its dict, or a :class:`~toapos.inference.mixture_fit.MixtureFit`; a
hand-written model needs only ``dim`` (1), ``weights``, ``means`` and ``covariances``, optionally
``"outliers": {"weight", "low", "high"}`` (a uniform background, :mod:`toapos.models.noise`), and
may be grouped ``{"groups": {name: {...}}}`` by kind or by role -- or by station (a cell): the
``fits.parquet`` of ``toapos fit --group-by station``
(:func:`toapos.analysis.network.read_fits_table`) or a fit.json of such a fit, read with
``group_by="station"`` (``"cell"`` is the same: a cell is a station of the stations table).

Which density a row gets (:func:`row_densities`):

- grouped by kind (group names among toa/tof/tdoa/aoa): the rows of that kind, as they are
  (a kind group is a density of that kind's own errors, e.g. round-trip metres for tof);
- ungrouped: every toa row (the model is read as a one-way link error density);
- grouped by role (``serving``/``neighbour``, as in :func:`toapos.io.errors_from_log`): the toa
  rows of that role (one-way link densities);
- a tof row without a tof kind group: the round trip e_dl + e_ul with both links drawn
  independently from the serving-role (or ungrouped) density -- the exact self-convolution
  (:func:`toapos.models.noise.mixture_sum_1d`).  That the TOF shares e_dl with the serving TOA is
  ignored (rows are treated as independent);
- a tdoa row without its own kind group: the exact density of the difference e_j - e_ref of two
  independent link errors with the densities of the neighbour/serving roles (or the ungrouped
  density) (:func:`toapos.models.noise.mixture_difference_1d`); the correlation of TDOAs sharing
  a reference is ignored in this case;
- any other row: Gaussian with its kind's sigma (a one-component mixture).

Per-station models (``row_densities(..., group_by="station")``) [N-41]: each group is the one-way
link error density of that station (fit it to the toa errors of the cell, ``--where kind=toa``):

- a toa row: its station's density;
- a tof row: the round trip through its station, the exact self-convolution of that density;
- a tdoa row: the exact difference e_j - e_ref of its station's and its reference's densities;
- a row whose station (or, for a tdoa, either station) has no model -- not in the table, or
  listed as not fitted -- and any aoa/rss row: Gaussian with its kind's sigma.  Which stations
  fell back is reported (:func:`unmodelled_stations`), never silently.

Outlier backgrounds of combined rows (sums, differences) [N-35]: the combination of two links is
an outlier when either link is, so its weight is ``1 - (1 - w_a)(1 - w_b)``, and its range is the
range of the combined values (``[a_a + a_b, b_a + b_b]`` for a sum, ``[a_a - b_b, b_a - a_b]`` for a
difference).  The exact law (a uniform convolved with the other link's density) is flatter at the
edges; the background only has to be a tiny, wide density, so the box is enough.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from toapos.io import InputError
from toapos.models import measurements as mm
from toapos.models.noise import (
    MixtureNoise,
    MixtureParams,
    UniformBackground,
    mixture_difference_1d,
    mixture_sum_1d,
)

__all__ = ["ROLE_GROUPS", "KIND_GROUPS", "STATION_GROUPS", "RowDensities", "check_groups",
           "load_error_model", "row_densities", "row_noise", "unmodelled_stations"]

#: Group names that select rows by kind, and by role.
KIND_GROUPS = ("toa", "tof", "tdoa", "aoa")
ROLE_GROUPS = ("serving", "neighbour")
#: ``group_by`` values of a per-station (per-cell) model: the groups are station ids.
STATION_GROUPS = ("station", "cell")


class RowDensities(NamedTuple):
    """A table of distinct 1-D row densities, padded to K components (NumPy arrays).

    Attributes:
        weights: ``(D, K)`` Gaussian weights (summing to 1; padding components weigh 0).
        means: ``(D, K)`` [row units]; variances: ``(D, K)`` [row units^2] (padding 1).
        outlier_weight: ``(D,)`` w0 of the uniform background (0 = none).
        outlier_low, outlier_high: ``(D,)`` its range [row units].
        names: ``(D,)`` what each density is (group name, ``tof-round-trip``, ``tdoa-diff``,
            ``gauss-KIND``).
    """

    weights: np.ndarray
    means: np.ndarray
    variances: np.ndarray
    outlier_weight: np.ndarray
    outlier_low: np.ndarray
    outlier_high: np.ndarray
    names: tuple[str, ...]


def _record(error_model) -> tuple[Any, str | None]:
    """fit.json dict of a path, a dict or a fitted model object (``weights``/``means``/...)."""
    if isinstance(error_model, (str, Path)):
        source = str(error_model)
        if Path(error_model).suffix.lower() == ".parquet":
            from toapos.analysis.network import read_fits_table

            return read_fits_table(error_model), source
        try:
            return json.loads(Path(error_model).read_text()), source
        except OSError as exc:
            raise InputError(f"cannot read the error model: {exc.strerror}", path=source) from None
        except json.JSONDecodeError as exc:
            raise InputError(f"the error model is not valid JSON ({exc.msg}, line {exc.lineno})",
                             path=source) from None
    if isinstance(error_model, dict):
        return error_model, None
    if all(hasattr(error_model, a) for a in ("weights", "means", "covariances")):
        rec = {"dim": int(np.asarray(error_model.means).shape[-1]),
               "weights": np.asarray(error_model.weights, float).tolist(),
               "means": np.asarray(error_model.means, float).tolist(),
               "covariances": np.asarray(error_model.covariances, float).tolist()}
        bg = getattr(error_model, "background", None)
        if bg is not None:
            rec["outliers"] = {"weight": float(bg.weight), "low": float(bg.low),
                               "high": float(bg.high)}
        return rec, None
    raise InputError("the error model must be a fit.json path, its dict, or a fitted mixture "
                     f"(got {type(error_model).__name__})")


def _outliers(g: dict, where: str, source: str | None) -> tuple[float, float, float]:
    """``(w0, a, b)`` of a model's ``outliers`` entry ((0, 0, 1) when absent)."""
    o = g.get("outliers")
    if o is None:
        return 0.0, 0.0, 1.0
    try:
        w0, lo, hi = float(o["weight"]), float(o["low"]), float(o["high"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}'outliers' needs numbers weight, low, high", path=source) \
            from None
    if not (0.0 <= w0 < 1.0 and math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise InputError(f"{where}'outliers' needs 0 <= weight < 1 and low < high (finite), got "
                         f"weight {w0:g}, low {lo:g}, high {hi:g}", path=source)
    return w0, lo, hi


def load_error_model(error_model) -> dict[str, dict[str, Any]]:
    """Read and check an error model; returns ``{name: density}``.

    Args:
        error_model: a fit.json path, its dict (grouped or not), a ``fits.parquet`` path (one
            row per group, :func:`toapos.analysis.network.read_fits_table`; groups that were
            not fitted are left out), or a fitted mixture object with ``weights``, ``means``,
            ``covariances`` (and optionally ``background``), e.g. a
            :class:`~toapos.inference.mixture_fit.MixtureFit`.

    Returns:
        ``name`` is ``"all"`` for an ungrouped model, else the group names.  Each density is a
        dict of NumPy arrays ``weights (K,)``, ``means (K,)``, ``variances (K,)`` [m, m^2] and
        ``outliers`` ``(w0, low, high)`` (w0 = 0 when the model has none).

    Raises:
        InputError: unreadable file, missing keys, ``dim != 1``, or invalid weights/variances.
    """
    error_model, source = _record(error_model)
    if not isinstance(error_model, dict):
        raise InputError("the error model must be a JSON object", path=source)
    groups = error_model["groups"] if "groups" in error_model else {"all": error_model}
    if not isinstance(groups, dict) or not groups:
        raise InputError("'groups' must be a non-empty object of name: model", path=source)
    out = {}
    for name, g in groups.items():
        where = f"group {name!r}: " if name != "all" else ""
        if not isinstance(g, dict):
            raise InputError(f"{where}a model must be an object", path=source)
        for key in ("weights", "means", "covariances"):
            if key not in g:
                raise InputError(f"{where}missing key {key!r} (need dim, weights, means, "
                                 "covariances)", path=source)
        dim = int(g.get("dim", 1))
        if dim != 1:
            raise InputError(f"{where}positioning and tracking need a 1-D error model (dim 1), "
                             f"got dim {dim}", path=source)
        try:
            w = np.asarray(g["weights"], float).reshape(-1)
            mu = np.asarray(g["means"], float).reshape(-1)
            var = np.asarray(g["covariances"], float).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(f"{where}weights, means and covariances must be numbers",
                             path=source) from None
        if not (len(w) == len(mu) == len(var)) or len(w) == 0:
            raise InputError(f"{where}weights, means and covariances must have one entry per "
                             f"component (got {len(w)}, {len(mu)}, {len(var)})", path=source)
        if (not np.all(np.isfinite(np.r_[w, mu, var]))) or np.any(w < 0) or np.any(var <= 0):
            raise InputError(f"{where}weights must be >= 0 and variances > 0 (finite)",
                             path=source)
        if not math.isclose(float(w.sum()), 1.0, abs_tol=1e-6):
            raise InputError(f"{where}weights must sum to 1 (got {w.sum():.6g})", path=source)
        out[str(name)] = {"weights": w / w.sum(), "means": mu, "variances": var,
                          "outliers": _outliers(g, where, source)}
    return out


def check_groups(model: dict, group_by: str | None = None, station_ids=None) -> None:
    """Group names must be kinds (toa, tof, tdoa, aoa) or roles (serving, neighbour); with
    ``group_by="station"`` (or ``"cell"``) some of them must be ids of ``station_ids``."""
    names = set(model)
    if group_by is not None:
        if group_by not in STATION_GROUPS:
            raise InputError(f"an error model can be grouped by station (or cell), not "
                             f"{group_by!r}")
        if names == {"all"}:
            raise InputError(f"a model grouped by {group_by} needs one group per station "
                             "(toapos fit --group-by station); this one is not grouped")
        if station_ids is not None and not names & {str(s) for s in station_ids}:
            shown = ", ".join(repr(n) for n in sorted(names)[:3])
            raise InputError(f"none of the error model's {len(names)} groups ({shown}"
                             f"{', ...' if len(names) > 3 else ''}) is a station of the log")
        return
    if names != {"all"} and not names & {*KIND_GROUPS, *ROLE_GROUPS}:
        raise InputError(f"error-model groups {sorted(names)[:5]} are neither kinds "
                         "(toa, tof, tdoa, aoa) nor roles (serving, neighbour); a model per "
                         "station needs --group-by station")


def _combine(a: dict, b: dict, sign: float) -> dict:
    """e_a + sign e_b of independent links: the exact Gaussian part of
    :func:`~toapos.models.noise.mixture_sum_1d` / ``mixture_difference_1d`` (here on NumPy
    arrays), the boxed background [N-35]."""
    pair = (mixture_sum_1d if sign > 0 else mixture_difference_1d)(*(
        MixtureParams(d["weights"], d["means"][:, None], d["variances"][:, None, None])
        for d in (a, b)))
    wa, la, ha = a["outliers"]
    wb, lb, hb = b["outliers"]
    lo, hi = (la + lb, ha + hb) if sign > 0 else (la - hb, ha - lb)
    w0 = 1.0 - (1.0 - wa) * (1.0 - wb)
    return {
        "weights": pair.weights,
        "means": pair.means[:, 0],
        "variances": pair.covariances[:, 0, 0],
        "outliers": (w0, lo, hi) if w0 > 0 else (0.0, 0.0, 1.0),
    }


def _gaussian(sigma: float) -> dict:
    return {"weights": np.ones(1), "means": np.zeros(1), "variances": np.array([sigma**2]),
            "outliers": (0.0, 0.0, 1.0)}


class _Table:
    """Distinct densities, added once by name; :meth:`densities` pads them to one K."""

    def __init__(self):
        self.rows: list[dict] = []
        self.lookup: dict[str, int] = {}

    def add(self, key: str, dens) -> int:
        """Index of density ``key``; ``dens`` (a dict or a function giving it) is new."""
        if key not in self.lookup:
            self.lookup[key] = len(self.rows)
            self.rows.append(dens() if callable(dens) else dens)
        return self.lookup[key]

    def densities(self) -> RowDensities:
        k_max = max(len(d["weights"]) for d in self.rows)

        def pad(a, fill):
            return np.r_[a, np.full(k_max - len(a), fill)]

        return RowDensities(
            weights=np.stack([pad(d["weights"], 0.0) for d in self.rows]),
            means=np.stack([pad(d["means"], 0.0) for d in self.rows]),
            variances=np.stack([pad(d["variances"], 1.0) for d in self.rows]),
            outlier_weight=np.array([d["outliers"][0] for d in self.rows]),
            outlier_low=np.array([d["outliers"][1] for d in self.rows]),
            outlier_high=np.array([d["outliers"][2] for d in self.rows]),
            names=tuple(sorted(self.lookup, key=self.lookup.get)),
        )


def row_densities(ep, model: dict, sigma: dict,
                  group_by: str | None = None) -> tuple[RowDensities, np.ndarray]:
    """Assign a 1-D density to every row of an :class:`~toapos.analysis.locate.Epochs`.

    Args:
        ep: the epochs (``spec.kind``, ``serving_row`` are used; per station also
            ``spec.station_id``, ``spec.ref_id``, ``station_ids``).
        model: :func:`load_error_model` output.
        sigma: per-kind Gaussian std for rows the model does not cover.
        group_by: None (groups are kinds or roles), or ``"station"``/``"cell"``: the groups are
            station ids (module docstring).

    Returns:
        ``(table, index)``: the distinct densities and the ``(E, M)`` index of each row's.
    """
    check_groups(model, group_by, ep.station_ids if group_by else None)
    if group_by is not None:
        return _station_densities(ep, model, sigma)
    by_role = set(model) & set(ROLE_GROUPS)
    densities = _Table()
    add = densities.add

    kind = np.asarray(ep.spec.kind)
    idx = np.zeros(kind.shape, dtype=np.int64)
    for code, name in mm.KIND_NAMES.items():
        if name == "doppler":
            continue
        rows = kind == code
        if not rows.any():
            continue
        if name in model:
            idx[rows] = add(name, model[name])
        elif name == "tof" and ("all" in model or "serving" in model):
            one_way = model.get("serving", model.get("all"))
            idx[rows] = add("tof-round-trip", _combine(one_way, one_way, 1.0))
        elif name == "toa" and "all" in model:
            idx[rows] = add("all", model["all"])
        elif name == "toa" and by_role:
            for role, sel in (("serving", ep.serving_row), ("neighbour", ~ep.serving_row)):
                dens = model.get(role)
                r = rows & sel
                idx[r] = add(role, dens) if dens is not None else add(
                    f"gauss-{name}", _gaussian(sigma[name]))
        elif name == "tdoa" and ("all" in model or by_role):
            nb = model.get("neighbour", model.get("all"))
            sv = model.get("serving", model.get("all"))
            if nb is not None and sv is not None:
                idx[rows] = add("tdoa-diff", _combine(nb, sv, -1.0))
            else:
                idx[rows] = add("gauss-tdoa", _gaussian(sigma["tdoa"]))
        else:
            idx[rows] = add(f"gauss-{name}", _gaussian(sigma[name]))
    return densities.densities(), idx


def _station_densities(ep, model: dict, sigma: dict) -> tuple[RowDensities, np.ndarray]:
    """Per-station densities (module docstring): one table entry per distinct station (toa,
    tof) or station pair (tdoa) among the rows, named ``toa:S``, ``tof:S``, ``tdoa:J-I``, or
    ``gauss-KIND`` where a model is missing."""
    ids = [str(s) for s in ep.station_ids]
    kind = np.asarray(ep.spec.kind)
    sid = np.asarray(ep.spec.station_id)
    rid = np.asarray(ep.spec.ref_id)
    densities = _Table()
    idx = np.zeros(kind.shape, dtype=np.int64)
    for code, name in mm.KIND_NAMES.items():
        rows = kind == code
        if name == "doppler" or not rows.any():
            continue
        if name not in ("toa", "tof", "tdoa"):
            idx[rows] = densities.add(f"gauss-{name}", _gaussian(sigma[name]))
            continue
        pairs = np.stack([sid[rows], rid[rows] if name == "tdoa" else sid[rows]], axis=1)
        distinct, inverse = np.unique(pairs, axis=0, return_inverse=True)
        at = np.empty(len(distinct), dtype=np.int64)
        for u, (s, r) in enumerate(distinct):
            a = model.get(ids[s])
            b = model.get(ids[r]) if r >= 0 else None
            if a is None or b is None:
                at[u] = densities.add(f"gauss-{name}", _gaussian(sigma[name]))
            elif name == "toa":
                at[u] = densities.add(f"toa:{ids[s]}", a)
            elif name == "tof":
                at[u] = densities.add(f"tof:{ids[s]}", lambda a=a: _combine(a, a, 1.0))
            else:
                at[u] = densities.add(f"tdoa:{ids[s]}-{ids[r]}",
                                      lambda a=a, b=b: _combine(a, b, -1.0))
        idx[rows] = at[inverse.reshape(-1)]
    return densities.densities(), idx


def unmodelled_stations(ep, model: dict) -> tuple[list[str], int]:
    """Stations of the timing rows (toa, tof, tdoa incl. references) that a per-station model
    has no density for, and the number of rows that therefore use the Gaussian sigma."""
    ids = np.array([str(s) for s in ep.station_ids], dtype=object)
    known = np.array([s in model for s in ids])
    kind = np.asarray(ep.spec.kind)
    timing = np.asarray(ep.spec.mask) & np.isin(kind, [mm.TOA, mm.TOF, mm.TDOA])
    sid = np.asarray(ep.spec.station_id)
    rid = np.asarray(ep.spec.ref_id)
    missing = timing & (~known[sid] | ((kind == mm.TDOA) & ~known[np.maximum(rid, 0)]))
    used = np.zeros(len(ids), bool)
    used[sid[missing]] = True
    tdoa_missing = missing & (kind == mm.TDOA)
    used[rid[tdoa_missing]] = True
    return [s for s, u, k in zip(ids, used, known, strict=True) if u and not k], int(missing.sum())


def row_noise(table: RowDensities, index: np.ndarray) -> MixtureNoise:
    """The per-row :class:`~toapos.models.noise.MixtureNoise` (JAX) of ``index`` ``(...,)``.

    The background is attached only when some density has one (else ``None``, the plain
    mixture path).
    """
    params = MixtureParams(jnp.asarray(table.weights[index]),
                           jnp.asarray(table.means[index][..., None]),
                           jnp.asarray(table.variances[index][..., None, None]))
    if not np.any(table.outlier_weight > 0):
        return MixtureNoise(params)
    bg = UniformBackground(jnp.asarray(table.outlier_weight[index]),
                           jnp.asarray(table.outlier_low[index]),
                           jnp.asarray(table.outlier_high[index]))
    return MixtureNoise(params, bg)
