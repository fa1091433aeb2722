"""Benchmark of the CLI's persistent compilation cache: the same command twice, fresh processes.

For ``toapos select``, ``toapos fit`` and ``toapos locate`` (robust ML with the fitted density) on
the errors / the log of a simulated campaign: wall time of the first run with an empty cache
directory (``TOAPOS_CACHE_DIR``, everything compiled and written), of the second run of the same
command (everything read back), and of a run with the cache off (``TOAPOS_NO_CACHE=1``) as the
reference.  Each run is a fresh ``python -m toapos.cli`` subprocess, as a user's shell runs it, so
the interpreter start-up and imports are part of every number.  Target: second / first <= 0.4.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import write_result


def _run(args: list[str], env: dict, cwd: Path) -> float:
    """Wall time [s] of ``toapos ARGS`` in a fresh interpreter; raises on a non-zero exit."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "toapos.cli", *args, "--quiet"], cwd=cwd,
                          env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"toapos {' '.join(args)} failed ({proc.returncode}): {proc.stderr}")
    return seconds


def _env(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("TOAPOS_NO_CACHE", "TOAPOS_CACHE_DIR")}
    env.update(extra)
    return env


def main(quick: bool = False) -> dict:
    max_k = 3 if quick else 6
    with tempfile.TemporaryDirectory(prefix="toapos-bench-cache-") as tmp:
        work = Path(tmp)
        off = _env(TOAPOS_NO_CACHE="1")
        _run(["simulate", "campaign", "--out", "camp", "--seed", "1"], off, work)
        _run(["errors", "camp/measurements.csv", "--stations", "camp/stations.csv",
              "--out", "errors.csv"], off, work)
        _run(["fit", "errors.csv", "--columns", "error_m", "--where", "kind=toa",
              "--components", "3", "--out", "model.json"], off, work)
        commands = {
            "select": ["select", "errors.csv", "--columns", "error_m", "--where", "kind=toa",
                       "--max-components", str(max_k), "--method", "em", "--out", "sel.json"],
            "fit": ["fit", "errors.csv", "--columns", "error_m", "--where", "kind=toa",
                    "--group-by", "role", "--components", "3", "--method", "em",
                    "--out", "fit.json"],
            "locate": ["locate", "camp/measurements.csv", "--stations", "camp/stations.csv",
                       "--estimator", "ml", "--error-model", "model.json", "--out", "ml.csv"],
        }
        rows = {}
        for name, args in commands.items():
            cache = work / f"cache-{name}"
            on = _env(TOAPOS_CACHE_DIR=str(cache))
            no_cache = _run(args, off, work)
            first = _run(args, on, work)
            second = _run(args, on, work)
            files = [p for p in cache.rglob("*") if p.is_file()]
            rows[name] = {
                "command": "toapos " + " ".join(args),
                "no_cache_s": no_cache,
                "first_s": first,
                "second_s": second,
                "ratio_second_over_first": second / first,
                "ratio_second_over_no_cache": second / no_cache,
                "cache_entries": len(files),
                "cache_mb": sum(p.stat().st_size for p in files) / 2**20,
            }
    payload = {"commands": rows, "target_ratio": 0.4}
    write_result("cli_cache", payload)
    return payload


if __name__ == "__main__":
    import json

    print(json.dumps(main("--quick" in sys.argv), indent=2, default=float))
