"""Test set-up: CPU only, float64 for oracle comparisons, fixed seeds, headless matplotlib."""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# the CLI's persistent compilation cache stays off: tests never write to the user's cache
# (subprocesses inherit this; tests of the cache set their own directory)
os.environ["TOAPOS_NO_CACHE"] = "1"
# the tests' programs are compiled without LLVM's optimisation passes: the same XLA programs
# (HLO), a third less compile CPU, and compilation is most of the suite's time.  The product
# and the benchmarks keep XLA's defaults (as does a run with its own backend level in
# XLA_FLAGS).  Set before JAX starts its backend; subprocesses and the Dask test workers
# inherit it.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from jax.experimental.compilation_cache import compilation_cache  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session", autouse=True)
def shared_compilation_cache(tmp_path_factory):
    """With ``pytest -n``, the workers of one run share JAX's persistent compilation cache.

    A program compiled by one worker (the same EM, Gibbs or NUTS shapes recur across test
    files, which ``--dist loadfile`` spreads over the workers) is read by the other instead of
    compiled again.  The directory is in the run's temporary root, shared by its workers and
    removed with it by pytest's own clean-up; nothing is written outside it, and a run without
    workers keeps the in-process cache only.
    """
    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield None
        return
    path = tmp_path_factory.getbasetemp().parent / "jax-compilation-cache"
    path.mkdir(exist_ok=True)
    settings = {"jax_compilation_cache_dir": str(path),
                "jax_persistent_cache_min_compile_time_secs": 0.5,
                "jax_persistent_cache_min_entry_size_bytes": 0}
    before = {name: getattr(jax.config, name) for name in settings}
    for name, value in settings.items():
        jax.config.update(name, value)
    compilation_cache.reset_cache()  # a program compiled before this point checked it as off
    yield path
    for name, value in before.items():
        jax.config.update(name, value)
    compilation_cache.reset_cache()


@pytest.fixture
def rng():
    """A NumPy generator with a fixed seed."""
    return np.random.default_rng(20261213)


@pytest.fixture
def key():
    """A JAX PRNG key with a fixed seed."""
    return jax.random.PRNGKey(20261213)


def _check_png(path, min_pixels=(300, 200)):
    """A written figure is a PNG with something drawn: at least ``min_pixels`` (width, height),
    several colours, and between 0.2 % and 98 % of its pixels inked (not white) -- a blank or
    an all-black canvas fails.  Returns the image ``(height, width, channels)`` in [0, 1]."""
    import matplotlib.image

    path = Path(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = matplotlib.image.imread(path)
    h, w = img.shape[:2]
    assert w >= min_pixels[0] and h >= min_pixels[1], f"{path}: {w} x {h} pixels"
    rgb = img[..., :3].reshape(-1, 3)
    inked = float(np.mean(rgb.min(axis=1) < 0.95))
    assert 0.002 < inked < 0.98, f"{path}: {100 * inked:.2f} % of the pixels inked"
    assert len(np.unique((rgb * 255).round().astype(np.uint8), axis=0)) >= 8, \
        f"{path}: fewer than 8 colours"
    return img


@pytest.fixture
def check_png():
    """:func:`_check_png`: a figure file holds a drawn image (not only: the file exists)."""
    return _check_png
