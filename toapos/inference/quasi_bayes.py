"""Quasi-Bayes (QB) penalised-likelihood EM for Gaussian mixtures (SPEC.md 7.4; Algorithm 7).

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

Initialisation [A-18]: given parameters (default; the same starts as EM), or ``init="prior"``:
draws from the priors (6.22): ``Sigma ~ IW(nu0, Omega0)``, ``mu | Sigma ~ N(m0, Sigma / tau)``,
``pi`` uniform.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.scipy.linalg import cho_solve

from toapos.inference import em
from toapos.models.mixture import MixtureParams, MixturePrior

__all__ = [
    "QBPenalty",
    "fit_qb",
    "init_from_prior",
    "penalty",
    "penalty_from_prior",
    "qb_m_step",
    "qb_objective",
    "qb_step",
    "run_qb",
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
    """Penalty of (6.23): ``sum_k (a/2) log|S^-1| - tr(S^-1 [c (m-mu)(m-mu)^T + B]) / 2``."""
    chol = jnp.linalg.cholesky(params.covariances)  # (K, D, D)
    log_det_prec = -2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    dm = pen.m - params.means  # (K, D)
    mat = pen.c[:, None, None] * dm[:, :, None] * dm[:, None, :] + pen.B
    tr = jnp.trace(jax.vmap(lambda l, m: cho_solve((l, True), m))(chol, mat), axis1=-2, axis2=-1)
    return jnp.sum(0.5 * pen.a * log_det_prec - 0.5 * tr)


def qb_objective(params: MixtureParams, x: Array, pen: QBPenalty) -> Array:
    """Penalised log-likelihood l_QB (6.23) of ``x (N, D)`` at ``params``."""
    return em.log_likelihood(params, x) + penalty(params, pen)


def qb_m_step(x: Array, resp: Array, pen: QBPenalty, reg_covar: Array | float = 0.0):
    """QB M-step (6.26), (6.27b), (6.28b), sequentially pi -> mu -> Sigma.

    Args:
        x: ``(N, D)`` data.
        resp: ``(N, K)`` responsibilities.
        pen: design parameters.
        reg_covar: optional extra diagonal floor [units^2] (default 0: B keeps Sigma PD).

    Returns:
        ``(params, ok)`` with ``ok = all(a_k + N_k > 0)``.
    """
    n, d = x.shape
    nk = em._counts(resp)
    weights = nk / n  # (6.26)
    means = (pen.c[:, None] * pen.m + resp.T @ x) / (pen.c + nk)[:, None]  # (6.27b)
    diff = x[None, :, :] - means[:, None, :]
    scatter = jnp.einsum("nk,kni,knj->kij", resp, diff, diff)
    dm = pen.m - means
    num = pen.B + scatter + pen.c[:, None, None] * dm[:, :, None] * dm[:, None, :]
    denom = pen.a + nk
    covs = num / denom[:, None, None]  # (6.28b)
    covs = 0.5 * (covs + jnp.swapaxes(covs, -1, -2)) + reg_covar * jnp.eye(d, dtype=x.dtype)
    return MixtureParams(weights, means, covs), jnp.all(denom > 0)


def qb_step(params: MixtureParams, x: Array, pen: QBPenalty, reg_covar: Array | float = 0.0):
    """One QB iteration: ``(next_params, l_QB_at_params, ok)`` (E-step (6.30) + M-step)."""
    log_resp, ll = em.e_step(params, x)
    new, ok = qb_m_step(x, jnp.exp(log_resp), pen, reg_covar)
    return new, ll + penalty(params, pen), ok


def run_qb(
    x: Array,
    params0: MixtureParams,
    pen: QBPenalty,
    *,
    max_iter: int = 100,
    tol: float = em.THESIS_TOL,
    reg_covar: Array | float = 0.0,
) -> em.EMResult:
    """Algorithm 7 from ``params0`` (pure; jit and vmap over data sets and restarts).

    The stopping rule is the thesis's on the penalised objective (6.29)-(6.31):
    ``l_new - l_old < tol`` (exp(-6) [A-28]) or ``max_iter`` (100) iterations.

    Args:
        x: ``(N,)`` or ``(N, D)`` data.
        params0: initial parameters.
        pen: :class:`QBPenalty` (e.g. :func:`penalty_from_prior`).
        max_iter, tol, reg_covar: as :func:`toapos.inference.em.run_em`.

    Returns:
        :class:`~toapos.inference.em.EMResult` whose ``objective`` is l_QB.
    """
    x = em._as_2d(x)
    return em.iterate(lambda p: qb_step(p, x, pen, reg_covar), params0, max_iter=max_iter,
                      tol=tol)


def init_from_prior(key: Array, prior: MixturePrior) -> MixtureParams:
    """Draw a start from the priors (6.22) [A-18]: Sigma ~ IW(nu0, Omega0), mu ~ N(m0, Sigma/tau).

    Weights start uniform.
    """
    from toapos.inference.gibbs import sample_prior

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

    Returns:
        ``(best, all_restarts)``.
    """
    x = em._as_2d(x)
    k = prior.m0.shape[0]
    pen = penalty_from_prior(prior, a_rule) if pen is None else pen
    if init == "prior":
        inits = jax.vmap(lambda kk: init_from_prior(kk, prior))(jax.random.split(key, num_restarts))
    else:
        inits = em._init_batch(key, x, k, num_restarts, init)
    runs = jax.vmap(
        lambda p: run_qb(x, p, pen, max_iter=max_iter, tol=tol, reg_covar=reg_covar)
    )(inits)
    best, _ = em.select_best(runs)
    return best, runs


_fit_qb_jit = jax.jit(fit_qb, static_argnames=("num_restarts", "init", "a_rule", "max_iter"))
"""Jitted :func:`fit_qb`; :func:`fit_mixture_qb` passes ``pen`` so ``a_rule`` never recompiles."""


def fit_mixture_qb(x, num_components: int, *, seed: int = 0, max_iter=None, tol=None, prior=None,
                   num_restarts=None, init=None, reg_covar=None, a_rule: str = "K"):
    """QB behind :func:`toapos.fit_mixture` (validated ``(N, D)`` float data)."""
    import time

    import numpy as np

    from toapos.models.mixture import default_prior

    t0 = time.perf_counter()
    xj = jnp.asarray(x)
    prior = default_prior(xj, num_components) if prior is None else prior
    if prior.m0.shape != (num_components, xj.shape[1]):
        raise ValueError(f"prior is for {prior.m0.shape[0]} components of dimension "
                         f"{prior.m0.shape[1]}, data need ({num_components}, {xj.shape[1]})")
    pen = penalty_from_prior(prior, a_rule)
    best, runs = _fit_qb_jit(
        jax.random.PRNGKey(seed), xj, prior,
        num_restarts=4 if num_restarts is None else int(num_restarts),
        init="mixed" if init is None else init, pen=pen,
        max_iter=100 if max_iter is None else int(max_iter),
        tol=em.THESIS_TOL if tol is None else float(tol),
        reg_covar=0.0 if reg_covar is None else float(reg_covar),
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
        "init": "mixed" if init is None else init,
        "tol": em.THESIS_TOL if tol is None else float(tol),
        "penalised_objective": float(best.objective),
    }
    return em.result_to_fit("qb", best, x, seconds, info)
