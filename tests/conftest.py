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

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def rng():
    """A NumPy generator with a fixed seed."""
    return np.random.default_rng(20261213)


@pytest.fixture
def key():
    """A JAX PRNG key with a fixed seed."""
    return jax.random.PRNGKey(20261213)
