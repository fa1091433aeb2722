"""Dense joint-Gaussian oracle for linear Gaussian state-space filtering (NumPy only).

Builds the joint Gaussian of all states ``x_{1:T}`` and observed measurements and conditions it
directly, with no recursion: an implementation independent of any Kalman-filter code.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import multivariate_normal


def dense_filter(m1, P1, F, Q, H, R, ys, masks=None, smooth=False):
    """Filtering means/covariances and total log-likelihood of a linear Gaussian SSM.

    ``x_1 ~ N(m1, P1)``, ``x_{t+1} = F x_t + w``, ``w ~ N(0, Q)``, ``y_t = H x_t + e``,
    ``e ~ N(0, R)``; ``masks[t, j]`` False drops ``y_t[j]``.  ``H``/``R`` may be per step.

    ``smooth=True`` conditions every state on all measurements (the fixed-interval smoother).

    Returns:
        ``(means (T, n), covs (T, n, n), log_lik)``.
    """
    ys = np.asarray(ys, float)
    T, m = ys.shape
    n = len(m1)
    Hs = np.broadcast_to(H, (T, m, n)) if np.ndim(H) == 2 else np.asarray(H)
    Rs = np.broadcast_to(R, (T, m, m)) if np.ndim(R) == 2 else np.asarray(R)
    masks = np.ones((T, m), bool) if masks is None else np.asarray(masks, bool)
    # x = A u + b with u = (x_1 - m1, w_2, ..., w_T) ~ N(0, blockdiag(P1, Q, ..., Q))
    mean_x = np.zeros(T * n)
    A = np.zeros((T * n, T * n))
    cur_mean = np.asarray(m1, float)
    cur_A = np.zeros((n, T * n))
    cur_A[:, :n] = np.eye(n)
    for t in range(T):
        if t > 0:
            cur_mean = F @ cur_mean
            cur_A = F @ cur_A
            cur_A[:, t * n : (t + 1) * n] += np.eye(n)
        mean_x[t * n : (t + 1) * n] = cur_mean
        A[t * n : (t + 1) * n] = cur_A
    Su = np.zeros((T * n, T * n))
    Su[:n, :n] = P1
    for t in range(1, T):
        Su[t * n : (t + 1) * n, t * n : (t + 1) * n] = Q
    Sx = A @ Su @ A.T
    # observed entries, in time order
    rows, y_obs, t_of = [], [], []
    Hbig = []
    Rbig_blocks = []
    for t in range(T):
        idx = np.flatnonzero(masks[t])
        for j in idx:
            row = np.zeros(T * n)
            row[t * n : (t + 1) * n] = Hs[t][j]
            Hbig.append(row)
            y_obs.append(ys[t, j])
            t_of.append(t)
        Rbig_blocks.append(Rs[t][np.ix_(idx, idx)])
        rows.append(len(idx))
    Hbig = np.array(Hbig).reshape(-1, T * n)
    y_obs = np.array(y_obs)
    t_of = np.array(t_of)
    Rbig = np.zeros((len(y_obs), len(y_obs)))
    k = 0
    for blk in Rbig_blocks:
        Rbig[k : k + len(blk), k : k + len(blk)] = blk
        k += len(blk)
    Sy = Hbig @ Sx @ Hbig.T + Rbig
    Sxy = Sx @ Hbig.T
    mu_y = Hbig @ mean_x
    means, covs = np.zeros((T, n)), np.zeros((T, n, n))
    for t in range(T):
        sel = np.ones_like(t_of, bool) if smooth else t_of <= t
        blk = slice(t * n, (t + 1) * n)
        if not sel.any():
            means[t], covs[t] = mean_x[blk], Sx[blk, blk]
            continue
        Syy = Sy[np.ix_(sel, sel)]
        Kt = np.linalg.solve(Syy, Sxy[blk][:, sel].T).T
        means[t] = mean_x[blk] + Kt @ (y_obs[sel] - mu_y[sel])
        covs[t] = Sx[blk, blk] - Kt @ Sxy[blk][:, sel].T
    ll = multivariate_normal(mu_y, Sy).logpdf(y_obs) if len(y_obs) else 0.0
    return means, covs, float(ll)
