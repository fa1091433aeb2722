"""Convergence diagnostics of the mixture samplers: ArviZ R-hat and ESS, label-invariant summaries.

The one R-hat of toapos is ArviZ's rank-normalised split R-hat (Vehtari et al. 2021), and the one
ESS its bulk / tail ESS; :func:`rhat_ess` calls them (``arviz.rhat``, ``arviz.ess``) on plain
``(chain, draw, ...)`` arrays, and :func:`toapos.analysis.diagnostics.summary_table` calls
``arviz.summary``, which uses the same estimators.  (ArviZ is imported only inside the functions
that need it, so importing the samplers stays light.)

Label-invariant summaries.  A mixture's parameters are only identified up to a permutation of the
components, so R-hat and ESS of the label-aligned parameters can be faked (an alignment that
splits a genuinely bimodal posterior) or hidden (a chain that switches labels).  Quantities that
do not depend on the labelling cannot: :func:`invariant_draws` evaluates, per draw, the total
log-likelihood log p(e | psi) (6.4) and the mixture log-density log p(x_j | psi) at a few fixed
points x_j (:func:`invariant_points`: the coordinate-wise 10/30/50/70/90 % data quantiles).  The
samplers report R-hat and ESS of both families next to those of the aligned parameters, and
declare convergence only when all of them are below the threshold.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from toapos.models.noise import (
    MixtureParams,
    UniformBackground,
    mixture_log_prob,
    mixture_log_prob_1d,
)

__all__ = [
    "INVARIANT_LEVELS",
    "RHAT_THRESHOLD",
    "convergence_report",
    "invariant_draws",
    "invariant_points",
    "parameter_columns",
    "rhat_ess",
]

RHAT_THRESHOLD = 1.01
INVARIANT_LEVELS = (0.1, 0.3, 0.5, 0.7, 0.9)


def invariant_points(x) -> np.ndarray:
    """Fixed evaluation points of the mixture density: ``(5, D)`` coordinate-wise data quantiles.

    Args:
        x: ``(N,)`` or ``(N, D)`` data.

    Returns:
        ``(len(INVARIANT_LEVELS), D)`` points at the 10/30/50/70/90 % quantile of each coordinate.
    """
    a = np.asarray(x, dtype=np.float64)
    a = a[:, None] if a.ndim == 1 else a
    return np.quantile(a, INVARIANT_LEVELS, axis=0)


def _log_prob(p: MixtureParams, x: jax.Array, b: UniformBackground | None) -> jax.Array:
    if x.shape[-1] == 1:  # the fast 1-D path
        return mixture_log_prob_1d(p, x[:, 0], b)
    return mixture_log_prob(p, x, b)


@jax.jit
def _invariant(draws: MixtureParams, x: jax.Array, points: jax.Array):
    def one(p):
        return jnp.sum(_log_prob(p, x, None)), _log_prob(p, points, None)

    return jax.lax.map(one, draws, batch_size=64)


@jax.jit
def _invariant_bg(draws: MixtureParams, background: UniformBackground, x: jax.Array,
                  points: jax.Array):
    def one(a):
        p, b = a
        return jnp.sum(_log_prob(p, x, b)), _log_prob(p, points, b)

    return jax.lax.map(one, (draws, background), batch_size=64)


def invariant_draws(draws: MixtureParams, x, points=None, background=None) -> dict:
    """Label-invariant functions of every draw: total log-likelihood and log-density at points.

    Args:
        draws: weights ``(C, S, K)``, means ``(C, S, K, D)``, covariances ``(C, S, K, D, D)``.
        x: ``(N, D)`` data.
        points: ``(P, D)`` evaluation points (default :func:`invariant_points` of ``x``).
        background: optional :class:`~toapos.models.noise.UniformBackground` with ``(C, S)``
            leaves (the outlier component of each draw; ``low``/``high`` ``(C, S, D)`` for a
            box).

    Returns:
        ``{"log_likelihood": (C, S), "log_density": (C, S, P), "points": (P, D)}`` (NumPy).
    """
    w = np.asarray(draws.weights)
    c, s = w.shape[:2]
    xj = jnp.asarray(np.asarray(x, dtype=np.float64).reshape(len(x), -1))
    pts = invariant_points(x) if points is None else np.asarray(points, dtype=np.float64)
    dtype = jnp.asarray(draws.means).dtype
    flat = MixtureParams(*(jnp.asarray(np.asarray(a).reshape((c * s,) + np.shape(a)[2:]))
                           for a in draws))
    xj, pj = xj.astype(dtype), jnp.asarray(pts, dtype)
    if background is None:
        ll, ld = _invariant(flat, xj, pj)
    else:
        bg = UniformBackground(*(jnp.asarray(np.asarray(a, dtype=np.float64).reshape(
            (c * s,) + np.shape(a)[2:]), dtype) for a in background))
        ll, ld = _invariant_bg(flat, bg, xj, pj)
    return {"log_likelihood": np.asarray(ll).reshape(c, s),
            "log_density": np.asarray(ld).reshape(c, s, -1), "points": pts}


def parameter_columns(samples: dict) -> tuple[np.ndarray, list[str]]:
    """Scalar parameter columns ``(C, S, P)`` and their names, constants left out.

    Columns: the K weights, K D means, the K D (D + 1) / 2 unique covariance entries and, when
    present, the outlier weight ``outlier_weight``; a column constant over all draws (the weight
    of K = 1) is dropped, since R-hat and ESS are undefined for it.
    """
    w, mu, cov = (np.asarray(samples[n]) for n in ("weights", "means", "covariances"))
    c, s, k, d = mu.shape
    iu, ju = np.triu_indices(d)
    cols = [w.reshape(c, s, -1), mu.reshape(c, s, -1), cov[..., iu, ju].reshape(c, s, -1)]
    names = [f"weights[{i}]" for i in range(k)]
    names += [f"means[{i}, {j}]" for i in range(k) for j in range(d)]
    names += [f"covariances[{i}, {a}, {b}]" for i in range(k) for a, b in zip(iu, ju, strict=True)]
    if "outlier_weight" in samples:
        cols.append(np.asarray(samples["outlier_weight"]).reshape(c, s, 1))
        names.append("outlier_weight")
    out = np.concatenate(cols, axis=-1)
    keep = np.ptp(out.reshape(-1, out.shape[-1]), axis=0) > 0
    return out[..., keep], [n for n, k_ in zip(names, keep, strict=True) if k_]


def rhat_ess(columns) -> dict:
    """ArviZ's rank-normalised split R-hat, bulk ESS and tail ESS of every column.

    Args:
        columns: ``(C, S)`` or ``(C, S, P)`` draws (chains x draws x scalars).

    Returns:
        ``{"r_hat": (P,), "ess_bulk": (P,), "ess_tail": (P,)}``; empty arrays when P = 0.
    """
    import arviz as az

    a = np.asarray(columns, dtype=np.float64)
    a = a[..., None] if a.ndim == 2 else a
    if a.shape[-1] == 0:
        return {"r_hat": np.zeros(0), "ess_bulk": np.zeros(0), "ess_tail": np.zeros(0)}
    data = az.convert_to_dataset({"v": a})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return {"r_hat": np.asarray(az.rhat(data)["v"]).reshape(-1),
                "ess_bulk": np.asarray(az.ess(data, method="bulk")["v"]).reshape(-1),
                "ess_tail": np.asarray(az.ess(data, method="tail")["v"]).reshape(-1)}


def _extreme(values: np.ndarray, how) -> float:
    v = values[np.isfinite(values)]
    return float(how(v)) if v.size else float("nan")


def convergence_report(samples: dict, invariant: dict) -> dict:
    """Max R-hat and min bulk ESS of the aligned parameters and of the label-invariant summaries.

    Args:
        samples: aligned draws (``weights``, ``means``, ``covariances`` of leading shape
            ``(C, S)``, optionally ``outlier_weight``).
        invariant: :func:`invariant_draws` of the same draws.

    Returns:
        dict with ``r_hat_max``, ``ess_bulk_min`` (parameters), ``r_hat_max_invariant``,
        ``ess_bulk_min_invariant`` (log-likelihood and log-densities), ``r_hat_log_likelihood``,
        ``ess_bulk_log_likelihood`` and ``converged`` (every R-hat < ``RHAT_THRESHOLD``; with
        fewer than 4 draws per chain nothing can be judged and ``converged`` is False).
    """
    cols, _ = parameter_columns(samples)
    par = rhat_ess(cols)
    inv_cols = np.concatenate([invariant["log_likelihood"][..., None],
                               invariant["log_density"]], axis=-1)
    inv = rhat_ess(inv_cols)
    out = {
        "r_hat_max": _extreme(par["r_hat"], np.max),
        "ess_bulk_min": _extreme(par["ess_bulk"], np.min),
        "r_hat_max_invariant": _extreme(inv["r_hat"], np.max),
        "ess_bulk_min_invariant": _extreme(inv["ess_bulk"], np.min),
        "r_hat_log_likelihood": float(inv["r_hat"][0]),
        "ess_bulk_log_likelihood": float(inv["ess_bulk"][0]),
    }
    worst = np.nanmax([out["r_hat_max"], out["r_hat_max_invariant"]])
    out["converged"] = bool(cols.shape[1] >= 4 and np.isfinite(worst) and worst < RHAT_THRESHOLD)
    return out
