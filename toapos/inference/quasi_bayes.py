"""Quasi-Bayes (QB) penalised-likelihood EM for Gaussian mixtures (Sec. 6.1.4; Algorithm 7).

Objective (6.23), maximised by EM because the penalty does not involve the labels::

    l_QB(psi) = log p(e | psi) + sum_k (a_k/2) log|Sigma_k^-1|
                - 1/2 sum_k tr(Sigma_k^-1 [c_k (m_k - mu_k)(m_k - mu_k)^T + B_k])

E-step (6.24)/(6.30) as in EM; closed-form M-step applied in the order pi -> mu -> Sigma:
(6.26) ``pi_k = N_k / N``; (6.27b) ``mu_k = (c_k m_k + sum_n z_nk e_n) / (c_k + N_k)``;
(6.28b) ``Sigma_k = [B_k + sum_n z_nk (e_n-mu_k)(e_n-mu_k)^T + c_k (m_k-mu_k)(m_k-mu_k)^T]
/ (a_k + N_k)``.  This is the exact maximiser of the penalised expected complete-data
log-likelihood, so the objective never decreases (tested).

Design parameters from the shared prior (Algorithm 7): ``a = nu0 - K`` as printed, or
``a = nu0 - D`` with ``a_rule="D"`` [A-17]; ``c = tau``; ``B = Omega0``; ``m = m0``.  With
``a = c = 0`` and ``B = 0`` QB is EM exactly (tested to 1e-10).  ``a_k + N_k`` must stay positive;
a step that would break this stops the loop with ``EMResult.ok = False`` and the host layer
raises a ``ValueError`` that says so.

Weights, padding and the outlier background follow the kernel contract of
:mod:`toapos.inference.em`: :func:`qb_update` (any D) and :func:`make_qb_update_1d` (D = 1, the
fused one-pass statistics) take per-row frequency weights (l_QB = sum_n w_n log p(x_n) +
penalty; zero-weight rows change nothing) and an optional
:class:`~toapos.models.noise.UniformBackground` whose weight is fitted like a mixing weight (no
penalty on it).

Initialisation [A-18]: given parameters (default; the same starts as EM), or ``init="prior"``:
draws from the priors (6.22): ``Sigma ~ IW(nu0, Omega0)``, ``mu | Sigma ~ N(m0, Sigma / tau)``,
``pi`` uniform.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.scipy.linalg import cho_solve

from toapos.inference import em
from toapos.inference.fit_result import MixtureFit
from toapos.inference.gibbs import sample_prior
from toapos.models.mixture import MixtureParams, MixturePrior, _default_prior_jit
from toapos.models.noise import UniformBackground

__all__ = [
    "QBPenalty",
    "fit_mixture_qb",
    "fit_qb",
    "init_from_prior",
    "make_qb_update_1d",
    "penalty",
    "penalty_from_prior",
    "qb_m_step",
    "qb_objective",
    "qb_step",
    "qb_update",
    "run_qb",
    "zero_penalty",
]


class QBPenalty(NamedTuple):
    """Design parameters of the QB penalty (6.23), one per component.

    Attributes:
        a: ``(K,)`` exponent of ``|Sigma^-1|`` (a = nu0 - K as printed, [A-17]).
        c: ``(K,)`` precision scale of the mean penalty (c = tau).
        B: ``(K, D, D)`` scale matrix (B = Omega0) [units^2].
        m: ``(K, D)`` centre of the mean penalty (m = m0) [units].
    """

    a: Array
    c: Array
    B: Array
    m: Array


def penalty_from_prior(prior: MixturePrior, a_rule: str = "K") -> QBPenalty:
    """Algorithm 7's design: a = nu0 - K (or nu0 - D [A-17]), c = tau, B = Omega0, m = m0."""
    k, d = prior.m0.shape
    if a_rule not in ("K", "D"):
        raise ValueError(f"a_rule must be 'K' (a = nu0 - K, as printed) or 'D'; got {a_rule!r}")
    a = prior.nu0 - (k if a_rule == "K" else d)
    return QBPenalty(a=a, c=prior.tau, B=prior.omega0, m=prior.m0)


def zero_penalty(num_components: int, dim: int, dtype=jnp.float64) -> QBPenalty:
    """The penalty with a = c = 0, B = 0: QB reduces to plain EM (maximum likelihood)."""
    k, d = num_components, dim
    z = jnp.zeros((k,), dtype)
    return QBPenalty(z, z, jnp.zeros((k, d, d), dtype), jnp.zeros((k, d), dtype))


def penalty(params: MixtureParams, pen: QBPenalty) -> Array:
    """Penalty of (6.23): ``sum_k (a/2) log|S^-1| - tr(S^-1 [c (m-mu)(m-mu)^T + B]) / 2``.

    Components of weight exactly 0 (padding of a K_max-component state) do not count.
    """
    chol = jnp.linalg.cholesky(params.covariances)  # (K, D, D)
    log_det_prec = -2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    dm = pen.m - params.means  # (K, D)
    mat = pen.c[:, None, None] * dm[:, :, None] * dm[:, None, :] + pen.B
    tr = jnp.trace(jax.vmap(lambda l, m: cho_solve((l, True), m))(chol, mat), axis1=-2, axis2=-1)
    return jnp.sum(jnp.where(params.weights > 0, 0.5 * pen.a * log_det_prec - 0.5 * tr, 0.0))


def qb_objective(params: MixtureParams, x: Array, pen: QBPenalty, weights: Array | None = None,
                 background: UniformBackground | None = None) -> Array:
    """Penalised log-likelihood l_QB (6.23) of ``x (N, D)`` at ``params`` (weighted)."""
    return em.log_likelihood(params, x, weights, background) + penalty(params, pen)


def _qb_covariances(pen: QBPenalty, nk: Array, means: Array, scatter: Array,
                    reg_covar) -> tuple[Array, Array]:
    """(6.28b) from the scatter about the new means; ``ok = a_k + N_k > 0`` (live components)."""
    d = means.shape[-1]
    dm = pen.m - means
    num = pen.B + scatter + pen.c[:, None, None] * dm[:, :, None] * dm[:, None, :]
    denom = pen.a + nk
    covs = num / denom[:, None, None]
    covs = 0.5 * (covs + jnp.swapaxes(covs, -1, -2)) + reg_covar * jnp.eye(d, dtype=means.dtype)
    return covs, denom


def qb_m_step(x: Array, resp: Array, pen: QBPenalty, reg_covar: Array | float = 0.0,
              weights: Array | None = None, outlier_count: Array | float = 0.0):
    """QB M-step (6.26), (6.27b), (6.28b), sequentially pi -> mu -> Sigma (weighted).

    Args:
        x: ``(N, D)`` data.
        resp: ``(N, K)`` responsibilities of the Gaussian components.
        pen: design parameters.
        reg_covar: optional extra diagonal floor [units^2] (default 0: B keeps Sigma PD).
        weights: ``(N,)`` frequency weights (None = ones).
        outlier_count: the background's weighted share ``sum_n w_n zeta_n0`` (0 without one).

    Returns:
        ``(params, ok)`` with ``ok = all(a_k + N_k > 0)``.
    """
    w = em._row_weights(x, weights)
    rw = resp * w[:, None]
    nk = em._counts(rw)
    weights_k = em._gaussian_weights(nk, jnp.sum(w), outlier_count)  # (6.26)
    means = (pen.c[:, None] * pen.m + rw.T @ x) / (pen.c + nk)[:, None]  # (6.27b)
    diff = x[None, :, :] - means[:, None, :]
    scatter = jnp.einsum("nk,kni,knj->kij", rw, diff, diff)
    covs, denom = _qb_covariances(pen, nk, means, scatter, reg_covar)  # (6.28b)
    return MixtureParams(weights_k, means, covs), jnp.all(denom > 0)


def qb_update(params: MixtureParams, x: Array, weights: Array | None, pen: QBPenalty,
              reg_covar: Array | float = 0.0, background: UniformBackground | None = None):
    """One weighted QB iteration (general D): E-step (6.30) + M-step (6.26)-(6.28b).

    Returns:
        ``(next_params, next_background, l_QB_at_params, ok)`` (see the kernel contract in
        :mod:`toapos.inference.em`).
    """
    x = em._as_2d(x)
    w = em._row_weights(x, weights)
    k = params.weights.shape[0]
    log_resp, ll = em.e_step(params, x, w, background)
    resp = jnp.exp(log_resp)
    n0 = 0.0 if background is None else jnp.sum(w * resp[:, k])
    new, _ = qb_m_step(x, resp[:, :k], pen, reg_covar, w, n0)
    nk = em._counts(resp[:, :k] * w[:, None])
    ok = jnp.all(jnp.where(params.weights > 0, pen.a + nk > 0, True)) & (jnp.sum(w) - n0 > 0)
    return (em._freeze_dead(new, params), em._next_background(background, n0, jnp.sum(w)),
            ll + penalty(params, pen), ok)


def make_qb_update_1d(x: Array, weights: Array | None, pen: QBPenalty,
                      reg_covar: Array | float = 0.0, chunk: int | None = None):
    """The fused 1-D QB iteration: one pass of :func:`toapos.inference.em.make_stats_1d`.

    From ``S0, S1, S2`` (centred coordinates): (6.27b) ``mu = (c m + S1) / (c + S0)``, the
    scatter about it ``S2 - 2 mu S1 + mu^2 S0``, then (6.28b).  Same iteration as
    :func:`qb_update` (tested to round-off).

    Returns:
        ``update(params, background) -> (next_params, next_background, l_QB, ok)``.
    """
    pre = em.make_stats_1d(x, weights, chunk)
    eps = 10 * jnp.finfo(pre.shift.dtype).eps
    m = pen.m[:, 0] - pre.shift

    def update(params: MixtureParams, background: UniformBackground | None = None):
        k = params.weights.shape[0]
        stats, ll = pre.stats(params, background)
        n0 = 0.0 if background is None else stats[k, 0]
        s0, s1, s2 = stats[:k, 0] + eps, stats[:k, 1], stats[:k, 2]
        mu = (pen.c * m + s1) / (pen.c + s0)  # (6.27b)
        scatter = jnp.maximum(s2 - 2.0 * mu * s1 + mu * mu * s0, 0.0)
        covs, denom = _qb_covariances(pen, s0, (mu + pre.shift)[:, None],
                                      scatter[:, None, None], reg_covar)
        new = MixtureParams(em._gaussian_weights(s0, pre.total, n0),
                            (mu + pre.shift)[:, None], covs)
        ok = jnp.all(jnp.where(params.weights > 0, denom > 0, True)) & (pre.total - n0 > 0)
        return (em._freeze_dead(new, params), em._next_background(background, n0, pre.total),
                ll + penalty(params, pen), ok)

    return update


def qb_step(params: MixtureParams, x: Array, pen: QBPenalty, reg_covar: Array | float = 0.0,
            weights: Array | None = None):
    """One QB iteration without a background: ``(next_params, l_QB_at_params, ok)``."""
    new, _, obj, ok = qb_update(params, x, weights, pen, reg_covar)
    return new, obj, ok


def run_qb(
    x: Array,
    params0: MixtureParams,
    pen: QBPenalty,
    *,
    max_iter: int = 100,
    tol: float = em.THESIS_TOL,
    reg_covar: Array | float = 0.0,
    weights: Array | None = None,
    background: UniformBackground | None = None,
) -> em.EMResult:
    """Algorithm 7 from ``params0`` (pure; jit and vmap over data sets and restarts).

    The stopping rule is the thesis's on the penalised objective (6.29)-(6.31):
    ``l_new - l_old < tol`` (exp(-6) [A-28]) or ``max_iter`` (100) iterations.  One-dimensional
    data use the fused pass (:func:`make_qb_update_1d`).

    Args:
        x: ``(N,)`` or ``(N, D)`` data.
        params0: initial parameters.
        pen: :class:`QBPenalty` (e.g. :func:`penalty_from_prior`).
        max_iter, tol, reg_covar, weights, background: as :func:`toapos.inference.em.run_em`.

    Returns:
        :class:`~toapos.inference.em.EMResult` whose ``objective`` is l_QB.
    """
    x = em._as_2d(x)
    if x.shape[1] == 1:
        update = make_qb_update_1d(x, weights, pen, reg_covar)
    else:
        def update(p, b):
            return qb_update(p, x, weights, pen, reg_covar, b)
    return em.iterate(em._as_step(update), (params0, background), max_iter=max_iter, tol=tol)


def init_from_prior(key: Array, prior: MixturePrior) -> MixtureParams:
    """Draw a start from the priors (6.22) [A-18]: Sigma ~ IW(nu0, Omega0), mu ~ N(m0, Sigma/tau).

    Weights start uniform.
    """
    p = sample_prior(key, prior)
    k = p.weights.shape[0]
    return MixtureParams(jnp.full((k,), 1.0 / k, p.weights.dtype), p.means, p.covariances)


def fit_qb(
    key: Array,
    x: Array,
    prior: MixturePrior,
    *,
    num_restarts: int = 4,
    init: str = "mixed",
    a_rule: str = "K",
    max_iter: int = 100,
    tol: float = em.THESIS_TOL,
    reg_covar: Array | float = 0.0,
    pen: QBPenalty | None = None,
    weights: Array | None = None,
    background: UniformBackground | None = None,
) -> tuple[em.EMResult, em.EMResult]:
    """QB with restarts run in parallel; the restart with the highest l_QB is kept.

    Args:
        key: PRNG key of the starts.
        x: ``(N,)`` or ``(N, D)`` data.
        prior: shared prior; gives the design parameters (:func:`penalty_from_prior`).
        num_restarts: starts (static).
        init: ``"mixed"``, ``"kmeans++"``, ``"random"`` (as EM) or ``"prior"`` [A-18].
        a_rule: ``"K"`` or ``"D"`` [A-17].
        pen: explicit design parameters (then ``a_rule`` is ignored).
        weights: ``(N,)`` frequency weights (None = ones; zero rows are padding).
        background: initial outlier background, or None (as :func:`~toapos.inference.em.fit_em`).

    Returns:
        ``(best, all_restarts)``.
    """
    x = em._as_2d(x)
    k = prior.m0.shape[0]
    pen = penalty_from_prior(prior, a_rule) if pen is None else pen
    if init == "prior":
        inits = jax.vmap(lambda kk: init_from_prior(kk, prior))(jax.random.split(key, num_restarts))
    else:
        inits = em._init_batch(key, x, k, num_restarts, init,
                               em.init_weights(x, weights, background))
    runs = jax.vmap(
        lambda p: run_qb(x, p, pen, max_iter=max_iter, tol=tol, reg_covar=reg_covar,
                         weights=weights, background=background)
    )(inits)
    best, _ = em.select_best(runs)
    return best, runs


_fit_qb_jit = jax.jit(fit_qb, static_argnames=("num_restarts", "init", "a_rule", "max_iter"))
"""Jitted :func:`fit_qb`; :func:`fit_mixture_qb` passes ``pen`` so ``a_rule`` never recompiles."""


# the host fit's set-up as compiled programs (eagerly, each primitive compiles on its own for
# every new data shape)
_penalty_from_prior_jit = jax.jit(penalty_from_prior, static_argnames=("a_rule",))


def fit_mixture_qb(x, num_components: int, *, seed: int = 0, max_iter=None, tol=None, prior=None,
                   num_restarts=None, init=None, reg_covar=None, a_rule: str = "K",
                   weights=None, outliers="uniform") -> MixtureFit:
    """QB behind :func:`toapos.fit_mixture` (validated ``(N, D)`` float data and weights).

    The default prior is :func:`~toapos.models.mixture.default_prior` of the (weighted) data
    (with the background: of the rows that are not gross outliers);
    ``outliers="uniform"`` (default) adds the background of
    :func:`toapos.inference.em.default_background` [N-36] (no penalty on its weight).
    """
    t0 = time.perf_counter()
    xj = jnp.asarray(x)
    wj = None if weights is None else jnp.asarray(weights, xj.dtype)
    background, num_gross = em.prepare_background(x, num_components, outliers, weights)
    # with a background the default prior is that of the rows that are not gross outliers:
    # a counter wrap at 3e5 m must not set the prior scale of metre-sized errors [N-36]
    prior = _default_prior_jit(xj, num_components,
                               weights=em._init_weights_jit(xj, wj, background)) \
        if prior is None else prior
    if prior.m0.shape != (num_components, xj.shape[1]):
        raise ValueError(f"prior is for {prior.m0.shape[0]} components of dimension "
                         f"{prior.m0.shape[1]}, data need ({num_components}, {xj.shape[1]})")
    pen = _penalty_from_prior_jit(prior, a_rule)
    init = "mixed" if init is None else init
    tol = em.THESIS_TOL if tol is None else float(tol)
    best, runs = _fit_qb_jit(
        jax.random.PRNGKey(seed), xj, prior,
        num_restarts=4 if num_restarts is None else int(num_restarts), init=init, pen=pen,
        max_iter=100 if max_iter is None else int(max_iter), tol=tol,
        reg_covar=0.0 if reg_covar is None else float(reg_covar), weights=wj,
        background=background,
    )
    jax.block_until_ready(best)
    seconds = time.perf_counter() - t0
    if not bool(best.ok):
        a = np.asarray(pen.a)
        raise ValueError(
            f"qb: a + N_k <= 0 for a component (a = nu0 - {a_rule} = {a.min():g}): the M-step "
            "(6.28b) is undefined; increase nu0 or use a_rule='D' (CLI: --a-rule D)"
        )
    info = {
        "restart_objectives": np.asarray(runs.objective).tolist(),
        "a": np.asarray(pen.a).tolist(),
        "a_rule": a_rule,
        "init": init,
        "tol": tol,
        "penalised_objective": float(best.objective),
        "outliers": outliers,
        "num_gross_outliers": num_gross,
    }
    return em.check_background_share(em.result_to_fit("qb", best, x, seconds, info, weights))
