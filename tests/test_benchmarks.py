"""Every benchmark runs at tiny sizes (``--quick``) and writes its result file (STYLE.md 15)."""

import importlib
import json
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
    assert isinstance(summary, dict)
    files = list(tmp_path.glob("*.json"))
    assert len(files) == 1
    payload = json.loads(files[0].read_text())
    assert payload["machine"]["jax"]
