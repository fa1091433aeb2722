"""Gibbs sampler for Gaussian mixtures with the thesis's priors (SPEC.md 7.3; Algorithm 6).

One iteration (``gibbs_step``) draws, in order:

* labels ``s_n`` from (6.17) (log space, inverse CDF with one uniform per point);
* ``Sigma_k ~ IW(nu0 + N_k, Omega0 + Theta_k)`` (6.18a-b), with Theta_k = 0 when N_k = 0 (a draw
  from the prior);
* ``mu_k ~ N(m_k, Sigma_k / (tau + N_k))`` with ``m_k = (tau m0 + N_k ebar_k) / (tau + N_k)``
  (6.19a-c);
* ``pi ~ Dir(alpha0 + N)`` (6.20).

Inverse-Wishart draws use the Bartlett decomposition: for ``Omega = L L^T`` and the lower
triangular Bartlett factor A (``A_ii^2 ~ chi2(nu - i)``, ``A_ij ~ N(0, 1)`` below the diagonal),
``Sigma = (L A^-T)(L A^-T)^T ~ IW(nu, Omega)`` (scipy's ``invwishart(df=nu, scale=Omega)``).

The chain is a ``lax.scan`` over iterations, ``vmap``ped over chains (and, in the study, over data
sets).  The initial state is a draw from the priors (6.12)-(6.14), as Algorithm 6 says.  Label
switching is handled by :mod:`toapos.inference.relabel` before any summary.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array, lax
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import gammaln, logsumexp, multigammaln

from toapos.inference import em
from toapos.models.mixture import MixtureParams, MixturePrior

__all__ = [
    "GibbsSamples",
    "fit_gibbs",
    "gibbs_step",
    "log_prior",
    "point_estimate",
    "run_chain",
    "sample_inverse_wishart",
    "sample_labels",
    "sample_params_given_labels",
    "sample_gamma",
    "sample_prior",
]


class GibbsSamples(NamedTuple):
    """Draws of one or more chains.

    Attributes:
        params: :class:`MixtureParams` with leading axes ``(num_chains, num_samples)`` (kept
            draws, after burn-in).
        log_joint: ``(num_chains, num_warmup + num_samples)`` ``log p(e|psi_i) + log p(psi_i)``
            at the state entering iteration i (i = 0 is the prior draw).
        counts: ``(num_chains, num_samples, K)`` N_k of the labels behind each kept draw.
    """

    params: MixtureParams
    log_joint: Array
    counts: Array


NUM_GAMMA_PROPOSALS = 8
_UNIFORMS_PER_GAMMA = 2 * NUM_GAMMA_PROPOSALS + 1


def _uniforms(key: Array, n: int, dtype) -> Array:
    """``n`` uniforms in (0, 1): one PRNG call per Gibbs stage (each call costs compile time)."""
    return jax.random.uniform(key, (n,), dtype=dtype, minval=jnp.finfo(dtype).tiny, maxval=1.0)


def _normal(u: Array) -> Array:
    """Standard normals from an even number of uniforms (Box-Muller: cos and sin branches)."""
    flat = u.reshape(-1)
    h = flat.shape[0] // 2
    r = jnp.sqrt(-2.0 * jnp.log(flat[:h]))
    t = 2.0 * jnp.pi * flat[h:]
    return jnp.concatenate([r * jnp.cos(t), r * jnp.sin(t)]).reshape(u.shape)


def _gamma_from_uniforms(u: Array, shape: Array) -> Array:
    """Gamma(shape, 1) from ``(17, *shape.shape)`` uniforms; see :func:`sample_gamma`."""
    dtype = shape.dtype
    boost = shape < 1.0
    a = jnp.where(boost, shape + 1.0, shape)
    d = a - 1.0 / 3.0
    c = 1.0 / jnp.sqrt(9.0 * d)
    z = _normal(u[:NUM_GAMMA_PROPOSALS])
    log_u = jnp.log(u[NUM_GAMMA_PROPOSALS: 2 * NUM_GAMMA_PROPOSALS])
    v = (1.0 + c * z) ** 3
    v_safe = jnp.where(v > 0, v, jnp.ones((), dtype))
    accept = (v > 0) & (log_u < 0.5 * z * z + d - d * v_safe + d * jnp.log(v_safe))
    first = jnp.argmax(accept, axis=0)
    idx = jnp.where(jnp.any(accept, axis=0), first, NUM_GAMMA_PROPOSALS - 1)
    v_pick = jnp.take_along_axis(v_safe, idx[None], axis=0)[0]
    log_g = jnp.log(d) + jnp.log(v_pick)
    log_g = jnp.where(boost, log_g + jnp.log(u[-1]) / shape, log_g)
    return jnp.exp(log_g)


def sample_gamma(key: Array, shape: Array, dtype=None) -> Array:
    """Draw ``Gamma(shape, 1)`` variates, elementwise, without a rejection loop.

    Marsaglia & Tsang (2000): for ``a >= 1`` with ``d = a - 1/3``, ``c = 1/sqrt(9d)``, propose
    ``v = (1 + c z)^3`` with ``z ~ N(0, 1)`` and accept when ``log u < z^2/2 + d - d v + d log v``;
    ``a < 1`` uses ``G(a) = G(a + 1) u^(1/a)`` (computed in log space).  Instead of a
    ``while_loop`` (slow to compile, serialised under ``vmap``) each variate gets
    ``NUM_GAMMA_PROPOSALS = 8`` proposals at once and keeps the first accepted one; the acceptance
    rate is >= 0.95, so all 8 are rejected with probability < 4e-11, in which case the last
    proposal is returned (a documented, negligible approximation).

    Args:
        key: PRNG key.
        shape: array of shape parameters a > 0.
        dtype: float dtype (default that of ``shape``).

    Returns:
        Array of the same shape as ``shape``.
    """
    shape = jnp.asarray(shape)
    dtype = shape.dtype if dtype is None else dtype
    shape = shape.astype(dtype)
    u = _uniforms(key, _UNIFORMS_PER_GAMMA * shape.size, dtype)
    return _gamma_from_uniforms(u.reshape((_UNIFORMS_PER_GAMMA,) + shape.shape), shape)


def _gamma_and_normals(key: Array, shapes: Array, normal_shape: tuple, dtype):
    """Gamma(shapes) and standard normals of ``normal_shape`` from a single PRNG call."""
    m = shapes.shape[0]
    n_norm = math.prod(normal_shape)
    u = _uniforms(key, _UNIFORMS_PER_GAMMA * m + n_norm + n_norm % 2, dtype)
    g = _gamma_from_uniforms(u[: _UNIFORMS_PER_GAMMA * m].reshape(-1, m), shapes)
    return g, _normal(u[_UNIFORMS_PER_GAMMA * m:])[:n_norm].reshape(normal_shape)


def _dirichlet_from_gamma(g: Array) -> Array:
    """Normalise Gamma(alpha_k) draws to a Dirichlet(alpha) draw; never exactly 0."""
    w = g / jnp.sum(g)
    w = jnp.maximum(w, jnp.finfo(g.dtype).tiny)
    return w / jnp.sum(w)


def _iw_from_bartlett(chi2: Array, normals: Array, scale: Array) -> Array:
    """``Sigma = (L A^-T)(L A^-T)^T`` from Bartlett ingredients (see module docstring).

    Args:
        chi2: ``(D,)`` draws ``chi2(nu - i)``, i = 0..D-1.
        normals: ``(D, D)`` standard normals (only the strict lower triangle is used).
        scale: ``(D, D)`` inverse-Wishart scale Omega.
    """
    d = scale.shape[-1]
    a = jnp.tril(normals, -1) + jnp.diag(jnp.sqrt(chi2))
    # rows of em._whiten(A, I) are A^-1 e_i, i.e. the matrix A^-T
    a_inv_t = em._whiten(a[None], jnp.eye(d, dtype=scale.dtype)[:, None, :])[:, 0, :]
    m = jnp.linalg.cholesky(scale) @ a_inv_t
    return m @ m.T


def sample_inverse_wishart(key: Array, df: Array, scale: Array) -> Array:
    """Draw ``Sigma ~ IW(df, scale)`` (density ``|S|^-(df+D+1)/2 exp(-tr(scale S^-1)/2)``).

    Args:
        key: PRNG key.
        df: ``()`` degrees of freedom (> D - 1).
        scale: ``(D, D)`` positive-definite scale matrix.

    Returns:
        ``(D, D)`` covariance draw.
    """
    d = scale.shape[-1]
    shapes = 0.5 * (df - jnp.arange(d, dtype=scale.dtype))
    n_norm = d * d + (d * d) % 2
    u = _uniforms(key, _UNIFORMS_PER_GAMMA * d + n_norm, scale.dtype)
    chi2 = 2.0 * _gamma_from_uniforms(u[: _UNIFORMS_PER_GAMMA * d].reshape(-1, d), shapes)
    normals = _normal(u[_UNIFORMS_PER_GAMMA * d:])[: d * d].reshape(d, d)
    return _iw_from_bartlett(chi2, normals, scale)


def sample_prior(key: Array, prior: MixturePrior) -> MixtureParams:
    """Draw psi from (6.12)-(6.14): Sigma ~ IW, mu | Sigma ~ N(m0, Sigma/tau), pi ~ Dir."""
    k, d = prior.m0.shape
    dtype = prior.m0.dtype
    shapes = jnp.concatenate([(0.5 * (prior.nu0[:, None] - jnp.arange(d, dtype=dtype))).ravel(),
                              prior.alpha0])
    g, normals = _gamma_and_normals(key, shapes, (k, d + 1, d), dtype)
    covs = jax.vmap(_iw_from_bartlett)(2.0 * g[: k * d].reshape(k, d), normals[:, :d],
                                       prior.omega0)
    chol = jnp.linalg.cholesky(covs)
    means = prior.m0 + jnp.einsum("kij,kj->ki", chol, normals[:, d]) / jnp.sqrt(prior.tau)[:, None]
    return MixtureParams(_dirichlet_from_gamma(g[k * d:]), means, covs)


def log_prior(params: MixtureParams, prior: MixturePrior) -> Array:
    """log p(psi) (6.15): Dir(pi) x prod_k N(mu_k | m0, Sigma_k/tau) IW(Sigma_k | nu0, Omega0)."""
    k, d = prior.m0.shape
    a = prior.alpha0
    log_dir = gammaln(jnp.sum(a)) - jnp.sum(gammaln(a)) + jnp.sum((a - 1) * jnp.log(params.weights))
    chol = jnp.linalg.cholesky(params.covariances)
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)  # (K,)
    z = jax.vmap(lambda l, v: solve_triangular(l, v, lower=True))(chol, params.means - prior.m0)
    log_norm = (-0.5 * d * jnp.log(2 * jnp.pi) - 0.5 * (log_det - d * jnp.log(prior.tau))
                - 0.5 * prior.tau * jnp.sum(z * z, axis=-1))
    sol = jax.vmap(lambda l, m: solve_triangular(l, solve_triangular(l, m, lower=True).T,
                                                 lower=True))(chol, prior.omega0)
    tr = jnp.trace(sol, axis1=-2, axis2=-1)  # tr(Omega Sigma^-1)
    nu = prior.nu0
    log_det_omega = jnp.linalg.slogdet(prior.omega0)[1]
    log_iw = (0.5 * nu * log_det_omega - 0.5 * nu * d * jnp.log(2.0)
              - multigammaln(0.5 * nu, d) - 0.5 * (nu + d + 1) * log_det - 0.5 * tr)
    return log_dir + jnp.sum(log_norm + log_iw)


def sample_labels(key: Array, params: MixtureParams, x: Array) -> tuple[Array, Array]:
    """Draw ``s_n`` from (6.17) for all n; also return log p(x | params).

    Returns:
        ``(labels (N,) int, log_likelihood ())``.
    """
    log_joint = em.component_log_densities(params, x)  # (N, K)
    log_norm = logsumexp(log_joint, axis=1, keepdims=True)
    # inverse CDF with one uniform per point (cheaper than K Gumbels per point)
    cdf = jnp.cumsum(jnp.exp(log_joint - log_norm), axis=1)[:, :-1]  # (N, K-1)
    u = jax.random.uniform(key, (x.shape[0], 1), dtype=x.dtype)
    labels = jnp.sum(u > cdf, axis=1)
    return labels, jnp.sum(log_norm)


def sample_params_given_labels(key: Array, x: Array, labels: Array, prior: MixturePrior):
    """Draw (Sigma, mu, pi) given the labels from (6.18)-(6.20).

    Args:
        key: PRNG key.
        x: ``(N, D)`` data.
        labels: ``(N,)`` component labels.
        prior: hyperparameters.

    Returns:
        ``(params, counts (K,))``.
    """
    k, d = prior.m0.shape
    onehot = jax.nn.one_hot(labels, k, dtype=x.dtype)  # (N, K)
    nk = jnp.sum(onehot, axis=0)
    ebar = (onehot.T @ x) / jnp.maximum(nk, 1.0)[:, None]  # 0 for empty components
    diff = x[None, :, :] - ebar[:, None, :]  # (K, N, D)
    scatter = jnp.einsum("nk,kni,knj->kij", onehot, diff, diff)
    dm = prior.m0 - ebar
    shrink = nk * prior.tau / (nk + prior.tau)
    theta = shrink[:, None, None] * dm[:, :, None] * dm[:, None, :] + scatter  # (6.18b)
    # one batch of uniforms for the Bartlett chi-squares, the Dirichlet and the normals
    nu = prior.nu0 + nk
    shapes = jnp.concatenate([(0.5 * (nu[:, None] - jnp.arange(d, dtype=x.dtype))).ravel(),
                              prior.alpha0 + nk])
    g, normals = _gamma_and_normals(key, shapes, (k, d + 1, d), x.dtype)
    chi2 = 2.0 * g[: k * d].reshape(k, d)
    scale = prior.omega0 + theta
    scale = 0.5 * (scale + jnp.swapaxes(scale, -1, -2))
    covs = jax.vmap(_iw_from_bartlett)(chi2, normals[:, :d], scale)  # (6.18a)
    post_mean = (prior.tau[:, None] * prior.m0 + nk[:, None] * ebar) / (prior.tau + nk)[:, None]
    chol = jnp.linalg.cholesky(covs)
    z = normals[:, d]
    means = post_mean + jnp.einsum("kij,kj->ki", chol, z) / jnp.sqrt(prior.tau + nk)[:, None]
    weights = _dirichlet_from_gamma(g[k * d:])  # Dir(alpha0 + N) (6.20), never exactly 0
    return MixtureParams(weights, means, covs), nk


def gibbs_step(key: Array, params: MixtureParams, x: Array, prior: MixturePrior):
    """One sweep of Algorithm 6: labels (6.17), then Sigma (6.18), mu (6.19), pi (6.20).

    Returns:
        ``(new_params, counts (K,), log_likelihood_at_params ())``; add :func:`log_prior` for
        the log joint (done after the loop, vectorised over draws).
    """
    k_s, k_p = jax.random.split(key)
    labels, ll = sample_labels(k_s, params, x)
    new, nk = sample_params_given_labels(k_p, x, labels, prior)
    return new, nk, ll


def run_chain(key: Array, x: Array, prior: MixturePrior, *, num_warmup: int, num_samples: int,
              init: MixtureParams | None = None):
    """Run one chain of ``num_warmup + num_samples`` sweeps (``lax.scan``); keep the last ones.

    Args:
        key: PRNG key.
        x: ``(N,)`` or ``(N, D)`` data.
        prior: hyperparameters (6.12)-(6.14).
        num_warmup: burn-in sweeps discarded (static).
        num_samples: kept sweeps (static).
        init: start; default a draw from the prior (Algorithm 6).

    Returns:
        ``(params (num_samples, ...), log_joint (num_warmup + num_samples,), counts)``.
    """
    x = em._as_2d(x)
    k_init, k_run = jax.random.split(key)
    params0 = sample_prior(k_init, prior) if init is None else init

    def step(params, k):
        new, nk, ll = gibbs_step(k, params, x, prior)
        return new, (new, nk, ll)

    keys = jax.random.split(k_run, num_warmup + num_samples)
    _, (draws, counts, ll) = lax.scan(step, params0, keys)
    # log joint of the state entering each sweep (psi_0 = the start), vectorised after the loop
    entering = jax.tree.map(lambda a0, d: jnp.concatenate([a0[None], d[:-1]]), params0, draws)
    log_joint = ll + jax.vmap(lambda p: log_prior(p, prior))(entering)
    kept = jax.tree.map(lambda a: a[num_warmup:], draws)
    return kept, log_joint, counts[num_warmup:]


def fit_gibbs(key: Array, x: Array, prior: MixturePrior, *, num_chains: int = 4,
              num_warmup: int = 200, num_samples: int = 1000, init: str = "prior") -> GibbsSamples:
    """Run ``num_chains`` chains in parallel (``vmap``); raw (not yet relabelled) draws.

    Args:
        key: PRNG key.
        x: ``(N,)`` or ``(N, D)`` data.
        prior: hyperparameters.
        num_chains, num_warmup, num_samples: static sizes.
        init: ``"prior"`` (a prior draw per chain, Algorithm 6) or ``"kmeans++"`` (an independent
            k-means++ start per chain, :func:`toapos.inference.em.init_kmeans_plus_plus`; shortens
            the burn-in, since with the vague default prior an empty component drawn from the
            prior can take tens of sweeps to find the data).
    """
    x = em._as_2d(x)
    keys = jax.random.split(key, num_chains)
    k = prior.m0.shape[0]
    if init not in ("prior", "kmeans++"):
        raise ValueError(f"gibbs init must be 'prior' or 'kmeans++', got {init!r}")

    def chain(kc):
        k_i, k_r = jax.random.split(kc)
        start = None if init == "prior" else em.init_kmeans_plus_plus(k_i, x, k)
        return run_chain(k_r, x, prior, num_warmup=num_warmup, num_samples=num_samples,
                         init=start)

    params, log_joint, counts = jax.vmap(chain)(keys)
    return GibbsSamples(params, log_joint, counts)


def point_estimate(samples: MixtureParams, scale: Array, how: str = "mean",
                   reference: MixtureParams | None = None):
    """Reduce ``(num_chains, num_samples, ...)`` draws to one estimate after label alignment.

    ``how="mean"``: posterior mean of the label-aligned draws [A-16]; ``"last"``: the final draw
    of the first chain.  The alignment reference is the last draw of chain 0 (or ``reference``).

    Returns:
        ``(estimate, aligned_samples)``.
    """
    from toapos.inference.relabel import relabel_chains

    aligned, _ = relabel_chains(samples, scale, reference)
    if how == "mean":
        est = jax.tree.map(lambda a: jnp.mean(a, axis=(0, 1)), aligned)
    elif how == "last":
        est = jax.tree.map(lambda a: a[0, -1], aligned)
    else:
        raise ValueError(f"point_estimate must be 'mean' or 'last', got {how!r}")
    return est, aligned


_fit_gibbs_jit = jax.jit(
    fit_gibbs, static_argnames=("num_chains", "num_warmup", "num_samples", "init")
)


def fit_mixture_gibbs(x, num_components: int, *, seed: int = 0, prior=None, num_warmup=None,
                      num_samples=None, num_chains=None, point_estimate: str = "mean",
                      init=None):
    """Gibbs behind :func:`toapos.fit_mixture` (validated ``(N, D)`` float data).

    Default start ``init="kmeans++"`` (see :func:`fit_gibbs`); ``"prior"`` is Algorithm 6's.
    """
    import time

    import numpy as np
    from numpyro.diagnostics import split_gelman_rubin

    from toapos.inference.mixture_fit import MixtureFit
    from toapos.models.mixture import default_prior

    how = point_estimate
    t0 = time.perf_counter()
    xj = jnp.asarray(x)
    prior = default_prior(xj, num_components) if prior is None else prior
    if prior.m0.shape != (num_components, xj.shape[1]):
        raise ValueError(f"prior is for {prior.m0.shape[0]} components of dimension "
                         f"{prior.m0.shape[1]}, data need ({num_components}, {xj.shape[1]})")
    num_chains = 4 if num_chains is None else int(num_chains)
    num_warmup = 200 if num_warmup is None else int(num_warmup)
    num_samples = 1000 if num_samples is None else int(num_samples)
    if num_samples < 2 or num_chains < 1 or num_warmup < 0:
        raise ValueError("gibbs needs num_samples >= 2, num_chains >= 1, num_warmup >= 0")
    # the "rbg" PRNG (XLA RngBitGenerator) is ~1.4x faster than threefry for this sampler on CPU
    raw = _fit_gibbs_jit(jax.random.key(seed, impl="rbg"), xj, prior, num_chains=num_chains,
                         num_warmup=num_warmup, num_samples=num_samples,
                         init="kmeans++" if init is None else init)
    scale = jnp.std(xj, axis=0)
    est, aligned = _point_jit(raw.params, scale, how)
    jax.block_until_ready(aligned)
    seconds = time.perf_counter() - t0
    samples = {name: np.asarray(getattr(aligned, name)) for name in MixtureParams._fields}
    rhat = float("nan")
    if num_samples >= 4:  # constant entries (e.g. the weight of K = 1) have no R-hat
        r = np.concatenate([np.ravel(split_gelman_rubin(v)) for v in samples.values()])
        rhat = float(np.max(r[np.isfinite(r)])) if np.isfinite(r).any() else float("nan")
    ll = float(em.log_likelihood(est, xj))
    return MixtureFit(
        method="gibbs",
        weights=np.asarray(est.weights),
        means=np.asarray(est.means),
        covariances=np.asarray(est.covariances),
        log_likelihood=ll,
        num_iterations=num_samples,
        converged=bool(rhat < 1.01),
        objective_trace=np.asarray(raw.log_joint).mean(axis=0),
        seconds=seconds,
        samples=samples,
        data=np.asarray(x),
        info={"num_chains": num_chains, "num_warmup": num_warmup, "num_samples": num_samples,
              "point_estimate": how, "max_r_hat": rhat,
              "init": "kmeans++" if init is None else init, "prior": {
                  f: np.asarray(getattr(prior, f)).tolist() for f in MixturePrior._fields},
              "log_joint": np.asarray(raw.log_joint)},
    )


_point_jit = jax.jit(point_estimate, static_argnames=("how",))
