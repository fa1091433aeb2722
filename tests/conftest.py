"""Test set-up: CPU only, float64 for oracle comparisons, fixed seeds, headless matplotlib."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# the CLI's persistent compilation cache stays off: tests never write to the user's cache
# (subprocesses inherit this; tests of the cache set their own directory)
os.environ["TOAPOS_NO_CACHE"] = "1"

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
