"""Gibbs against NUTS: min bulk ESS per second and max R-hat, compile excluded for both.

Cases (Gibbs and NUTS at their defaults, the same prior, the default prior [N-24]):

- ``toy-d1``, ``toy-d2``: the thesis's scenario 1 (Table 6.1), N = 1000, K = 2 (well separated;
  for D = 1 the first coordinate);
- ``overlap-k4``: an NLOS-like sample of N = 2000 from four overlapping components (LOS
  N(0, 4^2) 55 %, NLOS N(11, 6.5^2) 24 %, N(25, 10.5^2) 14 %, N(44, 19^2) 7 %), K = 4;
- ``demo-serving``, ``demo-neighbour``: the TOA errors of the demo campaign (``toapos simulate
  campaign --seed 0`` then ``toapos errors``), role serving (N = 1080) and neighbour
  (N = 2160), K = 4.

Per case and sampler: wall seconds of a second call with the same shapes (the first call, with
compilation, is reported apart), the minimum bulk ESS over the label-aligned parameters and over
the label-invariant summaries (total log-likelihood, mixture log-density at fixed points; ArviZ's
estimators), the maximum R-hat of both, and ESS/s.  Gibbs runs the default kernel ("joint":
Algorithm-6 sweeps plus label-symmetrised independence MH moves on (psi, w0) [N-51]), the older
"imh" [N-37] and Algorithm 6 alone ("alg6", the thesis's reference); NUTS runs with sequential
and vectorized chains and the better one is the reference.  Both samplers fit the same model,
the library default of ``toapos.fit_mixture``: the mixture plus the uniform outlier background
[N-36] (``--no-background``: the plain mixture for both).  The ratio is Gibbs's min bulk ESS/s
(parameters and invariants, whichever is lower) over NUTS's.  Targets (issue 12): on the
overlapping K = 4 case and the demo's errors, Gibbs max R-hat <= 1.01 and ESS/s >= 5x NUTS's.
On those cases the default kernel is also run with 4x the kept draws (``joint-4x``: what R-hat
the default sampler reaches with a longer run).  Sizes are each kernel's defaults: "joint" 16
chains x (500 warm-up + 500 kept draws, each the last of 8 iterations) [N-66], "imh" and "alg6"
8 x (500 + 1000) (alg6: 100 warm-up); NUTS 2 x (500 + 500).
"""

from __future__ import annotations

import tempfile

import jax
import numpy as np

from benchmarks._common import timed, write_result

NAME = "gibbs_nuts"


def _toy(dim: int, n: int = 1000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mu = np.array([[1.0, 2.0], [-2.0, 1.0]])
    sd = np.sqrt(np.array([1.0, 0.25]))
    s = rng.random(n) < 0.5
    x = mu[s.astype(int)] + sd * rng.normal(size=(n, 2))
    return x[:, 0] if dim == 1 else x


def _overlap(n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = np.array([0.55, 0.24, 0.14, 0.07])
    mu, sd = np.array([0.0, 11.0, 25.0, 44.0]), np.array([4.0, 6.5, 10.5, 19.0])
    s = rng.choice(4, size=n, p=w)
    return mu[s] + sd[s] * rng.normal(size=n)


def _demo_errors() -> dict[str, np.ndarray]:
    """TOA errors of the demo campaign by role (what ``toapos simulate`` + ``errors`` write)."""
    from toapos.analysis.campaign import write_campaign
    from toapos.io import errors_from_log, read_log
    from toapos.models.campaign import CampaignConfig, simulate_campaign

    with tempfile.TemporaryDirectory() as tmp:
        paths = write_campaign(simulate_campaign(CampaignConfig(), seed=0), tmp)
        log = read_log(paths["measurements.csv"], paths["stations.csv"])
    err = errors_from_log(log)
    toa = err[err["kind"] == "toa"]
    return {role: toa.loc[toa["role"] == role, "error_m"].to_numpy(np.float64)
            for role in ("serving", "neighbour")}


def _diag(fit) -> dict:
    i = fit.info
    return {"r_hat_max": i["r_hat_max"], "r_hat_max_invariant": i["r_hat_max_invariant"],
            "ess_bulk_min": i["ess_bulk_min"],
            "ess_bulk_min_invariant": i["ess_bulk_min_invariant"]}


def _record(t: dict, **extra) -> dict:
    f = t["result"]
    rec = {"first_call_s": t["first_call_s"], "run_s": t["run_s"],
           "draws": int(np.prod(f.samples["weights"].shape[:2])), **_diag(f), **extra}
    ess = min(rec["ess_bulk_min"], rec["ess_bulk_min_invariant"])
    rec["ess_per_s"] = ess / t["run_s"]
    rec["r_hat_worst"] = max(rec["r_hat_max"], rec["r_hat_max_invariant"])
    return rec


KERNELS = ("joint", "imh", "alg6")


def _one(name: str, x: np.ndarray, k: int, quick: bool, outliers: str | None = "uniform",
         long: bool = False, kernels: tuple[str, ...] = KERNELS,
         repeats: int | None = None) -> dict:
    from toapos.inference.gibbs import default_sizes, fit_mixture_gibbs
    from toapos.inference.mixture_fit import validate_data
    from toapos.inference.nuts import fit_nuts

    repeats = (1 if quick else 3) if repeats is None else repeats
    ident = lambda f: f  # noqa: E731 - fits are host objects, nothing to block on
    xv = validate_data(x, k)
    out = {"case": name, "num_points": int(xv.shape[0]), "dim": int(xv.shape[1]),
           "num_components": k}
    sizes = {"num_warmup": 100, "num_samples": 200} if quick else {}
    gibbs = {}
    for kernel in kernels:
        gb = timed(fit_mixture_gibbs, xv, k, seed=0, kernel=kernel, repeats=repeats, block=ident,
                   outliers=outliers, **sizes)
        gibbs[kernel] = _record(gb, acceptance=gb["result"].info.get("acceptance"))
    if long:
        n_long = 4 * sizes.get("num_samples", default_sizes("joint")[1])
        gb = timed(fit_mixture_gibbs, xv, k, seed=0, kernel="joint", repeats=min(repeats, 1),
                   block=ident, outliers=outliers, **{**sizes, "num_samples": n_long})
        gibbs["joint-4x"] = _record(gb, acceptance=gb["result"].info.get("acceptance"))
    out["gibbs"] = gibbs
    nuts = {}
    nuts_sizes = {"num_warmup": 100, "num_samples": 100} if quick else {}
    for method in ("sequential", "vectorized"):
        nt = timed(fit_nuts, jax.random.PRNGKey(0), xv, k, chain_method=method,
                   repeats=repeats, block=ident, outliers=outliers, **nuts_sizes)
        f = nt["result"]
        nuts[method] = _record(nt, num_divergences=f.info["num_divergences"],
                               leapfrog_steps=int(np.sum(f.info["num_leapfrog"])
                                                  + np.sum(f.info["num_leapfrog_warmup"])))
    out["nuts"] = nuts
    best = max(nuts.values(), key=lambda r: r["ess_per_s"])
    for kernel, rec in gibbs.items():
        out[f"{kernel}_over_nuts_ess_per_s"] = rec["ess_per_s"] / best["ess_per_s"]
    out["vectorized_over_sequential_seconds"] = (nuts["vectorized"]["run_s"]
                                                 / nuts["sequential"]["run_s"])
    return out


CASES = ("toy-d1", "toy-d2", "overlap-k4", "demo-serving", "demo-neighbour")


def main(quick: bool = False, background: bool = True, cases: tuple[str, ...] = CASES,
         kernels: tuple[str, ...] = KERNELS, repeats: int | None = None,
         long: bool = True) -> dict:
    """All cases and kernels by default (``make bench``); ``cases`` / ``kernels`` / ``repeats``
    / ``long=False`` run a subset (the command line's ``--cases``, ``--kernels``,
    ``--repeats``, ``--no-long``)."""
    jax.config.update("jax_enable_x64", True)
    demo = _demo_errors() if any(c.startswith("demo") for c in cases) else {}
    data = {"toy-d1": lambda: (_toy(1), 2), "toy-d2": lambda: (_toy(2), 2),
            "overlap-k4": lambda: (_overlap(), 4),
            "demo-serving": lambda: (demo["serving"], 4),
            "demo-neighbour": lambda: (demo["neighbour"], 4)}
    chosen = [(name, *data[name]()) for name in cases]
    if quick:
        chosen = [("toy-d1", _toy(1, n=200), 2), ("overlap-k4", _overlap(n=400), 4)]
    outliers = "uniform" if background else None
    results = [_one(name, x, k, quick, outliers, long=long and not name.startswith("toy"),
                    kernels=kernels, repeats=repeats)
               for name, x, k in chosen]
    hard = [r for r in results if not r["case"].startswith("toy")]
    payload = {
        "cases": results,
        "outliers": outliers,
        "target": "overlapping K = 4 and demo errors: Gibbs max R-hat <= 1.01 (parameters and "
                  "label-invariant summaries) and min bulk ESS/s >= 5x NUTS's, compile excluded",
        "met": bool(hard) and "joint" in kernels and all(
            r["joint_over_nuts_ess_per_s"] >= 5 and r["gibbs"]["joint"]["r_hat_worst"] <= 1.01
            for r in hard),
        "cases_run": [r["case"] for r in results], "kernels_run": list(kernels),
        "repeats": repeats,
        "quick": quick,
    }
    write_result(NAME, payload)
    return payload


if __name__ == "__main__":
    import argparse
    import json

    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_gibbs_nuts")
    parser.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    parser.add_argument("--no-background", action="store_true",
                        help="the plain mixture for both samplers (default: with the background)")
    parser.add_argument("--cases", default=",".join(CASES),
                        help=f"comma-separated subset of {','.join(CASES)} (default: all)")
    parser.add_argument("--kernels", default=",".join(KERNELS),
                        help=f"comma-separated Gibbs kernels of {','.join(KERNELS)} (default: all)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed calls after the first (default 3; the fastest counts)")
    parser.add_argument("--no-long", action="store_true", help="skip the joint-4x runs")
    a = parser.parse_args()
    picked = {"cases": tuple(a.cases.split(",")), "kernels": tuple(a.kernels.split(","))}
    for what, allowed in (("cases", CASES), ("kernels", KERNELS)):
        if bad := [v for v in picked[what] if v not in allowed]:
            parser.error(f"--{what}: unknown {', '.join(bad)} (choose from {', '.join(allowed)})")
    result = main(a.quick, background=not a.no_background, repeats=a.repeats,
                  long=not a.no_long, **picked)
    print(json.dumps(result, indent=2, default=float))
    for r in result["cases"]:  # one line per case and sampler, for the BENCHMARKS.md table
        nuts = max(r["nuts"].values(), key=lambda v: v["ess_per_s"])
        for name, v in [*r["gibbs"].items(), ("nuts", nuts)]:
            ratio = v["ess_per_s"] / nuts["ess_per_s"]
            print(f"{r['case']:15s} {name:9s} run {v['run_s']:7.2f} s"
                  f"  first {v['first_call_s']:7.2f} s"
                  f"  R-hat {v['r_hat_max']:.3f} / {v['r_hat_max_invariant']:.3f}"
                  f"  ESS {v['ess_bulk_min']:6.0f} / {v['ess_bulk_min_invariant']:6.0f}"
                  f"  ESS/s {v['ess_per_s']:7.1f}  x NUTS {ratio:5.2f}")
