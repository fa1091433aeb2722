"""The full Gaussian-mixture study: 3 scenarios x 500 runs x N = 1000, EM + Gibbs + QB.

Target: <= 120 s on 2 cores (everything: simulation, Fisher floors, the 4,500 fits, the metric;
the report's figures are not included).  ``--quick`` runs 3 x 20 runs.
"""

from __future__ import annotations

import time

from benchmarks._common import write_result


def main(quick: bool = False) -> dict:
    from toapos.analysis.studies.mixtures import StudyConfig, run

    cfg = StudyConfig(runs=20 if quick else 500, size=1000,
                      fisher_samples=20_000 if quick else 200_000)
    t0 = time.perf_counter()
    result = run(cfg, quiet=True)
    total = time.perf_counter() - t0
    table = {f"scenario{r['scenario']}_{r['group']}": {m: r.get(m) for m in ("em", "gibbs", "qb")}
             | {"floor": r["floor"]} for r in result.table}
    payload = {
        "runs": cfg.runs, "size": cfg.size, "methods": list(cfg.methods),
        "total_s": total, "target_s": 120.0, "stage_seconds": result.seconds,
        "mse": table,
    }
    write_result("bench_study_mixtures", payload)
    return {k: v for k, v in payload.items() if k != "mse"}


if __name__ == "__main__":  # pragma: no cover
    import sys

    import jax

    jax.config.update("jax_enable_x64", True)
    print(main(quick="--quick" in sys.argv))
