"""The NLOS-aware EKF against oracles: EKF reductions, enumeration, exact Gaussian sums, RTS."""

import itertools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal, norm

from toapos.inference.kalman import extended_kalman_filter, rts_smoother
from toapos.inference.nlos_kalman import (
    STATUS_OK,
    STATUS_RESEEDED,
    LinkModes,
    mixture_update,
    nlos_ekf,
)
from toapos.models import measurements as mm
from toapos.models.dynamics import LinearDynamics, constant_velocity

sys.path.insert(0, str(Path(__file__).parent))
from reference.dense_kalman import dense_filter  # noqa: E402

STATIONS = np.array([[0.0, 0.0], [800.0, 100.0], [300.0, 700.0], [-200.0, 500.0]])
T, M = 30, 4


def _toa_problem(rng, sigma=5.0):
    """A CV drive with TOA rows to four stations (exactly the shapes every test here uses)."""
    t = np.arange(T, dtype=float)
    path = np.stack([100.0 + 8.0 * t, 150.0 + 3.0 * t], axis=1)
    r = np.linalg.norm(path[:, None, :] - STATIONS[None], axis=-1)
    y = r + sigma * rng.standard_normal((T, M))
    spec = mm.make_spec(["toa"] * M, STATIONS)
    specs = jax.tree.map(lambda a: jnp.broadcast_to(a, (T,) + a.shape), spec)
    masks = np.ones((T, M), bool)
    masks[7] = False  # prediction only
    masks[12, 1:] = False
    return path, jnp.asarray(y), specs, jnp.asarray(masks)


def _modes(w, mu, var, w_out=0.0, width=1e4):
    """LinkModes with the same K-component density on every row (link = row index)."""
    K = len(w)
    full = lambda a, fill: np.broadcast_to(np.r_[a, fill], (T, M, K + 1))  # noqa: E731
    with np.errstate(divide="ignore"):
        logw = np.log(np.r_[np.asarray(w, float) * (1 - w_out), w_out])
    return LinkModes(
        link=jnp.broadcast_to(jnp.arange(M), (T, M)),
        log_weights=jnp.asarray(np.broadcast_to(logw, (T, M, K + 1))),
        means=jnp.asarray(full(mu, 0.0)),
        variances=jnp.asarray(full(var, 1.0)),
        log_outlier_density=jnp.full((T, M), -np.log(width)),
    )


DYN = constant_velocity(1.0, 1.0)
X0 = jnp.array([90.0, 140.0, 5.0, 0.0])
P0 = jnp.diag(jnp.array([400.0, 400.0, 25.0, 25.0]))


def _run(y, specs, masks, modes, **kw):
    return nlos_ekf(X0, P0, DYN, mm.predict, mm.residual, y, specs, masks, modes,
                    num_links=M, **kw)


def test_one_component_is_the_ekf(rng):
    _, y, specs, masks = _toa_problem(rng)
    res = _run(y, specs, masks, _modes([1.0], [2.0], [25.0]))
    ref = extended_kalman_filter(X0, P0, DYN, mm.predict, 25.0 * jnp.eye(M), y - 2.0, specs,
                                 masks)
    np.testing.assert_allclose(res.filtered_means, ref.filtered_means, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.filtered_covs, ref.filtered_covs, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.step_log_likelihoods, ref.step_log_likelihoods, atol=1e-8)
    np.testing.assert_array_equal(np.asarray(res.status)[[6, 7, 8]], [STATUS_OK, 1, STATUS_OK])


def test_stay_one_with_a_known_mode_is_the_ekf_of_that_mode(rng):
    _, y, specs, masks = _toa_problem(rng)
    modes = _modes([0.0, 1.0, 0.0], [0.0, 30.0, 80.0], [9.0, 200.0, 900.0])
    res = _run(y, specs, masks, modes, stay=1.0)
    ref = extended_kalman_filter(X0, P0, DYN, mm.predict, 200.0 * jnp.eye(M), y - 30.0, specs,
                                 masks)
    np.testing.assert_allclose(res.filtered_means, ref.filtered_means, atol=1e-10)
    np.testing.assert_allclose(res.mode_probs[..., 1][np.asarray(masks)], 1.0, atol=1e-12)


def test_mixture_update_is_enumeration_and_moment_merge(rng):
    n = 4
    A = rng.normal(size=(n, n))
    P = A @ A.T + np.eye(n)
    x = rng.normal(size=n)
    H = rng.normal(size=n)
    w = np.array([0.5, 0.3, 0.15, 0.05])  # three Gaussians + the outlier mode
    mu = np.array([0.0, 12.0, 40.0, 0.0])
    var = np.array([4.0, 50.0, 400.0, 1.0])
    nu0, lout = 25.0, -np.log(2000.0)
    xs, Ps, lik = [], [], []
    for k in range(3):
        S = H @ P @ H + var[k]
        K = P @ H / S
        xs.append(x + K * (nu0 - mu[k]))
        Ps.append(P - np.outer(K, K) * S)
        lik.append(w[k] * norm(mu[k], np.sqrt(S)).pdf(nu0))
    xs.append(x)
    Ps.append(P)
    lik.append(w[3] * np.exp(lout))
    p = np.array(lik) / np.sum(lik)
    mean = p @ np.array(xs)
    cov = sum(pk * (Pk + np.outer(xk - mean, xk - mean)) for pk, xk, Pk in zip(p, xs, Ps,
                                                                            strict=True))
    got = mixture_update(jnp.asarray(x), jnp.asarray(P), jnp.asarray(H), jnp.asarray(nu0),
                         jnp.log(jnp.asarray(w)), jnp.asarray(mu), jnp.asarray(var),
                         jnp.asarray(lout))
    np.testing.assert_allclose(got[0], mean, rtol=1e-12)
    np.testing.assert_allclose(got[1], cov, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.exp(got[2]), p, rtol=1e-12)
    np.testing.assert_allclose(got[3], np.log(np.sum(lik)), rtol=1e-12)


def _linear_h(x, spec):
    return spec @ x


def _linear_residual(y, x, spec):
    return y - spec @ x


def _exact_gaussian_sum(ys, x0, P0, F, Q, Hm, w, mu, var, stay):
    """Filtered means and variances of the exact mixture over every joint mode sequence."""
    Tn, L = ys.shape
    n = len(x0)
    Tr = stay * np.eye(len(w)) + (1 - stay) * w[None, :]
    joint = list(itertools.product(range(len(w)), repeat=L))  # one mode per link
    means, variances = np.zeros((Tn, n)), np.zeros((Tn, n))
    for t in range(Tn):
        lw, ms, vs = [], [], []
        for seq in itertools.product(range(len(joint)), repeat=t + 1):
            m_, P_ = x0.copy(), P0.copy()
            logp = 0.0
            for k, j in enumerate(seq):
                s = np.array(joint[j])
                if k > 0:
                    m_, P_ = F @ m_, F @ P_ @ F.T + Q
                    logp += np.sum(np.log(Tr[np.array(joint[seq[k - 1]]), s]))
                else:
                    logp += np.sum(np.log(w[s]))
                S = Hm @ P_ @ Hm.T + np.diag(var[s])
                resid = ys[k] - mu[s] - Hm @ m_
                logp += multivariate_normal(np.zeros(L), S).logpdf(resid)
                K = P_ @ Hm.T @ np.linalg.inv(S)
                m_, P_ = m_ + K @ resid, P_ - K @ Hm @ P_
            lw.append(logp)
            ms.append(m_)
            vs.append(np.diag(P_))
        lw = np.array(lw)
        p = np.exp(lw - np.logaddexp.reduce(lw))
        ms = np.array(ms)
        means[t] = p @ ms
        variances[t] = p @ np.array(vs) + p @ (ms - means[t]) ** 2
    return means, variances


def test_close_to_the_exact_gaussian_sum_over_all_joint_mode_sequences():
    """2 links x 2 components x 4 steps (256 joint sequences) on a linear model.

    Data drawn from the model itself (sticky modes, 12 tracks).  How far the per-link
    moment-merged filter may be from the exact mixture: measured 0.22 posterior sd on average
    (95th percentile 0.8, max 1.2 sd over 40 tracks), against 0.77 sd for a Gaussian filter with
    the mixture's moments.  Asserted: mean < 0.3 sd and at most 0.4x the Gaussian filter's.
    """
    rng = np.random.default_rng(0)
    Tn, L, n = 4, 2, 2
    F, Q = np.eye(n), np.diag([4.0, 4.0])
    Hm = np.array([[1.0, 0.0], [0.6, 0.8]])
    w, mu, var, stay = np.array([0.7, 0.3]), np.array([0.0, 15.0]), np.array([4.0, 60.0]), 0.8
    x0, P0 = np.zeros(n), np.diag([100.0, 100.0])
    Tr = stay * np.eye(2) + (1 - stay) * w[None, :]
    m1, v1 = w @ mu, w @ (var + mu**2) - (w @ mu) ** 2

    def filt(ys, ww, mm_, vv):
        K = len(ww)
        modes = LinkModes(
            link=jnp.broadcast_to(jnp.arange(L), (Tn, L)),
            log_weights=jnp.log(jnp.broadcast_to(jnp.r_[ww, 0.0], (Tn, L, K + 1))),
            means=jnp.broadcast_to(jnp.r_[mm_, 0.0], (Tn, L, K + 1)),
            variances=jnp.broadcast_to(jnp.r_[vv, 1.0], (Tn, L, K + 1)),
            log_outlier_density=jnp.zeros((Tn, L)))
        return np.asarray(nlos_ekf(
            jnp.asarray(x0), jnp.asarray(P0), LinearDynamics(jnp.asarray(F), jnp.asarray(Q)),
            _linear_h, _linear_residual, jnp.asarray(ys),
            jnp.broadcast_to(jnp.asarray(Hm), (Tn, L, n)), jnp.ones((Tn, L), bool), modes,
            num_links=L, stay=stay).filtered_means)

    ours, gauss = [], []
    for _ in range(12):
        x = rng.normal(size=n) * 10
        s = rng.choice(2, size=L, p=w)
        ys = []
        for t in range(Tn):
            if t:
                x = x + rng.normal(size=n) * 2
                s = np.array([rng.choice(2, p=Tr[si]) for si in s])
            ys.append(Hm @ x + mu[s] + np.sqrt(var[s]) * rng.normal(size=L))
        ys = np.array(ys)
        em, ev = _exact_gaussian_sum(ys, x0, P0, F, Q, Hm, w, mu, var, stay)
        ours.append(np.abs(filt(ys, w, mu, var) - em) / np.sqrt(ev))
        gauss.append(np.abs(filt(ys, np.ones(1), np.array([m1]), np.array([v1])) - em)
                     / np.sqrt(ev))
    ours, gauss = np.mean(ours), np.mean(gauss)
    assert ours < 0.3 and ours < 0.4 * gauss, (ours, gauss)


def test_rts_smoother_equals_the_dense_joint_posterior():
    rng = np.random.default_rng(11)
    n, Tn = 4, 15
    dyn = constant_velocity(1.0, 0.8)
    Hm = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    R = np.diag([9.0, 16.0])
    m1, P1 = np.array([0.0, 0.0, 1.0, -1.0]), np.diag([25.0, 25.0, 4.0, 4.0])
    ys = rng.normal(size=(Tn, 2)) * 3 + np.arange(Tn)[:, None]
    masks = rng.random((Tn, 2)) > 0.2
    modes = LinkModes(link=jnp.broadcast_to(jnp.arange(2), (Tn, 2)),
                      log_weights=jnp.log(jnp.broadcast_to(jnp.array([1.0, 0.0]), (Tn, 2, 2))),
                      means=jnp.zeros((Tn, 2, 2)),
                      variances=jnp.broadcast_to(jnp.stack([jnp.diag(R), jnp.ones(2)], -1),
                                                 (Tn, 2, 2)),
                      log_outlier_density=jnp.zeros((Tn, 2)))
    res = nlos_ekf(jnp.asarray(m1), jnp.asarray(P1), dyn, _linear_h, _linear_residual,
                   jnp.asarray(ys), jnp.broadcast_to(jnp.asarray(Hm), (Tn, 2, n)),
                   jnp.asarray(masks), modes, num_links=2)
    sm = rts_smoother(res.filtered_means, res.filtered_covs, res.predicted_means,
                      res.predicted_covs, dyn.F)
    want_m, want_P, _ = dense_filter(m1, P1, np.asarray(dyn.F), np.asarray(dyn.Q), Hm, R, ys,
                                     masks, smooth=True)
    np.testing.assert_allclose(sm.smoothed_means, want_m, atol=1e-8)
    np.testing.assert_allclose(sm.smoothed_covs, want_P, atol=1e-8)


def test_reseed_from_snapshot_fixes_instead_of_locking_on(rng):
    path, y, specs, masks = _toa_problem(rng)
    modes = _modes([1.0], [0.0], [25.0])
    far = jnp.array([2000.0, -1500.0, 0.0, 0.0])  # a start 2.5 km off, tight covariance
    tight = jnp.diag(jnp.array([1.0, 1.0, 0.01, 0.01]))
    fixes = jnp.asarray(path + rng.normal(size=path.shape) * 3)
    kw = dict(fixes=fixes, fix_covs=jnp.broadcast_to(9.0 * jnp.eye(2), (T, 2, 2)),
              fix_valid=jnp.ones(T, bool))
    run = lambda after: nlos_ekf(far, tight, DYN, mm.predict, mm.residual, y, specs, masks,  # noqa: E731
                                 modes, num_links=M, reseed_after=after, **kw)
    locked, reseeded = run(0), run(3)
    status = np.asarray(reseeded.status)
    assert np.flatnonzero(status == STATUS_RESEEDED)[0] == 2  # the third disagreeing epoch
    e_re = np.linalg.norm(np.asarray(reseeded.filtered_means)[5:, :2] - path[5:], axis=1)
    e_lock = np.linalg.norm(np.asarray(locked.filtered_means)[5:, :2] - path[5:], axis=1)
    assert e_re.max() < 30.0 and np.median(e_lock) > 10 * np.median(e_re)
    # the smoother does not smooth across the re-seed
    sm = rts_smoother(reseeded.filtered_means, reseeded.filtered_covs, reseeded.predicted_means,
                      reseeded.predicted_covs, DYN.F, breaks=status == STATUS_RESEEDED)
    np.testing.assert_allclose(sm.smoothed_means[1], reseeded.filtered_means[1])


def test_vmap_over_devices_equals_a_loop(rng):
    runs = [_toa_problem(rng) for _ in range(3)]
    modes = _modes([0.8, 0.2], [0.0, 25.0], [25.0, 300.0], w_out=0.01)
    ys = jnp.stack([r[1] for r in runs])
    batched = jax.vmap(lambda yy: _run(yy, runs[0][2], runs[0][3], modes).filtered_means)(ys)
    for i in range(3):
        one = _run(ys[i], runs[0][2], runs[0][3], modes).filtered_means
        np.testing.assert_allclose(batched[i], one, atol=1e-9)


@pytest.mark.parametrize("stay", [0.0, 0.9])
def test_mode_probabilities_are_distributions_and_pick_up_nlos(rng, stay):
    path, y, specs, masks = _toa_problem(rng, sigma=3.0)
    y = y.at[10:20, 2].add(60.0)  # link 2 NLOS for ten epochs
    modes = _modes([0.8, 0.2], [0.0, 60.0], [9.0, 100.0], w_out=0.01)
    res = _run(y, specs, masks, modes, stay=stay)
    p = np.asarray(res.mode_probs)
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-12)
    assert p[13:20, 2, 1].min() > 0.9 and p[22:, 2, 0].min() > 0.5  # (row 2 masked at 12)
    e = np.linalg.norm(np.asarray(res.filtered_means)[10:20, :2] - path[10:20], axis=1)
    assert e.max() < 15.0
