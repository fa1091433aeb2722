"""NLOS-aware extended Kalman filter: a Markov mode per link over its error-mixture components.

The jump Markov model (3.23) with one mode chain per measurement link.  Each link (a TOA to one
station, a TOF round trip, a TDOA against a reference) has an error density that is a Gaussian
mixture with components ``k = 1..K`` (e.g. LOS, multipath, NLOS, fitted by ``toapos fit``),
optionally plus a uniform outlier component; the component in force is the link's mode
``s_t in {1..K, out}``:

    y_t = h(x_t) + e_t,    e_t | s_t = k ~ N(mu_k, v_k),    e_t | s_t = out ~ U(a, b)
    p(s_t = b | s_{t-1} = a) = stay [a = b] + (1 - stay) w_b                          (sticky)

so leaving a mode goes to the fitted weights ``w`` (which are also the chain's stationary law),
and after ``d`` steps ``P(s_t | s_{t-d} = a) = w + stay^d (e_a - w)``: a link that was not
measured for a while relaxes towards ``w`` in closed form.

The filter (:func:`nlos_ekf`) carries, besides the Gaussian ``N(x, P)`` of the state, each
link's filtered mode probabilities.  An epoch's rows are linearised once at the predicted mean
(as the EKF, Algorithm 2) and processed one after another; each row's update is the Gaussian sum
over its components, merged by moments (a first-order generalised pseudo-Bayesian update per
link):

    nu_k = y - h(x^-) - H (x - x^-) - mu_k,    S_k = H P H^T + v_k
    p(s = k | y) ∝ p(s = k | y_{1:t-1}) N(nu_k; 0, S_k),   outlier: ∝ p(out) / (b - a)
    x_k = x + K_k nu_k,   P_k = (I - K_k H) P (I - K_k H)^T + K_k v_k K_k^T,   x_out = x
    x <- sum_k p_k x_k,   P <- sum_k p_k [P_k + (x_k - x)(x_k - x)^T]

Cost per epoch is linear in the number of rows (times K), not K^rows.  Why this update and not
IMM/GPB2 over the joint modes: the joint mode space of L links has K^L states; the per-link
update keeps the links' modes independent given the past, which is exact for one link and, on
the small linear problems of the tests, stays within a small fraction of a posterior standard
deviation of the exact Gaussian sum over every joint mode sequence.

Reduction cases (tested): with K = 1 and no outlier component the filter is the EKF with a
diagonal R (rows processed sequentially at one linearisation point are the batch update); with
``stay = 1`` and one-hot weights it is the EKF with the chosen components' means and variances.

Re-seeding (optional): given a snapshot fix per epoch, when the predicted position and the fix
disagree beyond a chi-square threshold for ``reseed_after`` consecutive epochs, the filter
restarts from the fix (position and its covariance, velocity 0 with ``reseed_vel_var``) instead
of locking onto a wrong track.

Shapes: T epochs, M rows per epoch (padded, masked), C = K + 1 mode columns per row (the last
column is the outlier mode; its log weight is -inf when a row's density has no background),
L links, n state dimensions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.special import logsumexp

from toapos.inference.kalman import predict
from toapos.models.dynamics import LinearDynamics

__all__ = ["LinkModes", "NlosFilterResult", "STATUS_OK", "STATUS_PREDICTED", "STATUS_RESEEDED",
           "mixture_update", "nlos_ekf"]

_LOG_2PI = math.log(2.0 * math.pi)
#: ``status`` codes of :class:`NlosFilterResult`.
STATUS_OK, STATUS_PREDICTED, STATUS_RESEEDED = 0, 1, 2


class LinkModes(NamedTuple):
    """The per-row mode model of an epoch stack (leading axis T, rows M, mode columns C).

    Attributes:
        link: ``(T, M)`` int, the link of each row in ``[0, num_links)`` (padding rows: any).
        log_weights: ``(T, M, C)`` log fitted weights ``log w`` of the row's modes (columns
            ``0..C-2`` Gaussian, ``C-1`` the outlier mode; ``-inf`` for absent components).
        means: ``(T, M, C)`` component error means [row units] (outlier column ignored).
        variances: ``(T, M, C)`` component error variances [row units^2] (> 0).
        log_outlier_density: ``(T, M)`` ``-log(b - a)`` of the outlier mode.
    """

    link: jnp.ndarray
    log_weights: jnp.ndarray
    means: jnp.ndarray
    variances: jnp.ndarray
    log_outlier_density: jnp.ndarray


class NlosFilterResult(NamedTuple):
    """Output of :func:`nlos_ekf`.

    Attributes:
        filtered_means: ``(T, n)``; filtered_covs: ``(T, n, n)``.
        predicted_means: ``(T, n)``; predicted_covs: ``(T, n, n)`` (the prior of each step, after
            a re-seed the re-seeded state).
        step_log_likelihoods: ``(T,)`` log p(y_t | y_{1:t-1}) of the kept rows (approximate: each
            row's predictive density under the merged state).
        log_likelihood: ``()`` their sum.
        mode_probs: ``(T, M, C)`` each row's posterior mode probabilities (padding rows: the
            prior).
        status: ``(T,)`` int, :data:`STATUS_OK`, :data:`STATUS_PREDICTED` (no usable row) or
            :data:`STATUS_RESEEDED`.
    """

    filtered_means: jnp.ndarray
    filtered_covs: jnp.ndarray
    predicted_means: jnp.ndarray
    predicted_covs: jnp.ndarray
    step_log_likelihoods: jnp.ndarray
    log_likelihood: jnp.ndarray
    mode_probs: jnp.ndarray
    status: jnp.ndarray


def _symmetrise(P):
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


def mixture_update(mean, cov, H, residual, log_prior, means, variances, log_outlier_density):
    """One row's Gaussian-sum update, merged by moments (module docstring).

    Args:
        mean: ``(n,)`` current mean; cov: ``(n, n)``.
        H: ``(n,)`` the row's Jacobian.
        residual: ``()`` ``y - h(x^-) - H (x - x^-)`` (the innovation before the component mean).
        log_prior: ``(C,)`` log p(s = k | past) (last column: the outlier mode).
        means, variances: ``(C,)`` component error means and variances (last column ignored).
        log_outlier_density: ``()`` log density of the outlier mode.

    Returns:
        ``(mean, cov, log_posterior (C,), log_lik ())``: the merged moments, the posterior mode
        log probabilities and the row's predictive log density ``log sum_k p_k N(nu_k; 0, S_k)``.
    """
    n = mean.shape[-1]
    PH = cov @ H  # (n,)
    s = H @ PH + variances  # (C,)
    nu = residual - means
    ll = -0.5 * (_LOG_2PI + jnp.log(s) + nu * nu / s)
    ll = ll.at[-1].set(log_outlier_density)
    joint = log_prior + ll
    lse = logsumexp(joint)
    post = joint - lse
    p = jnp.exp(post)
    gain = PH[None, :] / s[:, None]  # (C, n)
    gain = gain.at[-1].set(0.0)  # the outlier mode does not update the state
    x_k = mean[None, :] + gain * nu[:, None]
    a = jnp.eye(n, dtype=cov.dtype)[None] - gain[:, :, None] * H[None, None, :]  # (C, n, n)
    P_k = a @ cov @ jnp.swapaxes(a, -1, -2) + variances[:, None, None] * (
        gain[:, :, None] * gain[:, None, :])
    P_k = P_k.at[-1].set(cov)
    x_new = p @ x_k
    d = x_k - x_new
    P_new = jnp.einsum("c,cij->ij", p, P_k) + jnp.einsum("c,ci,cj->ij", p, d, d)
    return x_new, _symmetrise(P_new), post, lse


def _reseed_test(mean, cov, fix, fix_cov, threshold):
    """Squared Mahalanobis distance of the fix from the predicted position, against a gate."""
    d = fix - mean[:2]
    S = cov[:2, :2] + fix_cov
    L = jnp.linalg.cholesky(_symmetrise(S))
    z = jax.scipy.linalg.solve_triangular(L, d, lower=True)
    d2 = z @ z
    return jnp.where(jnp.isfinite(d2), d2 > threshold, False)


@partial(jax.jit, static_argnames=("h", "residual", "num_links", "reseed_after"))
def nlos_ekf(
    initial_mean,
    initial_cov,
    dynamics: LinearDynamics,
    h: Callable,
    residual: Callable,
    emissions,
    specs,
    masks,
    modes: LinkModes,
    *,
    num_links: int,
    stay=0.95,
    fixes=None,
    fix_covs=None,
    fix_valid=None,
    reseed_after: int = 0,
    reseed_threshold: float = 18.42,
    reseed_vel_var: float = 1.0,
) -> NlosFilterResult:
    """NLOS-aware EKF with a sticky Markov mode per link (module docstring; eqs. 3.19-3.20, 3.23).

    Args:
        initial_mean: ``(n,)`` ``x_{1|0}``; initial_cov: ``(n, n)`` ``P_{1|0}``.
        dynamics: ``F``, ``Q`` fixed ``(n, n)`` or per step ``(T, n, n)`` (step t predicts t to
            t + 1).
        h: ``h(state (n,), spec) -> (M,)`` predicted rows (static).
        residual: ``residual(y (M,), state, spec) -> (M,)``, ``y - h`` with wrapped angles
            (static).
        emissions: ``(T, M)``; specs: pytree with leading axis T; masks: ``(T, M)`` bool.
        modes: :class:`LinkModes`.
        num_links: L (static).
        stay: ``()`` or ``(T,)`` probability that a link keeps its mode from one epoch to the next.
        fixes: ``(T, 2)`` snapshot positions for re-seeding, ``fix_covs`` ``(T, 2, 2)`` their
            covariances, ``fix_valid`` ``(T,)`` bool; only used with ``reseed_after > 0``.
        reseed_after: consecutive disagreeing epochs before a re-seed (0 = never; static).
        reseed_threshold: chi-square gate of the disagreement (default chi2_2 at 0.9999).
        reseed_vel_var: velocity variance [m^2/s^2] after a re-seed.

    Returns:
        :class:`NlosFilterResult`.
    """
    emissions = jnp.asarray(emissions)
    T, M = emissions.shape
    n = jnp.shape(initial_mean)[-1]
    dtype = emissions.dtype
    C = modes.log_weights.shape[-1]
    Fs = jnp.broadcast_to(jnp.asarray(dynamics.F, dtype), (T, n, n))
    Qs = jnp.broadcast_to(jnp.asarray(dynamics.Q, dtype), (T, n, n))
    stays = jnp.broadcast_to(jnp.asarray(stay, dtype), (T,))
    masks = jnp.asarray(masks, bool)
    ys = jnp.where(masks, emissions, 0.0)
    if fixes is None or reseed_after <= 0:
        fixes = jnp.zeros((T, 2), dtype)
        fix_covs = jnp.broadcast_to(jnp.eye(2, dtype=dtype), (T, 2, 2))
        fix_valid = jnp.zeros(T, bool)
    link = jnp.clip(jnp.asarray(modes.link, jnp.int32), 0, num_links - 1)
    neg_inf = jnp.asarray(-jnp.inf, dtype)

    def row(carry, inp):
        x, P = carry
        r0, Hm, ok, lp, mu, var, lout, x_lin = inp
        nu = r0 - Hm @ (x - x_lin)
        xn, Pn, post, ll = mixture_update(x, P, Hm, nu, lp, mu, var, lout)
        x = jnp.where(ok, xn, x)
        P = jnp.where(ok, Pn, P)
        return (x, P), (jnp.where(ok, post, lp), jnp.where(ok, ll, 0.0))

    def step(carry, inp):
        mean, cov, probs, last_seen, misses, t = carry
        F, Q, y, mask, spec, lnk, logw, mu, var, lout, stay_t, fix, fix_cov, fix_ok = inp
        # re-seed from the snapshot fix after repeated disagreement
        far = fix_ok & _reseed_test(mean, cov, fix, fix_cov, reseed_threshold)
        misses = jnp.where(far, misses + 1, jnp.where(fix_ok, 0, misses))
        reseed = (reseed_after > 0) & (misses >= max(reseed_after, 1))
        seed_mean = jnp.zeros(n, dtype).at[:2].set(fix)
        seed_cov = (jnp.zeros((n, n), dtype).at[:2, :2].set(fix_cov)
                    + jnp.diag(jnp.zeros(n, dtype).at[2:].set(reseed_vel_var)))
        # mode prediction: P(s_t | s_{t-d} = a) = w + stay^d (p_last - w); never seen -> w
        w = jnp.exp(logw)  # (M, C)
        gap = (t - last_seen[lnk]).astype(dtype)
        seen = last_seen[lnk] >= 0
        decay = jnp.where(seen, stay_t ** gap, 0.0)[:, None]
        prior = w + decay * (probs[lnk] - w)
        log_prior = jnp.where(prior > 0, jnp.log(jnp.where(prior > 0, prior, 1.0)), neg_inf)
        # one linearisation at the prediction, rows one after another
        H = jax.jacfwd(h)(mean, spec)  # (M, n)
        r0 = residual(y, mean, spec)
        x_lin = jnp.broadcast_to(mean, (M, n))
        (xf, Pf), (post, lls) = lax.scan(
            row, (mean, cov), (r0, H, mask, log_prior, mu, var, lout, x_lin))
        any_obs = jnp.any(mask)
        status = jnp.where(reseed, STATUS_RESEEDED,
                           jnp.where(any_obs, STATUS_OK, STATUS_PREDICTED))
        xf = jnp.where(reseed, seed_mean, xf)
        Pf = jnp.where(reseed, seed_cov, Pf)
        step_ll = jnp.where(reseed, 0.0, jnp.sum(lls))
        keep = mask & ~reseed
        # write back the links' mode probabilities (a re-seed forgets nothing about the links)
        new_probs = probs.at[jnp.where(keep, lnk, num_links)].set(jnp.exp(post), mode="drop")
        new_seen = last_seen.at[jnp.where(keep, lnk, num_links)].set(t, mode="drop")
        misses = jnp.where(reseed, 0, misses)
        pm = jnp.where(reseed, seed_mean, mean)
        pc = jnp.where(reseed, seed_cov, cov)
        xp, Pp = predict(xf, Pf, F, Q)
        out = (xf, Pf, pm, pc, step_ll, post, status)
        return (xp, Pp, new_probs, new_seen, misses, t + 1), out

    init = (jnp.asarray(initial_mean, dtype), jnp.asarray(initial_cov, dtype),
            jnp.zeros((num_links, C), dtype), -jnp.ones(num_links, jnp.int32),
            jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    xs = (Fs, Qs, ys, masks, specs, link, jnp.asarray(modes.log_weights, dtype),
          jnp.asarray(modes.means, dtype), jnp.asarray(modes.variances, dtype),
          jnp.asarray(modes.log_outlier_density, dtype), stays, jnp.asarray(fixes, dtype),
          jnp.asarray(fix_covs, dtype), jnp.asarray(fix_valid, bool))
    _, outs = lax.scan(step, init, xs)
    xf, Pf, pm, pc, step_ll, post, status = outs
    return NlosFilterResult(xf, Pf, pm, pc, step_ll, jnp.sum(step_ll), jnp.exp(post),
                            status.astype(jnp.int32))
