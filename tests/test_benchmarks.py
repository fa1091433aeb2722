"""Every benchmark runs at tiny sizes (``--quick``) and writes what it returns to its file."""

import importlib
import json
import math
import pkgutil

import pytest

import benchmarks
from benchmarks import _common

NAMES = sorted(m.name for m in pkgutil.iter_modules(benchmarks.__path__)
               if m.name.startswith("bench_"))


def test_timed_separates_the_first_call():
    calls = []
    out = _common.timed(lambda: calls.append(1) or len(calls), repeats=2, block=lambda r: r)
    assert calls == [1, 1, 1] and out["result"] == 3 and len(out["runs_s"]) == 2
    once = _common.timed(lambda: 7, repeats=0, block=lambda r: r)
    assert once["run_s"] == once["first_call_s"] and once["result"] == 7


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_benchmark_quick(name, tmp_path, monkeypatch):
    monkeypatch.setattr(_common, "RESULTS", tmp_path)
    mod = importlib.import_module(f"benchmarks.{name}")
    summary = mod.main(quick=True)
    files = list(tmp_path.glob("*.json"))
    assert len(files) == 1
    payload = json.loads(files[0].read_text())
    assert payload["benchmark"] == files[0].stem and payload["machine"]["jax"]
    # what main returns is what the file holds: its keys with the same values (after the JSON
    # round trip; NaN compared as NaN), at the top level or as the file's "summary"
    got = json.loads(json.dumps(summary, default=float))
    assert got and (_same(got, {k: payload.get(k) for k in got})
                    or _same(got, payload.get("summary"))), sorted(got)


def _same(a, b) -> bool:
    """Equal JSON values, NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b
