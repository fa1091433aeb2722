"""Brute-force oracle for the jump-Markov filter bank: enumerate every mode sequence (NumPy)."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.stats import multivariate_normal


def _kf_sequence(x0, P0, F, Q, H, ys, Ls):
    """Plain KF (no time update at step 1) on one mode sequence's pseudo-measurements."""
    x, P = np.array(x0, float), np.array(P0, float)
    means, covs, lls = [], [], []
    for t, (y, L) in enumerate(zip(ys, Ls, strict=True)):
        if t > 0:
            x, P = F @ x, F @ P @ F.T + Q
        S = H @ P @ H.T + L
        lls.append(multivariate_normal(H @ x, S).logpdf(y))
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (y - H @ x)
        P = P - K @ H @ P
        means.append(x.copy())
        covs.append(P.copy())
    return np.array(means), np.array(covs), np.array(lls)


def enumerate_bank(x0, P0, F, Q, H, pseudo_means, pseudo_covs, log_pi, log_init,
                   log_jac=None):
    """All ``S^T`` sequences: log weights at every prefix and MMSE means ``(T, n)``.

    ``S = pseudo_means.shape[1]`` modes (2 for the thesis's bank); ``log_jac (T, S)`` is added
    to each step's log-likelihood when given.

    ``log_pi[t, a, b]``: log transition from mode index a at t-1 to b at t (t >= 1).

    Returns:
        dict with ``sequences (S^T, T)`` mode indices, ``log_joint (S^T, T)`` unnormalised log
        probabilities of each prefix, ``means (S^T, T, n)`` filtered means along each sequence,
        ``mmse (T, n)`` and ``prefix_log_weights``: per t, {prefix tuple: normalised log weight}.
    """
    T, S = pseudo_means.shape[:2]
    seqs = np.array(list(itertools.product(range(S), repeat=T)))
    all_means, logw = [], []
    for s in seqs:
        ys = pseudo_means[np.arange(T), s]
        Ls = pseudo_covs[np.arange(T), s]
        m, _, ll = _kf_sequence(x0, P0, F, Q, H, ys, Ls)
        if log_jac is not None:
            ll = ll + log_jac[np.arange(T), s]
        lp = np.empty(T)
        lp[0] = log_init[s[0]] + ll[0]
        for t in range(1, T):
            lp[t] = lp[t - 1] + log_pi[t, s[t - 1], s[t]] + ll[t]
        all_means.append(m)
        logw.append(lp)
    all_means = np.array(all_means)
    logw = np.array(logw)  # (S^T, T) joint log prob of the prefix
    mmse = np.zeros((T, all_means.shape[-1]))
    prefix_weights = []
    for t in range(T):
        # distinct prefixes of length t+1 (each appears S^(T-t-1) times among full sequences)
        _, first = np.unique(seqs[:, : t + 1], axis=0, return_index=True)
        lw = logw[first, t]
        lw = lw - np.logaddexp.reduce(lw)
        mmse[t] = np.exp(lw) @ all_means[first, t]
        prefix_weights.append({tuple(seqs[i, : t + 1]): w for i, w in zip(first, lw, strict=True)})
    return {
        "sequences": seqs,
        "log_joint": logw,
        "means": all_means,
        "mmse": mmse,
        "prefix_log_weights": prefix_weights,
    }
