"""Label switching: align mixture draws to a reference by the best permutation of components.

The mixture likelihood is invariant to permuting the components, so Gibbs/NUTS chains visit
K! symmetric copies of each mode and a raw posterior mean mixes them.  Before any summary every
draw is relabelled by the permutation that minimises its distance to a reference draw
([A-16]): the reference is first the last draw, then (Stephens-style fixed point) the mean of the
aligned draws, repeated until no label changes (at most ``num_rounds`` rounds).

Distance between draw component j and reference component k (data scale ``s`` per dimension)::

    |(mu_j - mu_k)/s|^2 + |(Sigma_j - Sigma_k)/(s s^T)|_F^2 + (pi_j - pi_k)^2

It is additive over components, so for K <= 6 all K! permutations are enumerated
(``itertools.permutations``, vectorised in JAX); for larger K each draw is solved as a linear
assignment (scipy's Hungarian algorithm, host side).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from toapos.models.mixture import MixtureParams

__all__ = [
    "align_draws",
    "align_labels",
    "align_to_reference",
    "cost_matrix",
    "permutations",
    "relabel_chains",
]

MAX_ENUMERATE = 6


def permutations(num_components: int) -> np.ndarray:
    """All K! permutations of ``range(K)``, shape ``(K!, K)`` (K small)."""
    return np.array(list(itertools.permutations(range(num_components))), dtype=np.int32)


def cost_matrix(draws: MixtureParams, reference: MixtureParams, scale: Array) -> Array:
    """``C[s, j, k]`` = distance of draw s's component j to reference component k.

    Args:
        draws: batched params, leading axis ``num_draws``.
        reference: single params.
        scale: ``(D,)`` per-dimension data scale (e.g. the sample standard deviation).
    """
    dmu = (draws.means[:, :, None, :] - reference.means[None, None]) / scale
    s2 = scale[:, None] * scale[None, :]
    dcov = (draws.covariances[:, :, None] - reference.covariances[None, None]) / s2
    dw = draws.weights[:, :, None] - reference.weights[None, None, :]
    return jnp.sum(dmu**2, -1) + jnp.sum(dcov**2, (-1, -2)) + dw**2


def _permute(draws: MixtureParams, perm: Array) -> MixtureParams:
    """Apply per-draw permutations ``perm (S, K)``: new component k = old component perm[k]."""
    take = jax.vmap(lambda a, p: a[p])
    return MixtureParams(*(take(a, perm) for a in draws))


def align_to_reference(draws: MixtureParams, reference: MixtureParams, scale: Array):
    """Relabel each draw by the permutation closest to ``reference`` (pure JAX, K <= 6).

    Returns:
        ``(aligned_draws, perms (S, K))``.
    """
    k = reference.weights.shape[0]
    perms = jnp.asarray(permutations(k))  # (P, K)
    cost = cost_matrix(draws, reference, scale)  # (S, K, K)
    total = jnp.sum(cost[:, perms, jnp.arange(k)], axis=-1)  # (S, P): sum_k C[perm[k], k]
    best = perms[jnp.argmin(total, axis=1)]
    return _permute(draws, best), best


def _align_hungarian(draws: MixtureParams, reference: MixtureParams, scale):
    from scipy.optimize import linear_sum_assignment

    cost = np.asarray(cost_matrix(draws, reference, scale))
    perms = np.empty(cost.shape[:2], dtype=np.int32)
    for s in range(cost.shape[0]):
        rows, cols = linear_sum_assignment(cost[s])  # rows: draw comps, cols: reference comps
        perms[s, cols] = rows
    perms = jnp.asarray(perms)
    return _permute(draws, perms), perms


def _mean(draws: MixtureParams) -> MixtureParams:
    return jax.tree.map(lambda a: jnp.mean(a, axis=0), draws)


def align_draws(draws: MixtureParams, scale: Array, *, reference: MixtureParams | None = None,
                num_rounds: int = 10) -> tuple[MixtureParams, Array]:
    """Align a flat batch of draws (leading axis ``S``) to a common labelling.

    Reference: ``reference`` if given, else the last draw; then ``num_rounds - 1`` times the mean
    of the aligned draws (a fixed-point iteration).  Pure JAX
    for K <= 6 (jit/vmap-able); Hungarian on the host otherwise.

    Returns:
        ``(aligned, perms (S, K))`` where ``perms`` maps the original labels.
    """
    k = draws.weights.shape[-1]
    ref = jax.tree.map(lambda a: a[-1], draws) if reference is None else reference
    if k > MAX_ENUMERATE:
        aligned, perms = _align_hungarian(draws, ref, scale)
        for _ in range(num_rounds - 1):
            again, p2 = _align_hungarian(draws, _mean(aligned), scale)
            if bool(jnp.all(p2 == perms)):
                break
            aligned, perms = again, p2
        return aligned, perms

    # K <= 6: enumerate the K! permutations on feature rows [mu/s, vec(Sigma/(s s^T)), pi], whose
    # squared Euclidean distance is exactly cost_matrix's metric; stop as soon as no label
    # changes (further rounds are no-ops at a fixed point).
    all_perms = jnp.asarray(permutations(k))  # (K!, K)
    feats = _features(draws, scale)  # (S, K, F)

    def best(r):
        cost = jnp.sum((feats[:, :, None, :] - r[None, None]) ** 2, axis=-1)  # (S, j, k)
        total = jnp.sum(cost[:, all_perms, jnp.arange(k)], axis=-1)  # (S, K!)
        return all_perms[jnp.argmin(total, axis=1)]

    def mean_ref(p):
        return jnp.mean(jnp.take_along_axis(feats, p[:, :, None], axis=1), axis=0)

    perms = best(_features(ref, scale))
    if num_rounds > 1:
        def cond(state):
            done, p_old, p = state
            return (done < num_rounds) & jnp.any(p_old != p)

        def body(state):
            done, _, p = state
            return done + 1, p, best(mean_ref(p))

        _, _, perms = jax.lax.while_loop(cond, body,
                                         (jnp.asarray(2), perms, best(mean_ref(perms))))
    return _permute(draws, perms), perms


def _features(params: MixtureParams, scale: Array) -> Array:
    """``(..., K, D + D^2 + 1)`` rows [mu/s, vec(Sigma/(s s^T)), pi] of each component."""
    d = params.means.shape[-1]
    s2 = scale[:, None] * scale[None, :]
    covs = (params.covariances / s2).reshape(params.covariances.shape[:-2] + (d * d,))
    return jnp.concatenate([params.means / scale, covs, params.weights[..., None]], axis=-1)


def relabel_chains(samples: MixtureParams, scale: Array, reference: MixtureParams | None = None):
    """Align draws of shape ``(num_chains, num_draws, K, ...)`` jointly across chains.

    The default reference is the last draw of the first chain.
    """
    c, s = samples.weights.shape[:2]
    flat = jax.tree.map(lambda a: a.reshape((c * s,) + a.shape[2:]), samples)
    if reference is None:
        reference = jax.tree.map(lambda a: a[0, -1], samples)
    aligned, perms = align_draws(flat, scale, reference=reference)
    unflat = jax.tree.map(lambda a: a.reshape((c, s) + a.shape[1:]), aligned)
    return unflat, perms.reshape(c, s, -1)


def align_labels(
    samples: dict[str, np.ndarray], *, reference: int = 0, scale=None
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Relabel a flat dict of mixture draws into one labelling (:func:`align_draws`).

    The dict form of :func:`align_draws` (NUTS uses it): best permutation against a reference,
    refreshed as the mean of the aligned draws until no label changes, started at draw
    ``reference`` (NUTS: the highest-posterior draw).

    Args:
        samples: ``weights (M, K)``, ``means (M, K, D)``, ``covariances (M, K, D, D)``.
        reference: index of the draw used as the first reference.
        scale: ``(D,)`` per-dimension scale of the distance (default: the standard deviation of
            the draws' mixture means, or 1).

    Returns:
        ``(aligned, perms)``: the relabelled draws (same shapes) and ``perms (M, K)`` with
        ``aligned[m, k] = samples[m, perms[m, k]]``.
    """
    draws = MixtureParams(*(jnp.asarray(samples[n]) for n in ("weights", "means", "covariances")))
    if scale is None:
        spread = jnp.std(draws.means.reshape(-1, draws.means.shape[-1]), axis=0)
        scale = jnp.where(spread > 0, spread, 1.0)
    ref = MixtureParams(*(a[reference] for a in draws))
    aligned, perms = align_draws(draws, jnp.asarray(scale), reference=ref)
    out = {
        n: np.asarray(a) for n, a in zip(("weights", "means", "covariances"), aligned, strict=True)
    }
    return out, np.asarray(perms)
