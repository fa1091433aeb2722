"""ArviZ diagnostics of the Bayesian mixture fits (gibbs, nuts): InferenceData, summaries, WAIC/LOO.

:func:`mixture_inference_data` (built in :mod:`toapos.inference.inference_data`, where its groups
are listed, and re-exported here; also ``fit.to_inference_data()``) turns a
:class:`~toapos.inference.mixture_fit.MixtureFit` with label-aligned draws into an
``arviz.InferenceData`` with ``posterior`` (aligned parameters and the label-invariant summaries),
``log_likelihood``, ``posterior_predictive``, ``observed_data`` and ``sample_stats`` groups.
:func:`summary_table` (``arviz.summary``) and :func:`waic_loo` (``az.waic``, ``az.loo``) work on
it.

Example:
    >>> idata = mixture_inference_data(fit)  # doctest: +SKIP
    >>> summary_table(fit)[0]["parameter"]  # doctest: +SKIP
    'weights[0]'
"""

from __future__ import annotations

import re
import warnings

import arviz as az
import numpy as np

from toapos.inference.inference_data import (
    mixture_inference_data,
    pointwise_log_likelihood,
    posterior_variables,
)
from toapos.inference.mixture_fit import MixtureFit

__all__ = ["mixture_inference_data", "pointwise_log_likelihood", "summary_table", "waic_loo"]

SUMMARY_COLUMNS = ("parameter", "mean", "sd", "r_hat", "ess_bulk", "ess_tail", "mcse_mean")

_LABEL = re.compile(r"^(\w+)\[(.*)\]$")


def summary_table(fit: MixtureFit, *, idata: az.InferenceData | None = None) -> list[dict]:
    """Return one row per scalar parameter: mean, sd, r_hat, ess_bulk, ess_tail, mcse_mean.

    ``arviz.summary`` (rank-normalised split R-hat, bulk and tail ESS) on the aligned draws; of
    each symmetric covariance only the entries with dim <= dim2 are listed.  The label-invariant
    summaries follow as rows ``total_log_likelihood`` and ``log_density[j]`` (the mixture
    log-density at fixed point j, :func:`toapos.inference.convergence.invariant_points`).

    Args:
        fit: a gibbs or nuts :class:`MixtureFit`.
        idata: a prebuilt InferenceData of ``fit`` (saves recomputation).

    Returns:
        list of dicts with keys ``parameter`` (e.g. ``"means[1, 0]"``), ``mean``, ``sd``,
        ``r_hat``, ``ess_bulk``, ``ess_tail``, ``mcse_mean``.
    """
    if idata is None:
        posterior, dims, coords = posterior_variables(fit)
        idata = az.from_dict(posterior=posterior, dims=dims,
                             coords={"point": coords["point"]})
    names = ["weights", "means", "covariances"]
    names += [n for n in ("outlier_weight", "total_log_likelihood", "log_density")
              if n in idata.posterior]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        table = az.summary(idata, var_names=names, round_to="none", kind="all")
    rows = []
    for label, r in table.iterrows():
        m = _LABEL.match(str(label))
        if m and m.group(1) == "covariances":
            idx = [int(i) for i in m.group(2).split(",")]
            if idx[1] > idx[2]:
                continue
        rows.append(
            {
                "parameter": str(label),
                **{col: float(r[col]) for col in SUMMARY_COLUMNS[1:]},
            }
        )
    return rows


def waic_loo(fit: MixtureFit, *, idata: az.InferenceData | None = None) -> dict:
    """Return WAIC and PSIS-LOO of a Bayesian fit (``az.waic``, ``az.loo``, log scale).

    ``waic`` and ``loo`` are on the deviance scale (-2 elpd), lower is better, comparable with
    AIC/BIC (6.33).

    Returns:
        dict with ``elpd_waic, se_waic, p_waic, waic, elpd_loo, se_loo, p_loo, loo,
        pareto_k_max, num_bad_k`` (k > 0.7) and ``warnings`` (ArviZ's messages).
    """
    if idata is None:
        idata = mixture_inference_data(fit)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        w = az.waic(idata, scale="log")
        lo = az.loo(idata, pointwise=True, scale="log")
    k = np.asarray(lo["pareto_k"])
    return {
        "elpd_waic": float(w["elpd_waic"]),
        "se_waic": float(w["se"]),
        "p_waic": float(w["p_waic"]),
        "waic": -2.0 * float(w["elpd_waic"]),
        "elpd_loo": float(lo["elpd_loo"]),
        "se_loo": float(lo["se"]),
        "p_loo": float(lo["p_loo"]),
        "loo": -2.0 * float(lo["elpd_loo"]),
        "pareto_k_max": float(np.max(k)),
        "num_bad_k": int(np.sum(k > 0.7)),
        "warnings": sorted({str(c.message).splitlines()[0] for c in caught}),
    }
