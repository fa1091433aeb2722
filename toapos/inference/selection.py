"""Model-order selection for Gaussian mixtures (thesis Sec. 6.2.2; eqs. 6.32-6.33).

For k = 1..K_max fit the mixture, take the plain log-likelihood at the estimate [A-19] and

    J(k)   = k (d^2 + 3d)/2 + k - 1                      (6.32)
    AIC(k) = -2 log p(e | psi_hat) + 2 J(k)              (6.33a)
    BIC(k) = -2 log p(e | psi_hat) + J(k) ln N           (6.33b)

lower is better.  The thesis uses the QB estimates; any fitter works here.  With the outlier
background (the default, [N-36]) J(k) counts its weight too.  Further criteria per fit, e.g.
WAIC and PSIS-LOO of the Bayesian fitters (:func:`toapos.analysis.diagnostics.waic_loo`, which
``toapos select`` passes), come in through the ``criteria`` callback: inference never imports
analysis.

Every k is checked against the data before any fit starts (the feasibility rules of
:func:`~toapos.inference.fit_result.validate_data` and, with a background, of the inliers), so
an order the data cannot support is refused at once, with the reason, not after minutes of work.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toapos.inference.em import prepare_background
from toapos.inference.fit_result import (
    MixtureFit,
    information_criteria,
    num_parameters,
    validate_data,
    validate_weights,
)
from toapos.inference.mixture_fit import BACKENDS, fit_mixture

__all__ = ["Selection", "information_criteria", "num_parameters", "select_components"]


@dataclass(frozen=True)
class Selection:
    """Result of :func:`select_components`.

    Attributes:
        method: the fitter used.
        criteria: one dict per k with ``num_components, log_likelihood, num_parameters, aic, bic``
            (plus ``waic, loo`` for gibbs/nuts).
        best_aic: k minimising AIC.
        best_bic: k minimising BIC.
        fits: the :class:`MixtureFit` of every k (same order as ``criteria``).
        notes: remarks, e.g. orders skipped because the data cannot support them.
    """

    method: str
    criteria: list[dict]
    best_aic: int
    best_bic: int
    fits: list[MixtureFit] = field(default_factory=list, repr=False)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """The ``selection.json`` content (docs/interfaces.md, "selection.json")."""
        out = {"method": self.method, "criteria": self.criteria, "best_aic": self.best_aic,
               "best_bic": self.best_bic}
        for key in ("best_waic", "best_loo"):
            if all(key[5:] in r for r in self.criteria):
                out[key] = int(min(self.criteria, key=lambda r, k=key[5:]: r[k])["num_components"])
        if self.notes:
            out["notes"] = self.notes
        return out


def select_components(
    data,
    max_components: int = 10,
    *,
    method: str = "em",
    min_components: int = 1,
    seed: int = 0,
    max_iter: int | None = None,
    tol: float | None = None,
    num_restarts: int | None = None,
    prior_fn=None,
    num_warmup: int | None = None,
    num_samples: int | None = None,
    num_chains: int | None = None,
    a_rule: str = "K",
    progress=None,
    weights=None,
    outliers: str | None = "uniform",
    criteria=None,
) -> Selection:
    """Fit k = ``min_components``..``max_components`` and tabulate J(k), AIC, BIC (6.32)-(6.33).

    ``max_components`` is checked before any fit: more than
    :data:`~toapos.inference.fit_result.MAX_COMPONENTS` components, or an order the data cannot
    support (fewer points than parameters, fewer distinct values than components, too few
    inliers beside the outlier background), raises at once.

    Args:
        data: ``(N,)`` or ``(N, D)`` observations.
        max_components: K_max (thesis: 10).
        method: any :func:`~toapos.inference.mixture_fit.fit_mixture` method (thesis: ``"qb"``).
        min_components: first k (default 1).
        seed: seed of every fit.
        max_iter, tol, num_restarts, num_warmup, num_samples, num_chains: passed to the fitter.
        prior_fn: optional ``prior_fn(data, k) -> MixturePrior`` (default: the default prior).
        a_rule: QB only: ``"K"`` (a = nu0 - K as printed) or ``"D"`` (a = nu0 - D) [A-17]; with
            "K" and the default nu0 = D + 2, k > D + 2 makes a negative and small components
            leave the M-step (6.28b) undefined.
        progress: optional callable wrapping the iterable of k (e.g. a progress bar).
        weights: em/qb: ``(N,)`` frequency weights of the rows (see
            :func:`~toapos.inference.mixture_fit.fit_mixture`); N of BIC is their sum.
        outliers: ``"uniform"`` (default) or None, as :func:`fit_mixture`.
        criteria: optional ``criteria(fit) -> dict`` of further per-fit criteria (lower is
            better) added to each row, e.g. ``{"waic": ..., "loo": ...}``; ``best_<name>`` of
            ``waic``/``loo`` then appear in :meth:`Selection.to_dict`.

    Returns:
        :class:`Selection`.
    """
    if max_components < min_components or min_components < 1:
        raise ValueError(f"need 1 <= min_components <= max_components, got {min_components}, "
                         f"{max_components}")
    if weights is not None:
        raw = np.asarray(data)
        w = validate_weights(weights, raw.shape[0] if raw.ndim else 0)
        data, weights = raw[w > 0], w[w > 0]
    x = validate_data(data, min_components)
    try:  # every k must be feasible: check the largest before any work
        validate_data(x, max_components)
        if outliers is not None and BACKENDS[method].outliers:
            prepare_background(x, int(max_components), outliers, weights)
    except ValueError as err:
        raise ValueError(f"max_components {max_components} cannot be fitted: {err}") from None
    n, d = x.shape
    n_eff = n if weights is None else float(np.sum(weights))
    rows, fits, notes = [], [], []
    ks = range(int(min_components), int(max_components) + 1)
    batched = None
    if method == "em":  # every order in one compiled call (toapos.inference.batched)
        from toapos.inference.batched import fit_em_orders

        batched = iter(fit_em_orders(x, list(ks), seed=seed, weights=weights,
                                     num_restarts=num_restarts, max_iter=max_iter, tol=tol,
                                     outliers=outliers))
    for k in progress(ks) if progress is not None else ks:
        fit = next(batched) if batched is not None else fit_mixture(
            x, k, method=method, seed=seed, max_iter=max_iter, tol=tol,
            num_restarts=num_restarts, prior=None if prior_fn is None else prior_fn(x, k),
            num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
            a_rule=a_rule, weights=weights, outliers=outliers)
        row = {"num_components": k, "log_likelihood": fit.log_likelihood,
               **information_criteria(fit.log_likelihood, k, d, n_eff,
                                      background=fit.background is not None)}
        if criteria is not None:
            row.update(criteria(fit))
        rows.append(row)
        fits.append(fit)
    best_aic = int(min(rows, key=lambda r: r["aic"])["num_components"])
    best_bic = int(min(rows, key=lambda r: r["bic"])["num_components"])
    return Selection(method, rows, best_aic, best_bic, fits, notes)


def criteria_arrays(selection: Selection) -> dict[str, np.ndarray]:
    """Columns of ``selection.criteria`` as arrays (for plotting)."""
    keys = selection.criteria[0].keys()
    return {k: np.array([r[k] for r in selection.criteria]) for k in keys}
