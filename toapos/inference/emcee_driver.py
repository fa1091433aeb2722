"""Affine-invariant ensemble sampling with emcee: the gradient-free baseline.

:func:`sample_emcee` drives ``emcee.EnsembleSampler`` (stretch move, Goodman & Weare 2010) on a
JAX log-density evaluated for the whole ensemble at once (``vmap`` + ``jit``, emcee's
``vectorize=True``), so its cost per step is one compiled call.  Used for the position posterior
(:mod:`toapos.models.position`) and for checking NUTS.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

__all__ = ["EnsembleResult", "sample_emcee"]


class EnsembleResult(NamedTuple):
    """emcee output after burn-in.

    Attributes:
        samples: ``(num_steps - num_burn, num_walkers, dim)`` chain.
        log_prob: ``(num_steps - num_burn, num_walkers)`` log-density of each draw.
        acceptance: ``(num_walkers,)`` acceptance fractions.
        autocorr_time: ``(dim,)`` integrated autocorrelation time [steps] (emcee's estimate,
            ``quiet=True``: may be unreliable for short chains).
    """

    samples: np.ndarray
    log_prob: np.ndarray
    acceptance: np.ndarray
    autocorr_time: np.ndarray

    def flat(self) -> np.ndarray:
        """All kept draws ``(num_draws, dim)``."""
        return self.samples.reshape(-1, self.samples.shape[-1])

    def effective_sample_size(self) -> np.ndarray:
        """ESS per dimension, num_draws / tau."""
        n = self.samples.shape[0] * self.samples.shape[1]
        return n / np.maximum(self.autocorr_time, 1.0)


def sample_emcee(
    seed: int,
    log_prob: Callable,
    init: np.ndarray,
    *,
    num_steps: int = 2000,
    num_burn: int = 500,
) -> EnsembleResult:
    """Run emcee's ensemble sampler on a JAX log-density.

    Args:
        seed: integer seed of emcee's NumPy generator.
        log_prob: ``theta (dim,) -> scalar`` JAX function (it is vmapped and jitted here).
        init: ``(num_walkers, dim)`` initial walkers (num_walkers >= 2 dim, even), e.g. a small
            cloud around an estimate or draws from the prior.
        num_steps, num_burn: total steps and the leading steps discarded.
    Returns:
        :class:`EnsembleResult`.
    """
    import emcee

    init = np.asarray(init, dtype=np.float64)
    walkers, dim = init.shape
    if walkers < 2 * dim or walkers % 2:
        raise ValueError(f"emcee needs an even number of walkers >= 2 * dim, got {walkers}")
    if not 0 <= num_burn < num_steps:
        raise ValueError(f"need 0 <= num_burn < num_steps, got {num_burn}, {num_steps}")
    batched = jax.jit(jax.vmap(log_prob))

    def lp(x):
        v = np.asarray(batched(x), dtype=np.float64)
        return np.where(np.isfinite(v), v, -np.inf)

    sampler = emcee.EnsembleSampler(walkers, dim, lp, vectorize=True)
    # emcee 3 draws from its own RandomState; seed it through the documented property
    sampler.random_state = np.random.RandomState(seed).get_state()
    sampler.run_mcmc(init, num_steps, progress=False)
    chain = sampler.get_chain(discard=num_burn)
    logp = sampler.get_log_prob(discard=num_burn)
    tau = np.asarray(sampler.get_autocorr_time(discard=num_burn, quiet=True))
    return EnsembleResult(chain, logp, np.asarray(sampler.acceptance_fraction), tau)
