"""Gibbs (Algorithm 6) and QB (Algorithm 7) against NUTS on N = 1000, K = 2, D = 1 and D = 2.

Reports wall seconds (first call with compilation apart from the best of the repeats) and the
minimum bulk ESS per second over all parameters (weights, means, unique covariance entries;
ArviZ's rank-normalised bulk ESS of the label-aligned draws) for Gibbs and NUTS, and their ratio
(target of issue 3: Gibbs at least 20x NUTS).  Also NUTS with NumPyro's lock-step "vectorized"
chains against the default "sequential" ones.

Data: the thesis's scenario 1 (Table 6.1): mu = (1, 2), (-2, 1), Sigma = diag(1, 0.25), pi = 0.5;
for D = 1 the first coordinate.  Samplers at their defaults: Gibbs 8 chains x (100 + 1000),
NUTS 2 chains x (500 + 500), the same prior (SPEC 8.4 defaults).
"""

from __future__ import annotations

import jax
import numpy as np

from benchmarks._common import timed, write_result

NAME = "gibbs_nuts"


def _data(dim: int, n: int = 1000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mu = np.array([[1.0, 2.0], [-2.0, 1.0]])
    sd = np.sqrt(np.array([1.0, 0.25]))
    s = rng.random(n) < 0.5
    x = mu[s.astype(int)] + sd * rng.normal(size=(n, 2))
    return x[:, 0] if dim == 1 else x


def _ess_min(fit) -> float:
    from toapos.analysis.diagnostics import summary_table

    return float(min(r["ess_bulk"] for r in summary_table(fit) if np.isfinite(r["ess_bulk"])))


def _one(dim: int, quick: bool) -> dict:
    from toapos.inference.mixture_fit import fit_mixture
    from toapos.inference.nuts import fit_nuts

    x = _data(dim)
    repeats = 1 if quick else 3
    ident = lambda f: f  # noqa: E731 - fits are host objects, nothing to block on
    out = {"dim": dim, "num_points": int(x.shape[0]), "num_components": 2}

    qb = timed(fit_mixture, x, 2, method="qb", seed=0, repeats=repeats, block=ident)
    out["qb"] = {"first_call_s": qb["first_call_s"], "run_s": qb["run_s"],
                 "iterations": qb["result"].num_iterations}

    gb = timed(fit_mixture, x, 2, method="gibbs", seed=0, repeats=repeats, block=ident)
    g_ess = _ess_min(gb["result"])
    out["gibbs"] = {"first_call_s": gb["first_call_s"], "run_s": gb["run_s"],
                    "draws": int(np.prod(gb["result"].samples["weights"].shape[:2])),
                    "ess_bulk_min": g_ess, "ess_per_s": g_ess / gb["run_s"]}

    nuts = {}
    for method in ("sequential", "vectorized"):
        nt = timed(fit_nuts, jax.random.PRNGKey(0), x, 2, chain_method=method,
                   repeats=repeats, block=ident)
        f = nt["result"]
        ess = _ess_min(f)
        nuts[method] = {"first_call_s": nt["first_call_s"], "run_s": nt["run_s"],
                        "draws": int(np.prod(f.samples["weights"].shape[:2])),
                        "ess_bulk_min": ess, "ess_per_s": ess / nt["run_s"],
                        "num_divergences": f.info["num_divergences"],
                        "leapfrog_steps": int(np.sum(f.info["num_leapfrog"])
                                              + np.sum(f.info["num_leapfrog_warmup"]))}
    out["nuts"] = nuts
    best = max(nuts.values(), key=lambda r: r["ess_per_s"])
    out["gibbs_over_nuts_ess_per_s"] = out["gibbs"]["ess_per_s"] / best["ess_per_s"]
    out["gibbs_over_nuts_seconds"] = best["run_s"] / out["gibbs"]["run_s"]
    out["vectorized_over_sequential_seconds"] = nuts["vectorized"]["run_s"] / nuts["sequential"][
        "run_s"]
    return out


def main(quick: bool = False) -> dict:
    jax.config.update("jax_enable_x64", True)
    cases = [_one(d, quick) for d in (1, 2)]
    payload = {
        "cases": cases,
        "target": "Gibbs min-bulk-ESS/s at least 20x NUTS",
        "met": all(c["gibbs_over_nuts_ess_per_s"] >= 20 for c in cases),
        "quick": quick,
    }
    write_result(NAME, payload)
    return payload


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(main("--quick" in sys.argv), indent=2, default=float))
