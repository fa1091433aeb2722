"""The two builds of toapos.locate's programs (small chunks without LLVM's passes [N-50])."""

import numpy as np

from benchmarks._synthetic import pentagon_snapshots
from toapos.analysis import locate as loc


def test_small_chunk_build_agrees_with_the_default_build(monkeypatch):
    """Oracle: the same chunks compiled with XLA's defaults (``_QUICK_ROWS = 0``) [N-50]."""
    log, truth, _ = pentagon_snapshots(np.random.default_rng(3), 12, share=0.0)
    quick = loc.locate(log, estimator="gn")
    monkeypatch.setattr(loc, "_QUICK_ROWS", 0)
    default = loc.locate(log, estimator="gn")
    assert (quick["status"] == "ok").all()
    np.testing.assert_allclose(quick[["x_m", "y_m"]], default[["x_m", "y_m"]], rtol=0,
                               atol=1e-6)
    np.testing.assert_allclose(quick[["cov_xx", "cov_xy", "cov_yy"]],
                               default[["cov_xx", "cov_xy", "cov_yy"]], rtol=1e-8, atol=1e-9)
    assert np.abs(quick["iterations"] - default["iterations"]).max() <= 1
    # and they are positions: within a few sigma (5 m) of the truth
    assert np.hypot(*(quick[["x_m", "y_m"]].to_numpy() - truth).T).max() < 40.0


def test_builds_chosen_by_chunk_size(monkeypatch):
    """Chunks of at most ``_QUICK_ROWS`` epochs take the quick build, larger ones the default."""
    seen = []
    real = loc.jax.jit

    def spy(fn, **kw):
        jitted = real(fn, **kw)
        return lambda *a, **k: (seen.append(bool(kw.get("compiler_options"))), jitted(*a, **k))[1]

    monkeypatch.setattr(loc.jax, "jit", spy)
    run = loc._jit(lambda y: y.sum())
    run(np.ones((loc._QUICK_ROWS, 2)))
    run(np.ones((loc._QUICK_ROWS + 1, 2)))
    assert seen == [True, False]
