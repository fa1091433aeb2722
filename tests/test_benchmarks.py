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


@pytest.mark.slow  # statistical: 400,000 draws against box integrals of the density
def test_bayes_reference_pair_density_is_the_campaign_generators_law():
    """The reference's exact (TOF error, TDOA error) density against the generator itself:
    box probabilities integrated from the density equal the frequencies of 400,000 pairs drawn
    by the campaign's own state and error draws, within 4.5 binomial sd."""
    import numpy as np

    from benchmarks._bayes_reference import PairDensity
    from toapos.models import campaign as cp

    cfg = cp.CampaignConfig()
    rng = np.random.default_rng(3)
    n, p_s, p_n = 400_000, 0.3, 0.45
    lab_s = cp._draw_labels(rng, np.full(n, p_s), cfg.multipath_probability)
    lab_n = cp._draw_labels(rng, np.full(n, p_n), cfg.multipath_probability)
    e_s, u_s = cp._draw_errors(rng, cfg.downlink, lab_s), cp._draw_errors(rng, cfg.uplink, lab_s)
    e_n = cp._draw_errors(rng, cfg.downlink, lab_n)
    a, b = e_s + u_s, e_n - e_s
    density = PairDensity(cfg)
    step = 0.5
    for (a0, a1), (b0, b1) in [((-10, 10), (-10, 10)), ((20, 60), (-40, 0)),
                               ((-5, 15), (15, 45)), ((60, 140), (-80, 20))]:
        ga, gb = np.meshgrid(np.arange(a0, a1, step) + step / 2, np.arange(b0, b1, step) + step / 2)
        prob = density(ga.ravel(), gb.ravel(), np.full(ga.size, p_s),
                       np.full(ga.size, p_n)).sum() * step**2
        freq = np.mean((a >= a0) & (a < a1) & (b >= b0) & (b < b1))
        sd = np.sqrt(prob * (1 - prob) / n)
        assert abs(freq - prob) <= 4.5 * sd + 1e-4, ((a0, a1, b0, b1), freq, prob)
