"""Demo section 2: NLOS error mixtures by EM, QB, Gibbs and NUTS (the compare workflow of
:mod:`toapos.analysis.compare` on the campaign's TOA errors).

As the thesis's real-data study (thesis Sec. 6.2.2): the one-way **TOA** range errors (``kind ==
"toa"``, ``error_m`` = measured range - true distance [m]) of the serving and of the neighbouring
stations, modelled separately; the number of components is chosen by BIC (6.33) from the QB fits
(k = 1..5 here, 1..10 in the thesis, to stay within the demo's time budget); then all four
methods fit that k and are compared: parameters, log-likelihood, seconds, minimum bulk ESS per
second and maximum R-hat (gibbs, nuts), KS statistic, and the posterior predictive figures
(histogram with every method's pdf, Fig. 6.6; ECDF with every method's CDF and 90 % predictive
bands for the Bayesian ones, Fig. 6.7; PIT histograms).

The QB fit of each role becomes ``ctx.shared["error_model"] = {"groups": {"serving": {...},
"neighbour": {...}}}`` in the fit.json layout (docs/interfaces.md: ``dim``, ``weights``, ``means``,
``covariances``, ...), which the positioning section uses as its error density.

Demo choices (not from the thesis): at most :data:`DEMO_MAX_POINTS` errors per role, a seeded
random subset of equal size for both roles, so that every jitted fitter compiles once for both;
NUTS 300 + 300 draws x 2 chains, Gibbs the fit_mixture defaults.
"""

from __future__ import annotations

import time

import numpy as np

from toapos.analysis.compare import (
    METHODS,
    add_comparison,
    compare_fits,
    expand_rows,
    method_record,
    parameter_rows,
)
from toapos.analysis.report import Report
from toapos.inference.mixture_fit import fit_record
from toapos.inference.selection import select_components

__all__ = [
    "METHODS",
    "add_comparison",
    "add_section",
    "compare_fits",
    "expand_rows",
    "method_record",
    "parameter_rows",
]

DEMO_MAX_POINTS = 1000
DEMO_MAX_COMPONENTS = 5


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
    t0 = time.perf_counter()
    say = (
        (lambda msg: None) if ctx.quiet else (lambda msg: print(msg, file=__import__("sys").stderr))
    )
    report.heading("NLOS error mixtures: EM, quasi-Bayes, Gibbs and NUTS")
    report.text(
        "The campaign's one-way TOA range errors (measured range - true distance, as the "
        "thesis's real-data study, Sec. 6.2.2), serving and neighbouring stations separately. "
        f"The number of components is chosen by BIC from QB fits for k = 1..{DEMO_MAX_COMPONENTS} "
        "(eq. 6.33; the thesis uses 1..10); then EM (Alg. 5), QB (Alg. 7), Gibbs (Alg. 6) and "
        "NUTS (labels marginalised) fit that k. Hyperparameters: the default prior [N-24] "
        "(m0 = sample mean, tau = 0.01, nu0 = D + 2, Omega0 = (nu0 - D - 1) x sample covariance, "
        "alpha0 = 1), not from the thesis. "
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
