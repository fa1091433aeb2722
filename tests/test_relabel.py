"""Label alignment: random permutations of draws are undone (enumeration and Hungarian)."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from toapos.inference import relabel
from toapos.models.mixture import MixtureParams


def _draws(rng, k, s, d=2):
    means = np.arange(k)[:, None] * 3.0 + np.zeros(d)
    w = np.arange(1, k + 1) / np.sum(np.arange(1, k + 1))
    covs = np.stack([np.eye(d) * (1 + 0.1 * j) for j in range(k)])
    m = means[None] + 0.2 * rng.normal(size=(s, k, d))
    c = covs[None] * np.exp(0.05 * rng.normal(size=(s, k, 1, 1)))
    ww = w[None] + 0.01 * rng.normal(size=(s, k))
    truth = MixtureParams(jnp.asarray(ww), jnp.asarray(m), jnp.asarray(c))
    perms = np.stack([rng.permutation(k) for _ in range(s)])
    take = lambda a: jnp.asarray(np.stack([np.asarray(a)[i][perms[i]] for i in range(s)]))
    return truth, MixtureParams(*(take(a) for a in truth))


def test_permutations_enumerated():
    """K! distinct rows, each a rearrangement of 0..K-1 (so: every permutation once)."""
    for k in (1, 2, 3, 4):
        p = relabel.permutations(k)
        assert len(p) == math.factorial(k) and len({tuple(r) for r in p}) == len(p)
        np.testing.assert_array_equal(np.sort(p, axis=1), np.broadcast_to(np.arange(k), p.shape))


def test_alignment_undoes_permutations():
    rng = np.random.default_rng(0)
    for k in (3, 7):  # 3: enumeration in JAX; 7: Hungarian
        truth, shuffled = _draws(rng, k, 200)
        ref = jax.tree.map(lambda a: a[0], truth)
        align = jax.jit(relabel.align_draws) if k <= relabel.MAX_ENUMERATE else relabel.align_draws
        aligned, _ = align(shuffled, jnp.ones(2), reference=ref)
        for a, b in zip(aligned, truth, strict=True):
            np.testing.assert_allclose(a, b)
    # default reference (last draw) -> consistent labelling up to one global permutation
    truth, shuffled = _draws(rng, 3, 100)
    aligned, _ = jax.jit(relabel.align_draws)(shuffled, jnp.ones(2))
    order = np.argsort(np.asarray(aligned.means[0, :, 0]))
    np.testing.assert_allclose(np.asarray(aligned.means)[:, order], truth.means)


def test_relabel_chains_across_chains():
    rng = np.random.default_rng(1)
    truth, shuffled = _draws(rng, 2, 60)
    chains = jax.tree.map(lambda a: a.reshape((3, 20) + a.shape[1:]), shuffled)
    aligned, perms = jax.jit(relabel.relabel_chains)(chains, jnp.ones(2))
    assert perms.shape == (3, 20, 2)
    m = np.asarray(aligned.means).reshape(60, 2, 2)
    order = np.argsort(m[0, :, 0])
    np.testing.assert_allclose(m[:, order], truth.means)
