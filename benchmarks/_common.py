"""Shared benchmark plumbing: machine description, timing with compile time apart, result files."""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def machine() -> dict:
    """The facts a reader needs to compare numbers: versions, CPU count, platform."""
    import jax
    import numpy as np

    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
    }


def timed(fn: Callable, *args, repeats: int = 3, block=None, **kwargs) -> dict:
    """Time ``fn``: the first call (compile + run) apart from the best of ``repeats`` later calls.

    ``block`` maps the result to something to wait on (default: ``jax.block_until_ready``).
    """
    import jax

    block = block or jax.block_until_ready
    t0 = time.perf_counter()
    out = block(fn(*args, **kwargs))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = block(fn(*args, **kwargs))
        runs.append(time.perf_counter() - t0)
    # repeats=0: one timed call, compilation included (for runs too long to repeat)
    return {"first_call_s": first, "run_s": min(runs) if runs else first, "runs_s": runs,
            "result": out}


def write_result(name: str, payload: dict) -> Path:
    """Write ``benchmarks/results/NAME.json`` with the machine description attached."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = {"benchmark": name, "machine": machine(), **payload}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float) + "\n")
    os.replace(tmp, path)
    return path
