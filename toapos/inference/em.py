"""Expectation maximisation for Gaussian mixtures (SPEC.md 7.2; Algorithm 5, eqs. 6.7-6.11).

The core is pure and jit/vmap-friendly:

* the component log densities ``log pi_k + log N(x_n | mu_k, Sigma_k)`` come from the one density
  module, :func:`toapos.models.noise.component_log_probs`;
* :func:`e_step` -- responsibilities zeta_nk (6.9) in log space and the log-likelihood (6.8);
* :func:`m_step` -- the closed-form updates (6.10a-d) with an explicit ``reg_covar``;
* :func:`run_em` -- Algorithm 5 as a ``lax.while_loop`` from given initial parameters;
* :func:`fit_em` -- restarts (k-means++-style and the thesis's random init [A-27]) vmapped, the
  restart with the highest log-likelihood kept.

``run_em`` is also the driver of quasi-Bayes (Algorithm 7): :func:`iterate` takes any fused
``step(params) -> (next_params, objective_at_params, ok)``.

One-dimensional data use a fused specialisation (:func:`em_step_1d`): one pass over the data per
iteration accumulating only the sufficient statistics ``sum r, sum r x, sum r x^2`` per component,
scalar variances, no Cholesky, no ``(N, K)`` responsibility matrix kept.  It computes the same
iteration as ``e_step`` + ``m_step`` (tested to round-off).

Stopping rule (thesis, SPEC 8.4): stop after iteration j when ``l_j - l_{j-1} < tol`` (the signed
increase, not its absolute value) with ``tol = exp(-6)`` as printed [A-28], or after ``max_iter``
(100) iterations; both configurable.

Regularisation: ``reg_covar`` is added to the diagonal of every covariance in the M-step.  It is an
absolute value in data units squared; :func:`default_reg_covar` gives the default used by
:func:`toapos.fit_mixture`: ``1e-6 * mean per-dimension sample variance`` of the data (scale-free,
so metres and kilometres behave alike).  ``reg_covar = 0`` gives the textbook EM.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array, lax
from jax.scipy.special import logsumexp

from toapos.models.noise import MixtureParams, component_log_probs

__all__ = [
    "EMResult",
    "THESIS_TOL",
    "default_reg_covar",
    "e_step",
    "em_step",
    "em_step_1d",
    "make_em_step_1d",
    "fit_em",
    "init_kmeans_plus_plus",
    "init_thesis_random",
    "iterate",
    "log_likelihood",
    "m_step",
    "run_em",
    "trajectory",
]

THESIS_TOL = math.exp(-6.0)
"""The thesis's stopping threshold exp(-6) ~ 2.48e-3 on the log-likelihood increase [A-28]."""


class EMResult(NamedTuple):
    """Result of one EM (or QB) run; a pytree, so it batches under ``vmap``.

    Attributes:
        params: the final :class:`MixtureParams` (those after ``num_iterations`` M-steps).
        objective: ``()`` objective at ``params`` (log-likelihood (6.11) for EM, penalised
            log-likelihood (6.23) for QB).
        num_iterations: ``()`` int, number of M-steps applied.
        converged: ``()`` bool, the stopping rule fired before ``max_iter``.
        ok: ``()`` bool, every objective was finite and every step feasible (QB: a + N_k > 0).
        objective_trace: ``(max_iter + 1,)`` objective at the initial parameters and after each
            iteration; NaN beyond ``num_iterations``.
    """

    params: MixtureParams
    objective: Array
    num_iterations: Array
    converged: Array
    ok: Array
    objective_trace: Array


def _as_2d(x: Array) -> Array:
    x = jnp.asarray(x)
    return x[:, None] if x.ndim == 1 else x


def default_reg_covar(data: Array, scale: float = 1e-6) -> Array:
    """Return the default covariance floor ``scale * mean_d Var(x_d)`` [data units^2].

    Args:
        data: ``(num_samples,)`` or ``(num_samples, dim)``.
        scale: relative size (default 1e-6).
    """
    x = _as_2d(data)
    return scale * jnp.mean(jnp.var(x, axis=0))


def log_likelihood(params: MixtureParams, x: Array) -> Array:
    """Return the plain data log-likelihood ``sum_n log sum_k pi_k N(x_n|mu_k,Sigma_k)`` (6.4)."""
    return jnp.sum(logsumexp(component_log_probs(params, _as_2d(x)), axis=1))


def e_step(params: MixtureParams, x: Array) -> tuple[Array, Array]:
    """E-step (6.9): log responsibilities ``(N, K)`` and the log-likelihood (6.8) at ``params``."""
    log_joint = component_log_probs(params, x)
    log_norm = logsumexp(log_joint, axis=1, keepdims=True)
    return log_joint - log_norm, jnp.sum(log_norm)


def _counts(resp: Array) -> Array:
    """N_k (6.10a) floored by 10 eps so an emptied component never divides 0 by 0 (as sklearn)."""
    return jnp.sum(resp, axis=0) + 10 * jnp.finfo(resp.dtype).eps


def m_step(x: Array, resp: Array, reg_covar: Array | float = 0.0) -> MixtureParams:
    """M-step (6.10a-d): weights, means and covariances from responsibilities.

    Args:
        x: ``(N, D)`` data.
        resp: ``(N, K)`` responsibilities zeta_nk (rows sum to 1).
        reg_covar: added to each covariance diagonal [units^2] (see module docstring).
    """
    n, d = x.shape
    nk = _counts(resp)  # (K,)
    means = (resp.T @ x) / nk[:, None]  # (K, D)
    diff = x[None, :, :] - means[:, None, :]  # (K, N, D)
    covs = jnp.einsum("nk,kni,knj->kij", resp, diff, diff) / nk[:, None, None]
    covs = 0.5 * (covs + jnp.swapaxes(covs, -1, -2)) + reg_covar * jnp.eye(d, dtype=x.dtype)
    return MixtureParams(nk / n, means, covs)


def em_step(params: MixtureParams, x: Array, reg_covar: Array | float = 0.0):
    """One EM iteration: ``(next_params, log_likelihood_at_params, ok)`` (general D)."""
    log_resp, ll = e_step(params, x)
    new = m_step(x, jnp.exp(log_resp), reg_covar)
    return new, ll, jnp.isfinite(ll)


CHUNK_1D = 8192
"""Points per block of the fused 1-D step: a block's temporaries stay in cache."""


def make_em_step_1d(x: Array, reg_covar: Array | float = 0.0, chunk: int = CHUNK_1D):
    """Build the fused one-dimensional EM step for data ``x``; see :func:`em_step_1d`.

    Precomputes once: the data centred on their mean (``y = x - mean``, which keeps
    ``S2/S0 - mu^2`` free of cancellation for data far from the origin) and the design
    ``[1, y, y^2]`` in blocks of ``chunk`` points (zero-padded; padded rows carry weight 0).
    Each step then makes one pass per block (``lax.map``): per point K log-densities, their
    log-sum-exp, responsibilities, and the sufficient statistics
    ``S0_k = sum r``, ``S1_k = sum r y``, ``S2_k = sum r y^2`` as one small matrix product.

    Returns:
        ``step(params) -> (next_params, log_likelihood_at_params, ok)``.
    """
    x = x.reshape(-1)
    n = x.shape[0]
    dtype = x.dtype
    shift = jnp.mean(x)
    y = x - shift
    blocks = max(1, -(-n // chunk))
    size = chunk if blocks > 1 else n
    pad = blocks * size - n
    yb = jnp.pad(y, (0, pad)).reshape(blocks, size)
    mask = jnp.pad(jnp.ones((n,), dtype), (0, pad)).reshape(blocks, size)
    design = jnp.stack([mask, yb, yb * yb], axis=-1)  # (B, size, 3); padded rows all 0
    eps = 10 * jnp.finfo(dtype).eps

    def block_stats(const, mu, prec, yv, dv):
        k = const.shape[0]
        logs = [const[j] - 0.5 * prec[j] * (yv - mu[j]) ** 2 for j in range(k)]  # static K
        top = logs[0]
        for lj in logs[1:]:
            top = jnp.maximum(top, lj)
        ex = [jnp.exp(lj - top) for lj in logs]
        tot = ex[0]
        for e in ex[1:]:
            tot = tot + e
        inv = 1.0 / tot
        resp = jnp.stack([e * inv for e in ex])  # (K, size)
        return resp @ dv, jnp.sum(dv[:, 0] * (top + jnp.log(tot)))

    def step(params: MixtureParams):
        mu = params.means[:, 0] - shift
        var = params.covariances[:, 0, 0]
        const = jnp.log(params.weights) - 0.5 * jnp.log(2 * jnp.pi * var)
        prec = 1.0 / var
        stats, lls = lax.map(lambda a: block_stats(const, mu, prec, a[0], a[1]), (yb, design))
        stats = jnp.sum(stats, axis=0)  # (K, 3)
        ll = jnp.sum(lls)
        s0 = stats[:, 0] + eps
        new_mu = stats[:, 1] / s0
        new_var = jnp.maximum(stats[:, 2] / s0 - new_mu**2, 0.0) + reg_covar
        new = MixtureParams(s0 / n, (new_mu + shift)[:, None], new_var[:, None, None])
        return new, ll, jnp.isfinite(ll)

    return step


def em_step_1d(params: MixtureParams, x: Array, reg_covar: Array | float = 0.0):
    """One fused EM iteration for ``D = 1``: ``(next_params, log_likelihood_at_params, ok)``.

    Same iteration as :func:`e_step` + :func:`m_step` (6.9)-(6.10): one pass over the data
    computes the log-likelihood and the sufficient statistics ``sum r``, ``sum r x``,
    ``sum r x^2`` per component, then ``pi = S0/N``, ``mu = S1/S0``,
    ``sigma^2 = S2/S0 - mu^2 + reg_covar``; scalar variances, no Cholesky, no ``(N, K)`` matrix
    kept.  Built by :func:`make_em_step_1d` (which :func:`run_em` uses to precompute once).

    Args:
        params: 1-D mixture (``means (K, 1)``, ``covariances (K, 1, 1)``).
        x: ``(N, 1)`` or ``(N,)`` data.
    """
    return make_em_step_1d(x, reg_covar)(params)


def iterate(step, params0: MixtureParams, *, max_iter: int, tol: float) -> EMResult:
    """Run ``step`` until the objective increase is below ``tol`` or ``max_iter`` M-steps.

    This is the loop of Algorithms 5 and 7 as a ``lax.while_loop``.  ``step(params)`` returns
    ``(next_params, objective_at_params, ok)``; iteration j evaluates the objective l_j at the
    current parameters, and stops with them when ``l_j - l_{j-1} < tol`` (j >= 1), when
    ``j == max_iter``, or when ``ok`` is false (then the previous parameters are returned and
    ``EMResult.ok`` is false).  The returned objective is exactly that of the returned parameters.

    Args:
        step: fused E+M step, see above.
        params0: initial parameters.
        max_iter: cap on the number of M-steps (static).
        tol: threshold on the signed increase (``-inf`` never stops early).
    """
    dtype = params0.means.dtype
    trace0 = jnp.full((max_iter + 1,), jnp.nan, dtype=dtype)

    def cond(state):
        return ~state[-1]

    def body(state):
        params, prev_params, prev_obj, j, trace, _, _, _ = state
        nxt, obj, ok = step(params)
        ok = ok & jnp.isfinite(obj)
        trace = trace.at[j].set(jnp.where(ok, obj, jnp.nan))
        conv = (j >= 1) & (obj - prev_obj < tol)
        done = conv | (j >= max_iter) | ~ok
        # on a failed step keep the previous (finite) parameters and objective
        out_params = jax.tree.map(lambda a, b: jnp.where(ok, a, b), params, prev_params)
        out_obj = jnp.where(ok, obj, prev_obj)
        new_params = jax.tree.map(lambda a, b: jnp.where(done, a, b), out_params, nxt)
        keep = jnp.where(done, out_obj, obj)
        return (new_params, params, keep, jnp.where(done, j, j + 1), trace, conv & ok, ok, done)

    state0 = (params0, params0, jnp.array(-jnp.inf, dtype), jnp.array(0), trace0,
              jnp.array(False), jnp.array(True), jnp.array(False))
    params, _, obj, j, trace, conv, ok, _ = lax.while_loop(cond, body, state0)
    j = jnp.where(ok, j, jnp.maximum(j - 1, 0))
    return EMResult(params, obj, j, conv, ok, trace)


def trajectory(step, params0: MixtureParams, num_iter: int):
    """Apply ``step`` exactly ``num_iter`` times with ``lax.scan``; record every iterate.

    Returns:
        ``(params_history, objective_history)`` with leading axis ``num_iter + 1``: the parameters
        psi_0..psi_num_iter and the objective at each (for the thesis's Figs. 6.3-6.4).
    """

    def body(params, _):
        nxt, obj, _ = step(params)
        return nxt, (params, obj)

    last, (hist, objs) = lax.scan(body, params0, None, length=num_iter)
    _, last_obj, _ = step(last)
    hist = jax.tree.map(lambda h, a: jnp.concatenate([h, a[None]]), hist, last)
    return hist, jnp.concatenate([objs, last_obj[None]])


def run_em(
    x: Array,
    params0: MixtureParams,
    *,
    max_iter: int = 100,
    tol: float = THESIS_TOL,
    reg_covar: Array | float = 0.0,
) -> EMResult:
    """Algorithm 5 from ``params0`` (pure; jit and vmap over data sets and restarts).

    Args:
        x: ``(N,)`` or ``(N, D)`` data [units].
        params0: initial mixture (K components, dimension D).
        max_iter: iteration cap (thesis: 100).
        tol: stopping threshold on the log-likelihood increase (thesis: exp(-6) [A-28]).
        reg_covar: diagonal covariance floor [units^2].

    Example:
        >>> res = run_em(x, init_thesis_random(key, x, 2))       # doctest: +SKIP
    """
    x = _as_2d(x)
    if x.shape[1] == 1:
        step = make_em_step_1d(x, reg_covar)
    else:
        def step(p):
            return em_step(p, x, reg_covar)
    return iterate(step, params0, max_iter=max_iter, tol=tol)


# ----------------------------------------------------------------------------------------------
# Initialisation
# ----------------------------------------------------------------------------------------------


def init_thesis_random(key: Array, x: Array, num_components: int) -> MixtureParams:
    """The thesis's random start [A-27] (SPEC 8.4-A).

    ``mu_0^(k) = u_k * max_n x_n`` per dimension with ``u_k ~ U(0, 1)^D``;
    ``Sigma_0^(k) = max_{n,d} |x_nd| * I``; ``pi_0`` uniform [NIT].

    Args:
        key: PRNG key.
        x: ``(N, D)`` or ``(N,)`` data.
        num_components: K.
    """
    x = _as_2d(x)
    d = x.shape[1]
    u = jax.random.uniform(key, (num_components, d), dtype=x.dtype)
    means = u * jnp.max(x, axis=0)
    scale = jnp.max(jnp.abs(x))
    covs = jnp.broadcast_to(scale * jnp.eye(d, dtype=x.dtype), (num_components, d, d))
    weights = jnp.full((num_components,), 1.0 / num_components, dtype=x.dtype)
    return MixtureParams(weights, means, covs)


def init_kmeans_plus_plus(key: Array, x: Array, num_components: int) -> MixtureParams:
    """k-means++ seeding, hard assignment to the nearest seed, then one M-step.

    Seeds: the first uniformly, each next with probability proportional to the squared distance to
    the nearest seed so far.  Each component's covariance is that of its points plus 1e-3 times the
    data covariance (so a one-point cluster does not start collapsed); weights are the cluster
    fractions (floored, renormalised).
    """
    x = _as_2d(x)
    n, d = x.shape
    keys = jax.random.split(key, num_components)
    first = x[jax.random.randint(keys[0], (), 0, n)]
    centres = jnp.zeros((num_components, d), x.dtype).at[0].set(first)
    d2 = jnp.sum((x - first) ** 2, axis=1)
    for k in range(1, num_components):  # static K
        logits = jnp.log(jnp.maximum(d2, 0.0))  # chosen points have d2 = 0 -> never again
        idx = jax.random.categorical(keys[k], jnp.where(jnp.any(d2 > 0), logits, 0.0))
        centres = centres.at[k].set(x[idx])
        d2 = jnp.minimum(d2, jnp.sum((x - x[idx]) ** 2, axis=1))
    dist = jnp.sum((x[:, None, :] - centres[None]) ** 2, axis=2)
    resp = jax.nn.one_hot(jnp.argmin(dist, axis=1), num_components, dtype=x.dtype)
    data_cov = jnp.atleast_2d(jnp.cov(x, rowvar=False))
    params = m_step(x, resp, 0.0)
    covs = params.covariances + 1e-3 * data_cov
    weights = jnp.maximum(params.weights, 1.0 / n)
    return MixtureParams(weights / jnp.sum(weights), params.means, covs)


_INITS = {"kmeans++": init_kmeans_plus_plus, "random": init_thesis_random}


def _init_batch(key: Array, x: Array, num_components: int, num_restarts: int, init: str):
    """Initial parameters for every restart, leading axis ``num_restarts``.

    ``init`` is ``"kmeans++"``, ``"random"`` (thesis [A-27]) or ``"mixed"`` (even restarts
    k-means++, odd ones random; restart 0 is k-means++).
    """
    keys = jax.random.split(key, num_restarts)
    if init in _INITS:
        return jax.vmap(lambda k: _INITS[init](k, x, num_components))(keys)
    if init != "mixed":
        raise ValueError(f"init must be 'kmeans++', 'random' or 'mixed', got {init!r}")
    kpp = jax.vmap(lambda k: init_kmeans_plus_plus(k, x, num_components))(keys)
    rnd = jax.vmap(lambda k: init_thesis_random(k, x, num_components))(keys)
    even = (jnp.arange(num_restarts) % 2) == 0

    def pick(a, b):
        return jnp.where(even.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, kpp, rnd)


def select_best(results: EMResult) -> tuple[EMResult, Array]:
    """Pick the restart with the highest finite objective from a batched :class:`EMResult`.

    Returns:
        ``(best, index)``.
    """
    score = jnp.where(results.ok & jnp.isfinite(results.objective), results.objective, -jnp.inf)
    idx = jnp.argmax(score)
    return jax.tree.map(lambda a: a[idx], results), idx


def fit_em(
    key: Array,
    x: Array,
    num_components: int,
    *,
    num_restarts: int = 4,
    init: str = "mixed",
    max_iter: int = 100,
    tol: float = THESIS_TOL,
    reg_covar: Array | float = 0.0,
) -> tuple[EMResult, EMResult]:
    """EM with restarts run in parallel (``vmap``); the best log-likelihood is kept.

    Pure and jittable with ``num_components``, ``num_restarts``, ``init``, ``max_iter`` static.

    Args:
        key: PRNG key for the initialisations.
        x: ``(N,)`` or ``(N, D)`` data.
        num_components: K.
        num_restarts: number of starts (>= 1).
        init: ``"mixed"`` (default), ``"kmeans++"`` or ``"random"`` (the thesis's, [A-27]).
        max_iter, tol, reg_covar: see :func:`run_em`.

    Returns:
        ``(best, all_restarts)``: the best :class:`EMResult` and the batched results.
    """
    x = _as_2d(x)
    inits = _init_batch(key, x, num_components, num_restarts, init)
    runs = jax.vmap(
        lambda p: run_em(x, p, max_iter=max_iter, tol=tol, reg_covar=reg_covar)
    )(inits)
    best, _ = select_best(runs)
    return best, runs


# ----------------------------------------------------------------------------------------------
# Host-side convenience (used by toapos.fit_mixture)
# ----------------------------------------------------------------------------------------------

_fit_em_jit = jax.jit(
    fit_em, static_argnames=("num_components", "num_restarts", "init", "max_iter")
)


def result_to_fit(method: str, res: EMResult, x, seconds: float, info: dict):
    """Convert one :class:`EMResult` into a :class:`~toapos.inference.mixture_fit.MixtureFit`.

    ``log_likelihood`` is the plain log-likelihood (6.4) at the returned parameters (for QB it is
    recomputed; the penalised objective stays in ``objective_trace``).
    """
    import numpy as np

    from toapos.inference.mixture_fit import MixtureFit

    n_it = int(res.num_iterations)
    trace = np.asarray(res.objective_trace)[: n_it + 1]
    ll = float(log_likelihood(res.params, jnp.asarray(x)))
    return MixtureFit(
        method=method,
        weights=np.asarray(res.params.weights),
        means=np.asarray(res.params.means),
        covariances=np.asarray(res.params.covariances),
        log_likelihood=ll,
        num_iterations=n_it,
        converged=bool(res.converged),
        objective_trace=trace,
        seconds=seconds,
        data=np.asarray(x),
        info=info,
    )


def fit_mixture_em(x, num_components: int, *, seed: int = 0, max_iter=None, tol=None,
                   num_restarts=None, init=None, reg_covar=None):
    """EM behind :func:`toapos.fit_mixture` (validated ``(N, D)`` float data)."""
    import time

    import numpy as np

    from toapos.inference.mixture_fit import _warn_collapsed

    t0 = time.perf_counter()
    xj = jnp.asarray(x)
    reg = default_reg_covar(xj) if reg_covar is None else jnp.asarray(reg_covar, xj.dtype)
    best, runs = _fit_em_jit(
        jax.random.PRNGKey(seed), xj, num_components=num_components,
        num_restarts=4 if num_restarts is None else int(num_restarts),
        init="mixed" if init is None else init,
        max_iter=100 if max_iter is None else int(max_iter),
        tol=THESIS_TOL if tol is None else float(tol), reg_covar=reg,
    )
    jax.block_until_ready(best)
    seconds = time.perf_counter() - t0
    if not bool(best.ok):
        raise ValueError("em: every restart produced a non-finite log-likelihood")
    info = {
        "restart_log_likelihoods": np.asarray(runs.objective).tolist(),
        "reg_covar": float(reg),
        "init": "mixed" if init is None else init,
        "tol": THESIS_TOL if tol is None else float(tol),
    }
    fit = result_to_fit("em", best, x, seconds, info)
    _warn_collapsed(fit.covariances, fit.weights, x.shape[0], float(reg), "em")
    return fit
