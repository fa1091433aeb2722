"""Demo section 2 (and ``toapos compare``): NLOS error mixtures by EM, QB, Gibbs and NUTS.

As the thesis's real-data study (SPEC.md 8.4-D): the one-way **TOA** range errors (``kind ==
"toa"``, ``error_m`` = measured range - true distance [m]) of the serving and of the neighbouring
stations, modelled separately; the number of components is chosen by BIC (6.33) from the QB fits
(k = 1..5 here, 1..10 in the thesis, to stay within the demo's time budget); then all four
methods fit that k and are compared: parameters, log-likelihood, seconds, minimum bulk ESS per
second and maximum R-hat (gibbs, nuts), KS statistic, and the posterior predictive figures
(histogram with every method's pdf, Fig. 6.6; ECDF with every method's CDF and 90 % predictive
bands for the Bayesian ones, Fig. 6.7; PIT histograms).

The QB fit of each role becomes ``ctx.shared["error_model"] = {"groups": {"serving": {...},
"neighbour": {...}}}`` in the fit.json layout of DESIGN.md 5 (``dim``, ``weights``, ``means``,
``covariances``, ...), which the positioning section uses as its error density.

Demo choices (not from the thesis): at most :data:`DEMO_MAX_POINTS` errors per role, a seeded
random subset of equal size for both roles, so that every jitted fitter compiles once for both;
NUTS 300 + 300 draws x 2 chains, Gibbs the fit_mixture defaults.
"""

from __future__ import annotations

import time

import numpy as np

from toapos.analysis.report import Report

__all__ = [
    "METHODS",
    "add_comparison",
    "add_section",
    "compare_fits",
    "expand_rows",
    "method_record",
    "parameter_rows",
]

METHODS = ("em", "qb", "gibbs", "nuts")
DEMO_MAX_POINTS = 1000
DEMO_MAX_COMPONENTS = 5


def compare_fits(
    data,
    num_components: int,
    *,
    seed: int = 0,
    methods=METHODS,
    bayes_kwargs: dict | None = None,
    say=None,
    prefit: dict | None = None,
) -> dict:
    """Fit the same data by every method through :func:`toapos.inference.mixture_fit.fit_mixture`.

    Args:
        data: ``(N,)`` or ``(N, D)``.
        num_components: K.
        seed: seed of every method.
        methods: subset of ``("em", "qb", "gibbs", "nuts")``.
        bayes_kwargs: ``num_warmup``/``num_samples``/``num_chains`` for gibbs and nuts, per
            method (``{"nuts": {...}}``) or shared (a flat dict).
        say: optional ``callable(str)`` for progress messages.
        prefit: fits already made on the same data and K (e.g. QB from model selection),
            reused instead of refitting.

    Returns:
        ``{method: MixtureFit}``.

    Raises:
        ValueError: degenerate data (from ``fit_mixture``).
    """
    from toapos.inference.mixture_fit import fit_mixture

    fits = {}
    bayes_kwargs = bayes_kwargs or {}
    for m in methods:
        if prefit and m in prefit:
            fits[m] = prefit[m]
            continue
        kw = {}
        if m in ("gibbs", "nuts"):
            kw = bayes_kwargs.get(m, bayes_kwargs) if isinstance(bayes_kwargs, dict) else {}
            kw = {k: v for k, v in kw.items() if k in ("num_warmup", "num_samples", "num_chains")}
        if say:
            say(f"  {m}: fitting K={num_components} to N={np.shape(data)[0]} ...")
        fits[m] = fit_mixture(data, num_components, method=m, seed=seed, **kw)
        if say:
            say(f"  {m}: log-likelihood {fits[m].log_likelihood:.2f} in {fits[m].seconds:.2f} s")
    return fits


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


def method_record(fit, *, idata=None) -> dict:
    """JSON-ready record of one fit: fit.json fields, KS, and for gibbs/nuts summary, ESS/s, WAIC.

    Returns:
        the :func:`~toapos.inference.mixture_fit.fit_record` fields plus ``ks_statistic``,
        ``ks_pvalue``; Bayesian fits also ``summary`` (rows of :func:`summary_table`),
        ``ess_bulk_min``, ``ess_bulk_per_second`` (min bulk ESS over the parameters / seconds),
        ``r_hat_max``, ``waic_loo`` and, for NUTS, ``num_divergences``.
    """
    from toapos.analysis.checks import ks_statistic
    from toapos.analysis.diagnostics import summary_table, waic_loo
    from toapos.inference.mixture_fit import fit_record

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
    from toapos.analysis.checks import (
        ecdf_band,
        ecdf_figure,
        histogram_figure,
        pit_figure,
        pit_values,
    )
    from toapos.analysis.diagnostics import mixture_inference_data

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
    report.figure(
        histogram_figure(data, fits, unit=unit, title=f"{name}: histogram and fitted pdfs"),
        f"{label}_hist",
        f"{name}: density histogram (1 {unit} bins) with each method's mixture pdf (Fig. 6.6)",
    )
    x0 = np.asarray(data)[:, 0]
    grid = np.linspace(x0.min(), x0.max(), 400)
    bands = {
        m: (grid, *ecdf_band(f, grid, seed=seed)) for m, f in fits.items() if f.samples is not None
    }
    report.figure(
        ecdf_figure(data, fits, bands=bands, unit=unit, title=f"{name}: empirical and fitted CDFs"),
        f"{label}_ecdf",
        f"{name}: empirical CDF against each method's CDF; shaded: 90 % posterior predictive "
        "bands of the ECDF (Fig. 6.7)",
    )
    report.figure(
        pit_figure({m: pit_values(f, data) for m, f in fits.items()}, title=f"{name}: PIT"),
        f"{label}_pit",
        f"{name}: PIT histograms (uniform under a correct model; grey: 95 % binomial band)",
    )
    return records


def _toa_errors_by_role(errors) -> dict[str, np.ndarray]:
    e = errors[(errors["kind"] == "toa")]
    out = {}
    for role in ("serving", "neighbour"):
        v = e.loc[e["role"] == role, "error_m"].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        if v.size:
            out[role] = v
    return out


def add_section(report: Report, ctx) -> None:
    """Add the mixtures section to the demo report and set ``ctx.shared["error_model"]``."""
    from toapos.inference.mixture_fit import fit_record
    from toapos.inference.selection import select_components

    t0 = time.perf_counter()
    say = (
        (lambda msg: None) if ctx.quiet else (lambda msg: print(msg, file=__import__("sys").stderr))
    )
    report.heading("NLOS error mixtures: EM, quasi-Bayes, Gibbs and NUTS")
    report.text(
        "The campaign's one-way TOA range errors (measured range - true distance, as the "
        "thesis's real-data study, SPEC 8.4-D), serving and neighbouring stations separately. "
        f"The number of components is chosen by BIC from QB fits for k = 1..{DEMO_MAX_COMPONENTS} "
        "(eq. 6.33; the thesis uses 1..10); then EM (Alg. 5), QB (Alg. 7), Gibbs (Alg. 6) and "
        "NUTS (labels marginalised) fit that k. Hyperparameters: SPEC 8.4 defaults (m0 = sample "
        "mean, tau = 0.01, nu0 = D + 2, Omega0 = (nu0 - D - 1) x sample covariance, alpha0 = 1), "
        "not from the thesis. "
        f"At most {DEMO_MAX_POINTS} errors per role are used (a seeded random subset of the same "
        "size for both roles, so each jitted fitter compiles once); NUTS runs 2 chains of "
        "300 warm-up + 300 draws."
    )
    data = _toa_errors_by_role(ctx.errors)
    if not data:
        report.text("No TOA errors in the campaign: section skipped.")
        return
    rng = np.random.default_rng(ctx.seed)
    n = min(DEMO_MAX_POINTS, *(v.size for v in data.values()))
    data = {r: (v if v.size == n else rng.choice(v, n, replace=False)) for r, v in data.items()}
    groups, summary = {}, []
    for role, x in data.items():
        say(f"mixtures: {role}: selecting K by BIC (QB, k = 1..{DEMO_MAX_COMPONENTS})")
        sel = select_components(x, DEMO_MAX_COMPONENTS, method="qb", seed=ctx.seed)
        k = int(sel.best_bic)
        qb_fit = next(
            f for r, f in zip(sel.criteria, sel.fits, strict=True) if r["num_components"] == k
        )
        summary.extend(
            {
                "role": role,
                "k": r["num_components"],
                "log-likelihood": r["log_likelihood"],
                "AIC": r["aic"],
                "BIC": r["bic"],
            }
            for r in sel.criteria
        )
        fits = compare_fits(
            x,
            k,
            seed=ctx.seed,
            bayes_kwargs={"nuts": {"num_warmup": 300, "num_samples": 300, "num_chains": 2}},
            say=say,
            prefit={"qb": qb_fit},
        )
        report.heading(f"{role}: K = {k} (BIC)", level=3)
        add_comparison(report, role, fits, seed=ctx.seed, figure_prefix="mixtures_")
        groups[role] = {**fit_record(fits["qb"]), "kind": "toa", "role": role}
    report.heading("Model order (QB): AIC and BIC", level=3)
    report.table(summary)
    report.text(
        "The positioning section uses the QB fit of each role as its TOA error density "
        "(`error_model`, fit.json layout). Section time: "
        f"{time.perf_counter() - t0:.1f} s."
    )
    ctx.shared["error_model"] = {"groups": groups}
