"""Compare EM, QB, Gibbs and NUTS on the same data: the workflow of ``toapos compare``.

:func:`compare_table` runs it per group: the number of components (fixed, or by BIC of QB fits,
eq. 6.33), every method by :func:`~toapos.inference.mixture_fit.fit_mixture`
(:func:`compare_fits`), the ArviZ InferenceData of the Bayesian ones, and the report section
(:func:`add_comparison`: parameters, log-likelihood, seconds, minimum bulk ESS per second and
maximum R-hat for gibbs/nuts, KS statistic, and the posterior predictive figures: histogram
with every method's pdf, Fig. 6.6; ECDF with every method's CDF and 90 % predictive bands,
Fig. 6.7; PIT histograms).  The demo's mixtures section uses the same pieces.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from toapos.analysis.checks import ecdf_band, ks_statistic, pit_values
from toapos.analysis.diagnostics import mixture_inference_data, summary_table, waic_loo
from toapos.analysis.plots import ecdf_figure, histogram_figure, pit_figure
from toapos.analysis.report import Report
from toapos.inference.em import gross_outliers
from toapos.inference.mixture_fit import fit_mixture, fit_record
from toapos.inference.selection import select_components

__all__ = [
    "METHODS",
    "MAX_EXPANDED_ROWS",
    "GroupComparison",
    "add_comparison",
    "compare_fits",
    "compare_group",
    "expand_rows",
    "method_record",
    "parameter_rows",
]

METHODS = ("em", "qb", "gibbs", "nuts")

MAX_EXPANDED_ROWS = 1_000_000
"""Largest row-expanded data set :func:`expand_rows` builds."""


def expand_rows(data, sample_weights):
    """The rows of ``data`` repeated by their whole-number frequency weights.

    ``toapos compare`` fits all four methods to the same data; Gibbs and NUTS take no sample
    weights, so the weighted rows are expanded for all of them.

    Raises:
        ValueError: weights that are not whole numbers, or more than :data:`MAX_EXPANDED_ROWS`
            rows after expansion.
    """
    w = np.asarray(sample_weights, dtype=float)
    counts = np.rint(w)
    if np.any(np.abs(w - counts) > 1e-9):
        i = int(np.flatnonzero(np.abs(w - counts) > 1e-9)[0])
        raise ValueError(f"compare repeats each row by its weight (Gibbs and NUTS take no "
                         f"weights), so weights must be whole numbers; found {w[i]:g}")
    if counts.sum() > MAX_EXPANDED_ROWS:
        raise ValueError(f"the weights repeat the rows to {int(counts.sum()):,} points, more "
                         f"than the {MAX_EXPANDED_ROWS:,} compare accepts")
    return np.repeat(np.asarray(data), counts.astype(np.int64), axis=0)


def compare_fits(
    data,
    num_components: int,
    *,
    seed: int = 0,
    methods=METHODS,
    bayes_kwargs: dict | None = None,
    say=None,
    prefit: dict | None = None,
    outliers: str | None = "uniform",
) -> dict:
    """Fit the same data by every method through :func:`toapos.inference.mixture_fit.fit_mixture`.

    Args:
        data: ``(N,)`` or ``(N, D)``.
        num_components: K.
        seed: seed of every method.
        methods: subset of ``("em", "qb", "gibbs", "nuts")``.
        bayes_kwargs: ``num_warmup``/``num_samples``/``num_chains`` for gibbs and nuts (and
            ``kernel`` for gibbs), per method (``{"nuts": {...}}``) or shared (a flat dict).
        say: optional ``callable(str)`` for progress messages.
        prefit: fits already made on the same data and K (e.g. QB from model selection),
            reused instead of refitting.
        outliers: ``"uniform"`` (default) or None: the outlier background of every method that
            has one [N-36].

    Returns:
        ``{method: MixtureFit}``.

    Raises:
        ValueError: degenerate data (from ``fit_mixture``).
    """
    fits = {}
    bayes_kwargs = bayes_kwargs or {}
    for m in methods:
        if prefit and m in prefit:
            fits[m] = prefit[m]
            continue
        kw = {}
        if m in ("gibbs", "nuts"):
            kw = bayes_kwargs.get(m, bayes_kwargs) if isinstance(bayes_kwargs, dict) else {}
            allowed = ("num_warmup", "num_samples", "num_chains") + (
                ("kernel",) if m == "gibbs" else ())
            kw = {k: v for k, v in kw.items() if k in allowed}
        if say:
            say(f"  {m}: fitting K={num_components} to N={np.shape(data)[0]} ...")
        fits[m] = fit_mixture(data, num_components, method=m, seed=seed, outliers=outliers,
                              **kw)
        if say:
            say(f"  {m}: log-likelihood {fits[m].log_likelihood:.2f} in {fits[m].seconds:.2f} s")
    return fits


def method_record(fit, *, idata=None) -> dict:
    """JSON-ready record of one fit: fit.json fields, KS, and for gibbs/nuts summary, ESS/s, WAIC.

    Returns:
        the :func:`~toapos.inference.mixture_fit.fit_record` fields plus ``ks_statistic``,
        ``ks_pvalue``; Bayesian fits also ``summary`` (rows of :func:`summary_table`),
        ``ess_bulk_min``, ``ess_bulk_per_second`` (min bulk ESS over the parameters / seconds),
        ``r_hat_max``, ``waic_loo`` and, for NUTS, ``num_divergences``.
    """
    rec = fit_record(fit)
    ks = ks_statistic(fit, fit.data)
    rec["ks_statistic"], rec["ks_pvalue"] = ks["statistic"], ks["pvalue"]
    if fit.samples is not None:
        rows = summary_table(fit, idata=idata)
        ess = [r["ess_bulk"] for r in rows if np.isfinite(r["ess_bulk"])]
        rhat = [r["r_hat"] for r in rows if np.isfinite(r["r_hat"])]
        rec["summary"] = rows
        rec["ess_bulk_min"] = float(min(ess)) if ess else float("nan")
        rec["ess_bulk_per_second"] = rec["ess_bulk_min"] / fit.seconds if fit.seconds else None
        rec["r_hat_max"] = float(max(rhat)) if rhat else float("nan")
        rec["waic_loo"] = waic_loo(fit, idata=idata)
        if "num_divergences" in (fit.info or {}):
            rec["num_divergences"] = int(fit.info["num_divergences"])
    return rec


def _fmt_vec(v) -> str:
    v = np.atleast_1d(np.asarray(v, dtype=float))
    return ", ".join(f"{a:.4g}" for a in v) if v.size > 1 else f"{float(v[0]):.4g}"


def parameter_rows(fits: dict) -> list[dict]:
    """One row per method and component: weight, mean, covariance (1-D: variance), by mean."""
    rows = []
    for name, f in fits.items():
        order = np.argsort(np.asarray(f.means)[:, 0])
        for rank, k in enumerate(order):
            cov = np.asarray(f.covariances[k])
            iu = np.triu_indices(cov.shape[0])
            rows.append(
                {
                    "method": name,
                    "component": rank + 1,
                    "weight": float(f.weights[k]),
                    "mean": _fmt_vec(f.means[k]),
                    "variance" if cov.shape[0] == 1 else "covariance (upper)": _fmt_vec(cov[iu]),
                }
            )
    return rows


def add_comparison(
    report: Report,
    name: str,
    fits: dict,
    *,
    seed: int = 0,
    unit: str = "m",
    figure_prefix: str = "",
    idatas: dict | None = None,
) -> dict:
    """Add tables and PPC figures comparing ``fits`` (same data) to ``report``; return records.

    Args:
        report: the report to extend.
        name: the data set's name (e.g. ``"serving"``), used in captions and figure names.
        fits: ``{method: MixtureFit}`` on the same data.
        seed: seed of the predictive replicates.
        unit: data unit for the axes.
        figure_prefix: prefix of the figure file names.
        idatas: prebuilt InferenceData per Bayesian method (built here if missing).

    Returns:
        ``{method: method_record}``.
    """
    idatas = dict(idatas or {})
    records = {}
    for m, f in fits.items():
        if f.samples is not None and m not in idatas:
            idatas[m] = mixture_inference_data(f, seed=seed)
        records[m] = method_record(f, idata=idatas.get(m))
    data = next(iter(fits.values())).data
    rows = []
    for m, r in records.items():
        rows.append(
            {
                "method": m,
                "K": r["num_components"],
                "log-likelihood": r["log_likelihood"],
                "BIC": r["bic"],
                "seconds": r["seconds"],
                "min bulk ESS": r.get("ess_bulk_min", float("nan")),
                "ESS/s": r.get("ess_bulk_per_second") or float("nan"),
                "max R-hat": r.get("r_hat_max", float("nan")),
                "divergences": r.get("num_divergences", "–"),
                "KS": r["ks_statistic"],
                "KS p": r["ks_pvalue"],
            }
        )
    report.text(
        f"**{name}** (N = {data.shape[0]}, D = {data.shape[1]}): parameters per method, "
        "components sorted by their (first) mean coordinate."
    )
    report.table(parameter_rows(fits))
    report.table(rows)
    report.text(
        "Seconds are wall time including JIT compilation on first use in the process; ESS is "
        "ArviZ's rank-normalised bulk ESS, minimised over all weights, means and covariance "
        "entries; the KS p-value ignores that the parameters were fitted to the same data."
    )
    label = figure_prefix + name.replace(" ", "_")
    x0 = np.asarray(data)[:, 0]
    gross = np.asarray(gross_outliers(np.asarray(data)))
    limits, hidden = None, ""
    if gross.any():  # gross outliers would squeeze the inliers into one bin
        limits = (float(x0[~gross].min()), float(x0[~gross].max()))
        hidden = (f"; {int(gross.sum())} rows beyond 50 robust sd of the median (modelled by "
                  "the outlier background) lie outside the plotted range")
    report.figure(
        histogram_figure(data, fits, unit=unit, title=f"{name}: histogram and fitted pdfs",
                         limits=limits),
        f"{label}_hist",
        f"{name}: density histogram (1 {unit} bins) with each method's mixture pdf (Fig. 6.6)"
        + hidden,
    )
    grid = np.linspace(*(limits or (x0.min(), x0.max())), 400)
    bands = {
        m: (grid, *ecdf_band(f, grid, seed=seed)) for m, f in fits.items() if f.samples is not None
    }
    report.figure(
        ecdf_figure(data, fits, bands=bands, unit=unit, title=f"{name}: empirical and fitted CDFs",
                    limits=limits),
        f"{label}_ecdf",
        f"{name}: empirical CDF against each method's CDF; shaded: 90 % posterior predictive "
        "bands of the ECDF (Fig. 6.7)" + hidden,
    )
    report.figure(
        pit_figure({m: pit_values(f, data) for m, f in fits.items()}, title=f"{name}: PIT"),
        f"{label}_pit",
        f"{name}: PIT histograms (uniform under a correct model; grey: 95 % binomial band)",
    )
    return records


class GroupComparison(NamedTuple):
    """One group of :func:`compare_group`.

    Attributes:
        record: the ``compare.json`` entry: ``num_components``, ``num_points``, ``methods``
            (:func:`method_record` per method) and, with K by BIC, ``selection``.
        idatas: ``{method: arviz.InferenceData}`` of the Bayesian methods.
    """

    record: dict
    idatas: dict


def compare_group(
    report: Report,
    name: str,
    data,
    *,
    num_components: int | None = None,
    max_components: int = 5,
    seed: int = 0,
    bayes_kwargs: dict | None = None,
    outliers: str | None = "uniform",
    unit: str = "m",
    say=None,
) -> GroupComparison:
    """Compare the four methods on one data set and add its section to ``report``.

    Args:
        report: the report to extend (a heading ``NAME: K = k`` and :func:`add_comparison`).
        name: the group's name in the report (``"data"`` for an ungrouped table).
        data: ``(N,)`` or ``(N, D)``.
        num_components: K, or None: the BIC choice among QB fits for k = 1..``max_components``
            (eq. 6.33; that QB fit is reused).
        seed, bayes_kwargs, outliers: as :func:`compare_fits`.
        unit: data unit for the axes.
        say: optional ``callable(str)`` for progress messages.

    Raises:
        ValueError: degenerate data or an infeasible K (from the fitters).
    """
    say = say or (lambda message: None)
    prefit, selection = {}, None
    if num_components is None:
        say(f"{name}: choosing K by BIC (QB, k = 1..{max_components})")
        sel = select_components(data, max_components, method="qb", seed=seed, outliers=outliers)
        k = int(sel.best_bic)
        prefit["qb"] = next(f for r, f in zip(sel.criteria, sel.fits, strict=True)
                            if r["num_components"] == k)
        selection = sel.to_dict()
    else:
        k = int(num_components)
    say(f"{name}: K = {k}, N = {len(data)}")
    fits = compare_fits(data, k, seed=seed, bayes_kwargs=bayes_kwargs, prefit=prefit, say=say,
                        outliers=outliers)
    report.heading(f"{name}: K = {k}" + (" (BIC)" if num_components is None else ""))
    idatas = {m: mixture_inference_data(f, seed=seed) for m, f in fits.items()
              if f.samples is not None}
    records = add_comparison(report, name, fits, seed=seed, unit=unit, idatas=idatas)
    record = {"num_components": k, "num_points": int(len(data)), "methods": records,
              **({"selection": selection} if selection else {})}
    return GroupComparison(record, idatas)
