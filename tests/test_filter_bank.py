"""Two-BS fusion and the jump-Markov filter bank against closed forms and brute force."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.inference import filter_bank as fb
from toapos.inference.kalman import kalman_filter
from toapos.models.dynamics import constant_velocity, position_selector

sys.path.insert(0, str(Path(__file__).parent))
from reference.brute_force_bank import enumerate_bank  # noqa: E402

BS5 = jnp.array([0.0, 0.0])
BS1 = jnp.array([1500.0, 0.0])
BS2 = jnp.array([750.0, 1299.0])


def test_closed_form_on_circle_and_hyperbola(rng):
    for _ in range(20):
        l1, l2 = rng.uniform(-2000, 2000, size=(2, 2))
        theta = rng.uniform(-2000, 2000, size=2)
        frame = fb.local_frame(l1, l2)
        D = float(frame.baseline)
        r1 = np.linalg.norm(theta - l1)
        r2 = np.linalg.norm(theta - l2)
        gx, gy, status = fb.intersect_local(r1, r2 - r1, D, eps=1e-9)
        assert int(status) == 0
        a2, b2 = (r2 - r1) ** 2 / 4, (D**2 - (r2 - r1) ** 2) / 4
        for y in (gy, -gy):
            np.testing.assert_allclose((gx + D / 2) ** 2 + y**2, r1**2, rtol=1e-9)
            np.testing.assert_allclose(gx**2 / a2 - y**2 / b2, 1.0, rtol=1e-7)
        # one of the two global solutions is the truth, and the frame round-trips
        z = jnp.array([2 * r1, r2 - r1])
        sols = [np.asarray(fb.solve_position(z, d, frame, eps=1e-9)) for d in (1.0, -1.0)]
        assert min(np.linalg.norm(s - theta) for s in sols) < 1e-6
        np.testing.assert_allclose(fb.to_global(frame, fb.to_local(frame, theta)), theta, atol=1e-9)
        np.testing.assert_allclose(fb.to_local(frame, l1), [-D / 2, 0], atol=1e-9)
        np.testing.assert_allclose(fb.to_local(frame, l2), [D / 2, 0], atol=1e-9)


def test_mode_convention_matches_thesis_example():
    # SPEC 6.2: (690, 390) with BS5 -> BS1 is delta = +1; (680, 400) with BS5 -> BS2 is delta = -1
    for theta, nb, delta in (((690.0, 390.0), BS1, 1.0), ((680.0, 400.0), BS2, -1.0)):
        theta = jnp.array(theta)
        z = fb.tof_tdoa_mean(theta, BS5, nb)
        sol = fb.solve_position(z, delta, fb.local_frame(BS5, nb))
        np.testing.assert_allclose(sol, theta, atol=1e-6)
    # role swap: the same physical point has the opposite delta
    theta = jnp.array([690.0, 390.0])
    z = fb.tof_tdoa_mean(theta, BS1, BS5)
    np.testing.assert_allclose(
        fb.solve_position(z, -1.0, fb.local_frame(BS1, BS5)), theta, atol=1e-6
    )


def test_degenerate_and_empty_cases_are_finite():
    frame = fb.local_frame(BS5, BS1)
    # on the baseline: B = 0, both modes coincide
    z = fb.tof_tdoa_mean(jnp.array([600.0, 0.0]), BS5, BS1)
    gx, gy, status = fb.intersect_local(z[0] / 2, z[1], frame.baseline)
    assert int(status) == 1 and float(gy) == 0.0
    # empty (r1 + r2 < D from noise): still on the baseline, finite moments
    z_bad = z - jnp.array([40.0, 0.0])
    _, gy, status = fb.intersect_local(z_bad[0] / 2, z_bad[1], frame.baseline)
    assert int(status) == 1 and float(gy) == 0.0
    # TDOA beyond the baseline: clipped
    _, _, status = fb.intersect_local(300.0, 1600.0, frame.baseline)
    assert int(status) & 2
    R = fb.tof_tdoa_covariance(8.0, 8.0)
    for method in ("ut", "gauss"):
        means, covs, st = fb.pseudo_measurements(z_bad, R, BS5, BS1, method=method)
        assert np.all(np.isfinite(means)) and np.all(np.isfinite(covs))
        assert np.all(np.linalg.eigvalsh(np.asarray(covs)) > 0)
        np.testing.assert_allclose(means[0], means[1], atol=1e-6 if method == "gauss" else 1e3)


def test_gauss_jacobian_matches_analytic():
    theta = jnp.array([690.0, 390.0])
    frame = fb.local_frame(BS5, BS1)
    z = fb.tof_tdoa_mean(theta, BS5, BS1)
    J_auto = jax.jacfwd(lambda zz: fb.solve_position(zz, 1.0, frame))(z)
    J_an = fb.analytic_jacobian(z[0] / 2, z[1], 1.0, frame) * jnp.array([0.5, 1.0])
    np.testing.assert_allclose(J_auto, J_an, rtol=1e-8)
    R = fb.tof_tdoa_covariance(8.0, 8.0)
    _, cov = fb.gauss_moments(z, R, 1.0, frame)
    np.testing.assert_allclose(cov, J_an @ R @ J_an.T, rtol=1e-8)


def test_ut_moments_match_monte_carlo(rng):
    theta = jnp.array([690.0, 390.0])
    frame = fb.local_frame(BS5, BS1)
    z = fb.tof_tdoa_mean(theta, BS5, BS1)
    R = np.asarray(fb.tof_tdoa_covariance(8.0, 8.0))
    mean, cov = fb.ut_moments(z, jnp.asarray(R), 1.0, frame)
    n = 200_000
    e = rng.multivariate_normal(np.zeros(2), R, size=n)
    pts = np.asarray(jax.vmap(lambda zz: fb.solve_position(zz, 1.0, frame))(jnp.asarray(z - e)))
    mc_mean, mc_cov = pts.mean(0), np.cov(pts.T)
    se = np.sqrt(np.diag(mc_cov) / n)
    assert np.all(np.abs(np.asarray(mean) - mc_mean) < 5 * se + 0.05)  # 2nd-order bias allowance
    np.testing.assert_allclose(np.asarray(cov), mc_cov, rtol=0.05)


@pytest.fixture(scope="module")
def tiny_bank():
    rng = np.random.default_rng(11)
    T = 4
    dyn = constant_velocity(1.0, 1.0)
    H = position_selector(4)
    truth = np.cumsum(rng.normal(size=(T, 2)) * 3.0, axis=0)
    pm = np.stack([truth + rng.normal(size=(T, 2)) * 2, -truth + rng.normal(size=(T, 2)) * 2], 1)
    pm[:, 1] *= 0.3  # the two modes differ but not by too much
    A = rng.normal(size=(T, 2, 2, 2))
    pc = A @ np.swapaxes(A, -1, -2) + 4.0 * np.eye(2)
    stay = 0.8
    sticky = np.log(np.array([[stay, 1 - stay], [1 - stay, stay]]))
    log_pi = np.broadcast_to(sticky, (T, 2, 2)).copy()
    log_pi[2] = np.log(0.5)
    flips = np.array([False, False, False, True])
    log_init = np.log(np.array([0.3, 0.7]))
    x0 = np.array([1.0, 0.0, 0.0, 0.0])
    P0 = np.diag([25.0, 25.0, 1.0, 1.0])
    return dict(
        T=T, dyn=dyn, H=H, pm=pm, pc=pc, log_pi=log_pi, flips=flips, log_init=log_init, x0=x0, P0=P0
    )


def test_bank_without_pruning_equals_brute_force(tiny_bank):
    b = tiny_bank
    T = b["T"]
    res = fb.filter_bank(
        jnp.asarray(b["x0"]),
        jnp.asarray(b["P0"]),
        b["dyn"],
        b["H"],
        jnp.asarray(b["pm"]),
        jnp.asarray(b["pc"]),
        jnp.asarray(b["log_pi"]),
        jnp.asarray(b["flips"]),
        log_initial_modes=jnp.asarray(b["log_init"]),
        num_branches=2**T,
    )
    # the oracle applies the role swap by relabelling the previous mode
    log_pi_oracle = b["log_pi"].copy()
    log_pi_oracle[3] = b["log_pi"][3][::-1]
    ref = enumerate_bank(
        b["x0"],
        b["P0"],
        np.asarray(b["dyn"].F),
        np.asarray(b["dyn"].Q),
        np.asarray(b["H"]),
        b["pm"],
        b["pc"],
        log_pi_oracle,
        b["log_init"],
    )
    np.testing.assert_allclose(res.mmse_mean[:, :], ref["mmse"], atol=1e-8)
    for t in range(T):
        w_ref = ref["prefix_log_weights"][t]
        # reconstruct each kept branch's prefix through the parents
        got = {}
        for i in range(2**T):
            lw = float(res.log_weights[t, i])
            if not np.isfinite(lw):
                continue
            seq, j = [], i
            for s in range(t, -1, -1):
                seq.append(0 if int(res.modes[s, j]) == 1 else 1)
                j = int(res.parents[s, j])
            got[tuple(seq[::-1])] = lw
        assert set(got) == set(w_ref)
        for k, v in w_ref.items():
            np.testing.assert_allclose(got[k], v, atol=1e-8)
        # weights on the simplex
        np.testing.assert_allclose(np.exp(np.asarray(res.log_weights[t])).sum(), 1.0, atol=1e-12)
    # delayed selection: handover at t = 2 -> steps 0, 1 follow the best prefix at t = 2
    handovers = jnp.array([False, False, True, False])
    sel = fb.select_states(res, handovers)
    w2 = ref["prefix_log_weights"][2]
    best2 = max(w2, key=w2.get)
    row = next(i for i, s in enumerate(ref["sequences"]) if tuple(s[:3]) == best2)
    np.testing.assert_allclose(sel.mean[:2], ref["means"][row, :2], atol=1e-8)
    w3 = ref["prefix_log_weights"][3]
    best3 = max(w3, key=w3.get)
    row3 = next(i for i, s in enumerate(ref["sequences"]) if tuple(s) == best3)
    np.testing.assert_allclose(sel.mean[2:], ref["means"][row3, 2:], atol=1e-8)
    # the exact log-likelihood equals the oracle's marginal
    ll_ref = np.logaddexp.reduce(ref["log_joint"][:, -1])
    np.testing.assert_allclose(res.log_likelihood, ll_ref, atol=1e-8)


def test_pruned_bank_simplex_and_one_mode_reduces_to_kf(tiny_bank):
    b = tiny_bank
    pm = np.repeat(b["pm"][:, :1], 2, axis=1)
    pc = np.repeat(b["pc"][:, :1], 2, axis=1)
    res = fb.filter_bank(
        jnp.asarray(b["x0"]),
        jnp.asarray(b["P0"]),
        b["dyn"],
        b["H"],
        jnp.asarray(pm),
        jnp.asarray(pc),
        num_branches=2,
    )
    np.testing.assert_allclose(np.exp(res.log_weights).sum(-1), 1.0, atol=1e-12)
    # both modes identical: the mixture equals one KF with measurement covariance per step
    kf = kalman_filter(
        jnp.asarray(b["x0"]),
        jnp.asarray(b["P0"]),
        b["dyn"],
        b["H"],
        jnp.asarray(pc[:, 0]),
        jnp.asarray(pm[:, 0]),
    )
    np.testing.assert_allclose(res.mmse_mean, kf.filtered_means, atol=1e-8)
    np.testing.assert_allclose(res.mmse_cov, kf.filtered_covs, atol=1e-8)


def test_invalid_step_is_prediction_only(tiny_bank):
    b = tiny_bank
    valid = jnp.array([True, False, True, True])
    res = fb.filter_bank(
        jnp.asarray(b["x0"]),
        jnp.asarray(b["P0"]),
        b["dyn"],
        b["H"],
        jnp.asarray(b["pm"]),
        jnp.asarray(b["pc"]),
        valid=valid,
        num_branches=2,
    )
    F = np.asarray(b["dyn"].F)
    np.testing.assert_allclose(
        res.means[1], np.asarray(res.means[0])[np.asarray(res.parents[1])] @ F.T, atol=1e-9
    )
    np.testing.assert_array_equal(
        res.modes[1], np.asarray(res.modes[0])[np.asarray(res.parents[1])]
    )


def test_bank_no_retrace(tiny_bank):
    b = tiny_bank
    args = (jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"])
    fb.filter_bank(*args, jnp.asarray(b["pm"]), jnp.asarray(b["pc"]), num_branches=2)
    n = fb.filter_bank._cache_size()
    fb.filter_bank(*args, jnp.asarray(b["pm"]) + 1.0, jnp.asarray(b["pc"]), num_branches=2)
    assert fb.filter_bank._cache_size() == n


def test_crlb_against_formula_and_collinear():
    R = fb.tof_tdoa_covariance(8.0, 8.0)
    theta = jnp.array([690.0, 390.0])
    u1 = theta / jnp.linalg.norm(theta)
    u2 = (theta - BS1) / jnp.linalg.norm(theta - BS1)
    dmu = jnp.stack([2 * u1, u2 - u1])
    J = dmu.T @ np.linalg.solve(R, dmu)
    bound, J_inv = fb.crlb_tof_tdoa(theta, BS5, BS1, R)
    np.testing.assert_allclose(J_inv, np.linalg.inv(J), rtol=1e-9)
    np.testing.assert_allclose(bound, np.sqrt(np.trace(np.linalg.inv(J))), rtol=1e-9)
    assert float(bound) < 80.0
    b_col, _ = fb.crlb_tof_tdoa(jnp.array([600.0, 0.0]), BS5, BS1, R)
    assert np.isinf(float(b_col))


def test_performance_measure_true_branch_is_linearised_kf():
    T = 6
    dyn = constant_velocity(1.0, 1.0)
    truth = jnp.stack([690.0 + 5.0 * jnp.arange(T), 390.0 + 3.0 * jnp.arange(T)], axis=1)
    serving = jnp.broadcast_to(BS5, (T, 2))
    nb = jnp.broadcast_to(BS1, (T, 2))
    R = fb.tof_tdoa_covariance(8.0, 8.0)
    x0 = jnp.array([680.0, 380.0, 0.0, 0.0])
    P0 = jnp.diag(jnp.array([100.0, 100.0, 1.0, 1.0]))
    changed = jnp.zeros(T, bool).at[3].set(True)
    pm = fb.performance_measure(x0, P0, dyn, truth, serving, nb, R, changed, 30.0)
    np.testing.assert_array_equal(pm.alpha, [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    # oracle: a plain KF on the linearised model (5.23) about the truth
    Hs = jax.vmap(lambda th: jax.jacfwd(fb.tof_tdoa_mean)(th, BS5, BS1))(truth)
    Hs = jnp.concatenate([Hs, jnp.zeros((T, 2, 2))], axis=2)
    z0 = jax.vmap(lambda th: fb.tof_tdoa_mean(th, BS5, BS1))(truth)
    c = z0 - jnp.einsum("tij,tj->ti", Hs[:, :, :2], truth)
    kf = kalman_filter(x0, P0, dyn, Hs, R, z0 - c)
    np.testing.assert_allclose(pm.true_mean, kf.filtered_means, atol=1e-8)
    np.testing.assert_allclose(pm.cov[3:], kf.filtered_covs[3:], atol=1e-8)
    assert np.all(
        np.asarray(pm.rmse_bound[:3])
        >= np.sqrt(np.trace(kf.filtered_covs[:3, :2, :2], axis1=1, axis2=2)) - 1e-9
    )


def test_identical_parents_are_merged_before_pruning():
    # step 0: both modes give the same pseudo-measurement -> two identical branches
    dyn = constant_velocity(1.0, 1.0)
    H = position_selector(4)
    pm = jnp.array([[[0.0, 0.0], [0.0, 0.0]], [[5.0, 20.0], [5.0, -20.0]], [[9, 40.0], [9, -40.0]]])
    pc = jnp.broadcast_to(4.0 * jnp.eye(2), (3, 2, 2, 2))
    x0, P0 = jnp.zeros(4), jnp.diag(jnp.array([100.0, 100.0, 1.0, 1.0]))
    res = fb.filter_bank(x0, P0, dyn, H, pm, pc, num_branches=2)
    assert set(np.asarray(res.modes[1]).tolist()) == {1, -1}  # distinct hypotheses kept
    np.testing.assert_allclose(np.exp(res.log_weights[1]), [0.5, 0.5], atol=1e-12)
    no_merge = fb.filter_bank(x0, P0, dyn, H, pm, pc, num_branches=2, merge_tol=-1.0)
    assert set(np.asarray(no_merge.modes[1]).tolist()) == {1}  # the tie drops the mirror
    # without pruning, merging leaves the mixture unchanged
    a = fb.filter_bank(x0, P0, dyn, H, pm, pc, num_branches=8)
    b = fb.filter_bank(x0, P0, dyn, H, pm, pc, num_branches=8, merge_tol=-1.0)
    np.testing.assert_allclose(a.mmse_mean, b.mmse_mean, atol=1e-9)
    np.testing.assert_allclose(a.mmse_cov, b.mmse_cov, atol=1e-9)
