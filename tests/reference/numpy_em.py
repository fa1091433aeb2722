"""Plain NumPy EM for Gaussian mixtures: an independent oracle and the benchmark's reference.

Textbook Algorithm 5 (eqs. 6.7-6.11) written directly with NumPy/SciPy, no JAX: explicit E-step
(log space, scipy logsumexp), explicit M-step.  ``em_1d`` is the vectorised 1-D version used as
the "plain NumPy" baseline of ``benchmarks/bench_em.py``.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp


def log_gauss(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """log N(x_n | mean, cov) for x ``(N, D)`` via Cholesky."""
    d = x.shape[1]
    lower = np.linalg.cholesky(cov)
    z = np.linalg.solve(lower, (x - mean).T)
    return -0.5 * np.sum(z * z, axis=0) - np.sum(np.log(np.diag(lower))) - 0.5 * d * np.log(
        2 * np.pi
    )


def em(x, weights, means, covs, num_iter: int, reg_covar: float = 0.0):
    """Run exactly ``num_iter`` EM iterations from the given start; return params and ll trace.

    Returns:
        ``(weights, means, covs, lls)`` where ``lls[j]`` is the log-likelihood at iterate j
        (length ``num_iter + 1``).
    """
    x = np.asarray(x, float)
    x = x[:, None] if x.ndim == 1 else x
    w, m, c = (np.array(a, float) for a in (weights, means, covs))
    n, d = x.shape
    lls = []
    for _ in range(num_iter + 1):
        lj = np.stack([np.log(w[k]) + log_gauss(x, m[k], c[k]) for k in range(len(w))], axis=1)
        lse = logsumexp(lj, axis=1, keepdims=True)
        lls.append(float(lse.sum()))
        if len(lls) == num_iter + 1:
            break
        r = np.exp(lj - lse)
        nk = r.sum(axis=0) + 10 * np.finfo(float).eps
        w = nk / n
        m = (r.T @ x) / nk[:, None]
        c = np.stack(
            [((r[:, k, None] * (x - m[k])).T @ (x - m[k])) / nk[k] + reg_covar * np.eye(d)
             for k in range(len(w))]
        )
    return w, m, c, np.array(lls)


def em_1d(x, weights, means, variances, num_iter: int, reg_covar: float = 0.0):
    """Vectorised 1-D EM, exactly ``num_iter`` iterations; returns ``(w, mu, var, last_ll)``."""
    x = np.asarray(x, float).reshape(-1)
    w, mu, var = (np.array(a, float).reshape(-1) for a in (weights, means, variances))
    n = x.shape[0]
    ll = -np.inf
    for _ in range(num_iter):
        lj = np.log(w) - 0.5 * np.log(2 * np.pi * var) - 0.5 * (x[:, None] - mu) ** 2 / var
        lse = logsumexp(lj, axis=1, keepdims=True)
        ll = float(lse.sum())
        r = np.exp(lj - lse)
        nk = r.sum(axis=0) + 10 * np.finfo(float).eps
        w = nk / n
        mu = (r.T @ x) / nk
        var = (r * (x[:, None] - mu) ** 2).sum(axis=0) / nk + reg_covar
    return w, mu, var, ll


def em_uniform(x, sample_weights, weights, means, covs, w0, low, high, num_iter: int,
               reg_covar: float = 0.0):
    """Weighted EM with a uniform outlier component on the box [low, high], written plainly.

    Density ``w0 U(box) + (1 - w0) sum_k pi_k N(mu_k, S_k)`` (the Gaussian weights sum to one);
    per iteration: responsibilities of the K Gaussians and of the background, then
    ``w0 = sum_n c_n r_n0 / sum_n c_n``, ``pi_k = N_k / (sum c - N_0)`` and the weighted means and
    covariances.  Exactly ``num_iter`` iterations.

    Returns:
        ``(weights, means, covs, w0, lls)`` with ``lls[j]`` the weighted log-likelihood at
        iterate j (length ``num_iter + 1``).
    """
    x = np.asarray(x, float)
    x = x[:, None] if x.ndim == 1 else x
    c = np.asarray(sample_weights, float)
    w, m, cv = (np.array(a, float) for a in (weights, means, covs))
    low, high = np.atleast_1d(np.asarray(low, float)), np.atleast_1d(np.asarray(high, float))
    n, d = x.shape
    inside = np.all((x >= low) & (x <= high), axis=1)
    log_u = np.where(inside, -np.sum(np.log(high - low)), -np.inf)
    lls = []
    for it in range(num_iter + 1):
        lj = np.stack([np.log(1 - w0) + np.log(w[k]) + log_gauss(x, m[k], cv[k])
                       for k in range(len(w))] + [np.log(w0) + log_u], axis=1)
        lse = logsumexp(lj, axis=1, keepdims=True)
        lls.append(float(np.sum(c * lse[:, 0])))
        if it == num_iter:
            break
        r = np.exp(lj - lse) * c[:, None]
        n0 = r[:, -1].sum()
        nk = r[:, :-1].sum(axis=0) + 10 * np.finfo(float).eps
        w0 = n0 / c.sum()
        w = nk / (c.sum() - n0)
        m = (r[:, :-1].T @ x) / nk[:, None]
        cv = np.stack([((r[:, k, None] * (x - m[k])).T @ (x - m[k])) / nk[k]
                       + reg_covar * np.eye(d) for k in range(len(w))])
    return w, m, cv, w0, np.array(lls)
