"""NUTS on the Gaussian-mixture program with the thesis's prior (``fit_mixture`` method "nuts").

NumPyro's No-U-Turn sampler runs on :func:`toapos.models.mixture.mixture_model`, in which the
labels s_n are summed out (6.4), so only (pi, mu, Sigma) are sampled, in the unconstrained space
of (stick-breaking weights, means, log-diagonal + free lower triangle of chol Sigma).

Identifiability (label switching).  The program is exchangeable in the component labels, so the
posterior has K! symmetric modes.  We do NOT impose an ordering constraint: an ordering of the
first mean coordinate distorts the posterior whenever components overlap in that coordinate
(e.g. the equal-mean scenarios 2 and 3 of Table 6.1), and a hard wall hurts NUTS.  Instead every
draw is relabelled after sampling (:func:`align_labels`) by the same rule as the Gibbs sampler,
:mod:`toapos.inference.relabel`: each draw's components are permuted to minimise a scaled
squared distance to a reference mixture, the reference starting at the highest-posterior draw
and being refreshed as the mean of the aligned draws until no permutation changes (a
Stephens-style fixed point).  Chains started in different label orders are thereby brought into
one labelling before R-hat and the summaries.

Example:
    >>> import jax
    >>> fit = fit_nuts(jax.random.PRNGKey(0), data, 2)  # doctest: +SKIP
    >>> fit.samples["means"].shape  # (num_chains, num_samples, K, D)  # doctest: +SKIP
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.distributions import constraints
from numpyro.distributions.transforms import biject_to
from numpyro.infer.hmc import hmc
from numpyro.infer.util import constrain_fn, potential_energy

from toapos.inference.convergence import convergence_report, invariant_draws
from toapos.inference.em import init_weights as em_init_weights
from toapos.inference.em import prepare_background, robust_scale
from toapos.inference.fit_result import MixtureFit
from toapos.inference.relabel import align_labels
from toapos.models.mixture import MixtureParams, MixturePrior, default_prior, mixture_model
from toapos.models.noise import UniformBackground, mixture_log_prob

__all__ = ["align_labels", "fit_nuts", "initial_params", "sample_chains"]

CHAIN_METHODS = ("sequential", "vectorized")


START_CORE_SDS = 5.0
"""With the outlier background the chains start from the rows within this many robust sd of
the median (the rest start in the background) [N-36]."""


def initial_params(data: np.ndarray, num_components: int) -> MixtureParams:
    """Return a deterministic starting mixture: K equal-count slices along the first principal axis.

    Each slice's sample mean and covariance (plus 1e-3 of the total covariance, to keep it
    positive definite for tied data), equal weights.  Used as the centre of the NUTS chains'
    starting points.

    Args:
        data: ``(N, D)`` observations.
        num_components: K.

    Returns:
        ``MixtureParams`` with shapes ``(K,)``, ``(K, D)``, ``(K, D, D)``.
    """
    x = np.asarray(data, dtype=np.float64)
    n, d = x.shape
    total = np.atleast_2d(np.cov(x, rowvar=False)) if n > 1 else np.eye(d)
    _, vecs = np.linalg.eigh(total)
    order = np.argsort(x @ vecs[:, -1])
    slices = np.array_split(order, num_components)
    eye = np.eye(d) * max(np.trace(total) / d, 1e-12)
    means, covs = [], []
    for idx in slices:
        xs = x[idx] if idx.size else x
        means.append(xs.mean(axis=0))
        c = np.atleast_2d(np.cov(xs, rowvar=False)) if xs.shape[0] > 1 else np.zeros((d, d))
        covs.append(c + 1e-3 * (total + eye))
    k = num_components
    return MixtureParams(np.full(k, 1.0 / k), np.stack(means), np.stack(covs))


def _model(data, prior, outliers, *, num_components):
    mixture_model(data, num_components, prior, outliers=outliers)


@functools.partial(
    jax.jit,
    static_argnames=(
        "num_components",
        "num_warmup",
        "num_samples",
        "chain_method",
        "target_accept",
        "max_tree_depth",
    ),
)
def sample_chains(
    keys: jax.Array,
    z0: dict[str, jax.Array],
    data: jax.Array,
    prior: MixturePrior,
    *,
    num_components: int,
    num_warmup: int,
    num_samples: int,
    chain_method: str,
    target_accept: float,
    max_tree_depth: int,
    outliers: UniformBackground | None = None,
):
    """Run NumPyro's NUTS kernel (``numpyro.infer.hmc.hmc``) for every chain, in one jit.

    Warm-up (step size and diagonal mass-matrix adaptation, NumPyro's windowed scheme) and
    sampling are two ``lax.scan`` loops over ``sample_kernel``; chains are ``lax.map``-ped
    (``"sequential"``) or ``vmap``-ped (``"vectorized"``).  Data and prior are traced arguments,
    so a second fit of a same-sized data set reuses the compiled program, and ``jax.vmap`` of
    this function over a batch of equal-shape data sets (keys, starts, data, prior stacked)
    equals the loop (tested) (NumPyro's ``MCMC``
    driver recompiles its collection loop for every chain of every run).

    Args:
        keys: ``(C, 2)`` per-chain PRNG keys.
        z0: unconstrained starting sites, leading axis C.
        data: ``(N, D)``; prior: hyperparameters.

    Returns:
        ``(sites, diverging (C, S), potential_energy (C, S), step_size (C,), leapfrog steps in
        warm-up (C,), leapfrog steps in sampling (C,))`` with constrained
        ``sites`` (``weights``, ``means``, ``covariances``, ...) of leading shape ``(C, S)``.
    """
    model = functools.partial(_model, num_components=num_components)
    args = (data, prior, outliers)

    def potential(z):
        return potential_energy(model, args, {}, z)

    init_kernel, sample_kernel = hmc(potential_fn=potential, algo="NUTS")

    def one_chain(key_and_z):
        key, z = key_and_z
        state = init_kernel(
            z,
            num_warmup=num_warmup,
            target_accept_prob=target_accept,
            max_tree_depth=max_tree_depth,
            rng_key=key,
        )

        def step(st, _):
            st = sample_kernel(st)
            return st, (st.z, st.diverging, st.potential_energy, st.num_steps)

        state, (_, _, _, warm_steps) = jax.lax.scan(step, state, None, length=num_warmup)
        state, (zs, div, pe, steps) = jax.lax.scan(step, state, None, length=num_samples)
        sites = jax.vmap(lambda zz: constrain_fn(model, args, {}, zz, return_deterministic=True))(
            zs
        )
        return sites, div, pe, state.adapt_state.step_size, jnp.sum(warm_steps), jnp.sum(steps)

    if chain_method == "vectorized":
        return jax.vmap(lambda k, z: one_chain((k, z)))(keys, z0)
    return jax.lax.map(one_chain, (keys, z0))


def _unconstrained(params: MixtureParams, dtype) -> dict[str, jax.Array]:
    """Map a mixture to the unconstrained sites of :func:`mixture_model` (NumPyro's bijections)."""
    chol = np.linalg.cholesky(np.asarray(params.covariances))
    return {
        "chol_cov": biject_to(constraints.lower_cholesky).inv(jnp.asarray(chol, dtype)),
        "means": jnp.asarray(params.means, dtype),
        "weights": biject_to(constraints.simplex).inv(jnp.asarray(params.weights, dtype)),
    }


def fit_nuts(
    key: jax.Array,
    data,
    num_components: int,
    *,
    prior: MixturePrior | None = None,
    num_warmup: int = 500,
    num_samples: int = 500,
    num_chains: int = 2,
    target_accept: float = 0.8,
    progress: bool = False,
    chain_method: str = "sequential",
    init_jitter: float = 0.1,
    max_tree_depth: int = 10,
    outliers: str | None = None,
) -> MixtureFit:
    """Sample the mixture posterior p(psi | e) (6.15)-(6.16), labels marginalised, with NUTS.

    Chains start at :func:`initial_params` moved by ``init_jitter`` standard normals in the
    unconstrained space (independently per chain); draws are relabelled by
    :func:`align_labels`; point estimates are posterior means of the aligned draws.

    Args:
        key: PRNG key.
        data: ``(N,)`` or ``(N, D)`` observations [units].
        num_components: K.
        prior: hyperparameters (default :func:`~toapos.models.mixture.default_prior`, [N-24]).
        num_warmup: adaptation draws per chain (discarded).
        num_samples: kept draws per chain.
        num_chains: independent chains.
        target_accept: NUTS target acceptance probability of the step-size adaptation.
        progress: accepted for interface compatibility; the whole run is one compiled call, so
            there is no per-draw progress to show.
        chain_method: ``"sequential"`` (``lax.map`` over chains, the default) or
            ``"vectorized"`` (``vmap``: lock-step chains whose trees all grow to the deepest
            chain's depth).  Measured on 2 shared CPU cores, N = 1000, K = 2
            (benchmarks/bench_gibbs_nuts.py): vectorized took ~0.6x the time at D = 1 but ~2x
            at D = 2; sequential is the default because its cost never doubles.
        init_jitter: standard deviation of the per-chain start perturbation (unconstrained).
        max_tree_depth: NUTS tree-depth cap (2^depth leapfrog steps at most).
        outliers: ``"uniform"`` adds the uniform outlier label of
            :func:`~toapos.models.mixture.mixture_model` over the range (a box for D > 1) of
            :func:`toapos.inference.em.default_background` [N-36] (``samples["outlier_weight"]``
            and ``background`` of the fit, whose weight is the posterior mean of w0; the default
            prior comes from the rows that are not gross outliers, the chains start from the
            rows within :data:`START_CORE_SDS` robust sd of the median), ``None``
            (default here; :func:`toapos.fit_mixture` defaults to ``"uniform"``) the plain
            mixture.

    Degenerate data: :func:`toapos.fit_mixture` rejects them first (its ``validate_data``);
    called directly, the proper Normal-inverse-Wishart prior keeps the posterior proper, so tied
    data, or K equal to the number of distinct values, still give finite draws with every
    Sigma^(k) bounded away from 0 by Omega0 (tested); there is no likelihood singularity to hit.

    Returns:
        :class:`MixtureFit` with ``method="nuts"``, samples ``(num_chains, num_samples, ...)``
        label-aligned, ``converged``: every R-hat (ArviZ's) < 1.01, ``info`` with
        ``num_divergences``,
        the :func:`~toapos.inference.convergence.convergence_report` of the aligned parameters and
        the label-invariant summaries (``r_hat_max``, ``ess_bulk_min``, ``r_hat_max_invariant``,
        ...; ``ess_min`` = ``ess_bulk_min``), ``invariant`` (the summaries' draws),
        ``step_size``, ``num_relabelled`` and ``chain_method``.
    """
    t0 = time.perf_counter()
    if chain_method not in CHAIN_METHODS:
        raise ValueError(f"chain_method must be one of {CHAIN_METHODS}, got {chain_method!r}")
    x = np.asarray(data, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 2 or not np.isfinite(x).all():
        raise ValueError("fit_nuts needs finite data of shape (N,) or (N, D) with N >= 2")
    k = int(num_components)
    xj = jnp.asarray(x)
    background, _ = prepare_background(x, k, outliers)
    keep = em_init_weights(xj, None, background)  # None, or 0 on the gross outliers
    if prior is None:
        prior = default_prior(xj, k, weights=keep)
    key_init, key_run = jax.random.split(key)

    inliers = x if keep is None else x[np.asarray(keep) > 0]
    if background is None:
        z0 = _unconstrained(initial_params(inliers, k), xj.dtype)
    else:  # the slices of initial_params on the core rows (within START_CORE_SDS robust sd of
        # the median), w0 their complement's share: outliers that are not gross would widen the
        # slices, and a chain started there can stay in the mode whose components cover the
        # outliers [N-36]
        core = np.all(np.abs(x - np.median(x, axis=0)) <= START_CORE_SDS * np.asarray(
            robust_scale(xj)), axis=1)
        if core.sum() < 2 * k:
            core = np.asarray(keep) > 0
        z0 = _unconstrained(initial_params(x[core], k), xj.dtype)
        w0 = float(np.clip(1.0 - core.mean(), 1e-3, 0.5))
        z0["outlier_weight"] = biject_to(constraints.unit_interval).inv(jnp.asarray(w0,
                                                                                 xj.dtype))
    leaves, tree = jax.tree_util.tree_flatten(z0)
    noise_keys = jax.random.split(key_init, len(leaves))
    init = jax.tree_util.tree_unflatten(
        tree,
        [
            leaf[None] + init_jitter * jax.random.normal(kk, (num_chains,) + leaf.shape, leaf.dtype)
            for leaf, kk in zip(leaves, noise_keys, strict=True)
        ],
    )
    prior = MixturePrior(*(jnp.asarray(a, xj.dtype) for a in prior))
    t_sample = time.perf_counter()
    raw, diverging, potential, step, warm_steps, steps = sample_chains(
        jax.random.split(key_run, num_chains),
        init,
        xj,
        prior,
        num_components=k,
        num_warmup=int(num_warmup),
        num_samples=int(num_samples),
        chain_method=chain_method,
        target_accept=float(target_accept),
        max_tree_depth=int(max_tree_depth),
        outliers=background,
    )
    jax.block_until_ready(raw)
    t_sample = time.perf_counter() - t_sample
    shape = (num_chains, num_samples)
    flat = {
        name: np.asarray(raw[name]).reshape((-1,) + raw[name].shape[2:])
        for name in ("weights", "means", "covariances")
    }
    potential = np.asarray(potential).reshape(-1)
    aligned, perms = align_labels(
        flat, reference=int(np.argmin(potential)), scale=jnp.std(jnp.asarray(inliers), axis=0)
    )
    samples = {name: a.reshape(shape + a.shape[1:]) for name, a in aligned.items()}
    bg_draws = point_bg = None
    if background is not None:
        samples["outlier_weight"] = np.asarray(raw["outlier_weight"])
        bg_draws = UniformBackground(samples["outlier_weight"], *(
            np.broadcast_to(np.asarray(a), shape + np.shape(a))
            for a in (background.low, background.high)))
        point_bg = background._replace(weight=jnp.asarray(samples["outlier_weight"].mean()))
    inv = invariant_draws(MixtureParams(*(samples[n] for n in MixtureParams._fields)), x,
                          background=bg_draws)
    report = convergence_report(samples, inv)

    point = MixtureParams(
        jnp.asarray(aligned["weights"].mean(axis=0)),
        jnp.asarray(aligned["means"].mean(axis=0)),
        jnp.asarray(aligned["covariances"].mean(axis=0)),
    )
    log_lik = float(jnp.sum(mixture_log_prob(point, xj, point_bg)))
    num_div = int(np.sum(np.asarray(diverging)))
    seconds = time.perf_counter() - t0
    return MixtureFit(
        method="nuts",
        weights=np.asarray(point.weights),
        means=np.asarray(point.means),
        covariances=np.asarray(point.covariances),
        log_likelihood=log_lik,
        num_iterations=int(num_samples),
        converged=report["converged"],
        objective_trace=np.zeros(0),
        seconds=seconds,
        samples=samples,
        data=x,
        background=None if point_bg is None else UniformBackground(
            *(np.asarray(a, float) if np.ndim(a) else float(a) for a in point_bg)),
        info={
            "num_divergences": num_div,
            "diverging": np.asarray(diverging).reshape(shape),
            **report,
            "ess_min": report["ess_bulk_min"],
            "invariant": inv,
            "step_size": np.asarray(step).tolist(),
            "num_leapfrog_warmup": np.asarray(warm_steps).tolist(),
            "num_leapfrog": np.asarray(steps).tolist(),
            "sampling_seconds": t_sample,
            "num_relabelled": int(np.sum(np.any(perms != np.arange(k), axis=1))),
            "chain_method": chain_method,
            "num_warmup": int(num_warmup),
            "num_chains": int(num_chains),
            "target_accept": float(target_accept),
            "prior": {name: np.asarray(v).tolist() for name, v in prior._asdict().items()},
            "potential_energy": potential.reshape(shape),
        },
    )
