"""Gross outliers in a field log: every fitter's inlier density and BIC's K (issue 13 item 1).

Data (seeded): a UWB-like two-way-ranging log, inliers within about +-1 m (70 % N(0, 0.15^2),
30 % N(0.35, 0.3^2)) and a share of gross outliers near +-3.4e5 m (a counter wrap, both signs).
Cases: 5 % and 10 % outliers (N = 2000; ``--quick``: 5 % of N = 600, Gibbs/NUTS with short
chains).

Per method (em, qb, gibbs, nuts, each at its defaults, K = 2, the uniform background on):
the mean log density of the fitted density on the inliers against the ideal, the same method
fitted to the inliers alone (no background) scaled by the inlier share
(``mean log p_ideal + log(1 - share)``); target |difference| <= 0.05 nats.  And the plain fit
(``outliers=None``) on the contaminated log, to show what the background buys.  Selection:
BIC's K (EM, k = 1..5) on the contaminated log with the background against BIC's K on the
inliers alone; target within +-1.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from benchmarks._common import write_result

NAME = "outliers"
METHODS = ("em", "qb", "gibbs", "nuts")


def outlier_log(n: int, share: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(inliers, outliers)`` of a UWB-like log (module docstring)."""
    rng = np.random.default_rng(seed)
    m = int(round(share * n))
    k = n - m
    inl = np.where(rng.random(k) < 0.7, rng.normal(0.0, 0.15, k), rng.normal(0.35, 0.3, k))
    out = rng.choice([-1.0, 1.0], m) * 3.4e5 + rng.normal(0.0, 50.0, m)
    return inl, out


def mean_log_density(fit, x: np.ndarray) -> float:
    from toapos.models.mixture import MixtureParams
    from toapos.models.noise import UniformBackground, mixture_log_prob

    p = MixtureParams(*(jnp.asarray(a) for a in (fit.weights, fit.means, fit.covariances)))
    bg = None if fit.background is None else UniformBackground(
        *(jnp.asarray(a) for a in fit.background))
    return float(jnp.mean(mixture_log_prob(p, jnp.asarray(x)[:, None], bg)))


def _case(n: int, share: float, quick: bool, seed: int) -> dict:
    from toapos.inference.mixture_fit import fit_mixture
    from toapos.inference.selection import select_components

    inl, out = outlier_log(n, share, seed)
    x = np.random.default_rng(seed + 1).permutation(np.r_[inl, out])
    inlier_share = len(inl) / len(x)
    bayes = {"num_warmup": 200, "num_samples": 200} if quick else {}
    rows = {}
    for m in METHODS:
        kw = bayes if m in ("gibbs", "nuts") else {}
        fit = fit_mixture(x, 2, method=m, seed=seed, **kw)
        ideal = fit_mixture(inl, 2, method=m, seed=seed, outliers=None, **kw)
        plain = fit_mixture(x, 2, method=m, seed=seed, outliers=None, **kw)
        want = mean_log_density(ideal, inl) + float(np.log(inlier_share))
        got = mean_log_density(fit, inl)
        rows[m] = {"mean_log_density": got, "ideal": want, "difference": got - want,
                   "met": abs(got - want) <= 0.05, "outlier_weight": float(fit.background.weight),
                   "without_background": mean_log_density(plain, inl)}
    k_max = 5
    on_inliers = select_components(inl, k_max, method="em", seed=seed, outliers=None)
    with_outliers = select_components(x, k_max, method="em", seed=seed)
    plain_sel = select_components(x, k_max, method="em", seed=seed, outliers=None)
    return {"n": len(x), "outlier_share": 1 - inlier_share, "methods": rows,
            "select": {"bic_k_inliers": int(on_inliers.best_bic),
                       "bic_k_with_background": int(with_outliers.best_bic),
                       "bic_k_without_background": int(plain_sel.best_bic),
                       "met": abs(int(with_outliers.best_bic) - int(on_inliers.best_bic)) <= 1}}


def main(quick: bool = False) -> dict:
    cases = [(600, 0.05)] if quick else [(2000, 0.05), (2000, 0.10)]
    results = [_case(n, share, quick, seed=i) for i, (n, share) in enumerate(cases)]
    summary = {
        "quick": quick,
        "max_abs_difference_nats": max(abs(r["difference"]) for c in results
                                       for r in c["methods"].values()),
        "density_target_met": all(r["met"] for c in results for r in c["methods"].values()),
        "select_target_met": all(c["select"]["met"] for c in results),
    }
    write_result(NAME, {"cases": results, "summary": summary})
    return {"cases": results, "summary": summary}


if __name__ == "__main__":
    import json
    import sys

    import jax

    jax.config.update("jax_enable_x64", True)
    print(json.dumps(main("--quick" in sys.argv), indent=2, default=float))
