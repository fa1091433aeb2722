"""The grouped fit's set-up on the host: the same floors, backgrounds and gross outliers as the
traced defaults of :mod:`toapos.inference.em` (the oracle), padding ignored."""

import jax
import numpy as np
import pytest

from toapos.inference import em
from toapos.inference.batched import _padded, host_key, host_setup


@pytest.mark.parametrize("dim", [1, 2])
def test_host_setup_equals_the_traced_defaults(dim):
    rng = np.random.default_rng(5)
    groups = [rng.normal(0.0, 3.0, (n, dim)) for n in (7, 64, 100, 255)]
    groups[1][:5] = 3.4e5  # gross outliers (a counter wrap)
    groups.append(np.concatenate([np.zeros((30, dim)), rng.normal(0, 1, (10, dim))]))  # MAD 0
    x, w = _padded(groups, 256, 8)  # three padding groups copy group 0
    reg, bg, gross = host_setup(x, w)
    traced = jax.jit(jax.vmap(lambda a, b: (em.default_reg_covar(a, weights=b),
                                            em.default_background(a, b),
                                            em.gross_outliers(a, b))))
    reg_j, bg_j, gross_j = traced(x, w)
    np.testing.assert_allclose(reg, reg_j, rtol=1e-14)
    np.testing.assert_array_equal(gross, gross_j)
    assert gross[1].sum() == 5 and not gross[:, 200:].any()
    for a, b in zip(bg, bg_j, strict=True):
        assert np.shape(a) == np.shape(b)
        np.testing.assert_allclose(a, b, rtol=1e-14)


def test_host_key_is_prngkey():
    for seed in (0, 1, 7, 2**31 + 5, 2**32 - 1):
        np.testing.assert_array_equal(host_key(seed), jax.random.PRNGKey(seed))
    np.testing.assert_array_equal(host_key(-3), jax.random.PRNGKey(-3))
