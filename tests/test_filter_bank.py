"""Two-BS fusion and the jump-Markov filter bank against closed forms and brute force."""

import sys
from functools import partial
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
from reference.dense_kalman import dense_filter  # noqa: E402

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
    # Sec. 5.2.1: (690, 390) with BS5 -> BS1 is delta = +1; (680, 400) with BS5 -> BS2 is delta = -1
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
    # each function compiled once (eager, every primitive of them would compile on its own)
    frame = jax.jit(fb.local_frame)(BS5, BS1)
    intersect = jax.jit(fb.intersect_local)
    # on the baseline: B = 0, both modes coincide
    z = np.asarray(jax.jit(fb.tof_tdoa_mean)(jnp.array([600.0, 0.0]), BS5, BS1))
    gx, gy, status = intersect(z[0] / 2, z[1], frame.baseline)
    assert int(status) == 1 and float(gy) == 0.0
    # empty (r1 + r2 < D from noise): still on the baseline, finite moments
    z_bad = z - np.array([40.0, 0.0])
    _, gy, status = intersect(z_bad[0] / 2, z_bad[1], frame.baseline)
    assert int(status) == 1 and float(gy) == 0.0
    # TDOA beyond the baseline: clipped
    _, _, status = intersect(300.0, 1600.0, frame.baseline)
    assert int(status) & 2
    R = jax.jit(fb.tof_tdoa_covariance)(8.0, 8.0)
    for method in ("ut", "gauss"):
        means, covs, st = jax.jit(partial(fb.pseudo_measurements, method=method))(
            z_bad, R, BS5, BS1)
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
    mean, cov = jax.jit(fb.ut_moments)(z, jnp.asarray(R), 1.0, frame)
    n = 200_000
    e = rng.multivariate_normal(np.zeros(2), R, size=n)
    pts = np.asarray(jax.jit(jax.vmap(lambda zz: fb.solve_position(zz, 1.0, frame)))(
        jnp.asarray(z - e)))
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
    truth = jnp.asarray(np.stack([690.0 + 5.0 * np.arange(T), 390.0 + 3.0 * np.arange(T)], 1))
    serving = jnp.asarray(np.broadcast_to(BS5, (T, 2)))
    nb = jnp.asarray(np.broadcast_to(BS1, (T, 2)))
    R = jax.jit(fb.tof_tdoa_covariance)(8.0, 8.0)
    x0 = jnp.array([680.0, 380.0, 0.0, 0.0])
    P0 = jnp.asarray(np.diag([100.0, 100.0, 1.0, 1.0]))
    changed = jnp.asarray(np.arange(T) == 3)
    pm = fb.performance_measure(x0, P0, dyn, truth, serving, nb, R, changed, 30.0)
    np.testing.assert_array_equal(pm.alpha, [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    # oracle: a plain KF on the linearised model (5.23) about the truth
    @jax.jit
    def linearised(truth):  # one program, not a compile per primitive
        Hs = jax.vmap(lambda th: jax.jacfwd(fb.tof_tdoa_mean)(th, BS5, BS1))(truth)
        Hs = jnp.concatenate([Hs, jnp.zeros((T, 2, 2))], axis=2)
        z0 = jax.vmap(lambda th: fb.tof_tdoa_mean(th, BS5, BS1))(truth)
        return Hs, z0, z0 - jnp.einsum("tij,tj->ti", Hs[:, :, :2], truth)

    Hs, z0, c = linearised(truth)
    kf = kalman_filter(x0, P0, dyn, Hs, R, z0 - c)
    np.testing.assert_allclose(pm.true_mean, kf.filtered_means, atol=1e-8)
    kf_covs = np.asarray(kf.filtered_covs)
    np.testing.assert_allclose(np.asarray(pm.cov)[3:], kf_covs[3:], atol=1e-8)
    assert np.all(
        np.asarray(pm.rmse_bound)[:3]
        >= np.sqrt(np.trace(kf_covs[:3, :2, :2], axis1=1, axis2=2)) - 1e-9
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


# --- the NLOS-aware generalisation: component modes, several initial branches, re-seeding ---


@pytest.fixture(scope="module")
def component_bank():
    """T = 3 steps, C = 2 component combinations -> S = 4 modes (4^3 = 64 sequences)."""
    rng = np.random.default_rng(21)
    T, C = 3, 2
    dyn = constant_velocity(1.0, 1.0)
    truth = np.cumsum(rng.normal(size=(T, 2)) * 3.0, axis=0)
    pm = np.stack([truth + rng.normal(size=(T, 2)) * 2, truth + 6 + rng.normal(size=(T, 2)),
                   -truth * 0.3 + rng.normal(size=(T, 2)), -truth * 0.3 + 5], axis=1)
    A = rng.normal(size=(T, 4, 2, 2))
    pc = A @ np.swapaxes(A, -1, -2) + 3.0 * np.eye(2)
    lp = np.log(rng.dirichlet(np.ones(4), size=(T, 4)))
    log_jac = rng.normal(size=(T, 4))
    return dict(T=T, C=C, dyn=dyn, H=position_selector(4), pm=pm, pc=pc, log_pi=lp,
                log_jac=log_jac, x0=np.array([1.0, 0.0, 0.0, 0.0]),
                P0=np.diag([25.0, 25.0, 1.0, 1.0]), log_init=np.log(np.full(4, 0.25)))


def test_component_bank_without_pruning_equals_brute_force(component_bank):
    b = component_bank
    res = fb.filter_bank(jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"],
                         jnp.asarray(b["pm"]), jnp.asarray(b["pc"]), jnp.asarray(b["log_pi"]),
                         log_initial_modes=jnp.asarray(b["log_init"]), num_branches=4**b["T"],
                         num_components=b["C"], pseudo_log_jacobians=jnp.asarray(b["log_jac"]))
    ref = enumerate_bank(b["x0"], b["P0"], np.asarray(b["dyn"].F), np.asarray(b["dyn"].Q),
                         np.asarray(b["H"]), b["pm"], b["pc"], b["log_pi"], b["log_init"],
                         log_jac=b["log_jac"])
    np.testing.assert_allclose(res.mmse_mean, ref["mmse"], atol=1e-8)
    np.testing.assert_allclose(res.log_likelihood,
                               np.logaddexp.reduce(ref["log_joint"][:, -1]), atol=1e-8)
    # delta of each kept branch follows its mode index (modes 0, 1 -> +1; 2, 3 -> -1)
    live = np.isfinite(np.asarray(res.log_weights))
    np.testing.assert_array_equal(np.asarray(res.modes)[live],
                                  1 - 2 * (np.asarray(res.mode_index)[live] // b["C"]))


def test_two_mode_jacobians_cancel(tiny_bank):
    """Equal log-Jacobians for both modes (mirror images) change nothing."""
    b = tiny_bank
    args = (jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"], jnp.asarray(b["pm"]),
            jnp.asarray(b["pc"]), jnp.asarray(b["log_pi"]), jnp.asarray(b["flips"]))
    a = fb.filter_bank(*args, num_branches=2)
    lj = jnp.repeat(jnp.asarray(np.random.default_rng(0).normal(size=(b["T"], 1))), 2, axis=1)
    c = fb.filter_bank(*args, num_branches=2, pseudo_log_jacobians=lj)
    np.testing.assert_allclose(a.mmse_mean, c.mmse_mean, atol=1e-10)
    np.testing.assert_allclose(a.log_weights, c.log_weights, atol=1e-10)


def test_start_from_both_solutions_equals_brute_force_from_that_mixture(tiny_bank):
    """Several initial branches = the step-0 posterior; the rest is the exact enumeration."""
    b = tiny_bank
    T = b["T"]
    x0 = np.stack([np.r_[b["pm"][0, 0], 0, 0], np.r_[b["pm"][0, 1], 0, 0]])
    P0 = np.stack([np.diag([9.0, 9.0, 1.0, 1.0]), np.diag([16.0, 4.0, 1.0, 1.0])])
    lw0 = np.log([0.4, 0.6])
    res = fb.filter_bank(jnp.asarray(x0), jnp.asarray(P0), b["dyn"], b["H"],
                         jnp.asarray(b["pm"]), jnp.asarray(b["pc"]), jnp.asarray(b["log_pi"]),
                         num_branches=2**T, initial_log_weights=jnp.asarray(lw0),
                         initial_modes=jnp.array([0, 1]))
    np.testing.assert_allclose(res.means[0, :2], x0, atol=1e-12)
    F, Q, H = (np.asarray(a) for a in (b["dyn"].F, b["dyn"].Q, b["H"]))
    # brute force: each initial branch, then every sequence of the remaining steps
    terms = []
    for i in range(2):
        ref = enumerate_bank(F @ x0[i], F @ P0[i] @ F.T + Q, F, Q, H, b["pm"][1:], b["pc"][1:],
                             np.concatenate([b["log_pi"][1:2] * 0, b["log_pi"][2:]]),
                             b["log_pi"][1][i])
        terms.append((lw0[i], ref))
    for t in range(1, T):
        lws, ms = [], []
        for lw_i, ref in terms:
            seqs = ref["sequences"][:, :t]
            _, first = np.unique(seqs, axis=0, return_index=True)
            lws.append(lw_i + ref["log_joint"][first, t - 1])
            ms.append(ref["means"][first, t - 1])
        lws, ms = np.concatenate(lws), np.concatenate(ms)
        w = np.exp(lws - np.logaddexp.reduce(lws))
        np.testing.assert_allclose(res.mmse_mean[t], w @ ms, atol=1e-8)


def test_keep_both_never_loses_a_solution(tiny_bank):
    """Solutions that almost coincide (device near the baseline), then separate: plain pruning
    keeps two children of the same delta and loses the other one; per-delta pruning keeps it."""
    b = tiny_bank
    pm = b["pm"].copy()
    pm[1, 1] = pm[1, 0] + 0.5  # step 1: the two solutions (nearly) coincide
    pm[2:, 1] = pm[2:, 0] + 300.0  # then they separate; the data favour delta = +1
    pc = b["pc"].copy()
    pc[1, 1] = pc[1, 0]
    args = (jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"], jnp.asarray(pm),
            jnp.asarray(pc))
    plain = fb.filter_bank(*args, num_branches=2)
    both = fb.filter_bank(*args, num_branches=2, keep_both=True)
    assert set(np.asarray(plain.modes[2]).tolist()) == {1}
    for t in range(b["T"]):
        assert set(np.asarray(both.modes[t]).tolist()) == {1, -1}
        np.testing.assert_allclose(np.exp(np.asarray(both.log_weights[t])).sum(), 1.0, atol=1e-12)
    alt, w_alt = fb.alternative(both)
    assert float(w_alt[2]) < 1e-3
    mirror = np.asarray(both.modes[2]) == -1
    np.testing.assert_allclose(np.asarray(alt)[2], np.asarray(both.means[2])[mirror][0],
                               atol=1e-9)
    alt_p, w_plain = fb.alternative(plain)
    assert float(w_plain[2]) == 0.0 and np.isnan(np.asarray(alt_p)[2]).all()


def test_reseed_when_every_branch_disagrees():
    T = 12
    dyn = constant_velocity(1.0, 0.5)
    H = position_selector(4)
    truth = np.stack([np.arange(T) * 5.0, np.full(T, 100.0)], 1)
    pm = np.stack([truth, truth * np.array([1, -1])], 1)
    pm[6:] += np.array([400.0, 0.0])  # a jump the CV model cannot follow
    pc = np.broadcast_to(np.eye(2) * 4.0, (T, 2, 2, 2))
    kw = dict(num_branches=2, keep_both=True, initial_log_weights=jnp.log(jnp.array([0.5, 0.5])),
              initial_modes=jnp.array([0, 1]))
    x0 = jnp.asarray(np.stack([np.r_[pm[0, 0], 5, 0], np.r_[pm[0, 1], 5, 0]]))
    P0 = jnp.broadcast_to(jnp.diag(jnp.array([4.0, 4.0, 1.0, 1.0])), (2, 4, 4))
    args = (x0, P0, dyn, H, jnp.asarray(pm), jnp.asarray(pc))
    stuck = fb.filter_bank(*args, **kw)
    re = fb.filter_bank(*args, reseed_means=jnp.asarray(pm), reseed_covs=jnp.asarray(pc),
                        reseed_after=2, **kw)
    assert np.flatnonzero(np.asarray(re.reseeded)).tolist() == [7]
    def err(r):  # the delta = +1 branch against the delta = +1 solution
        plus = np.argmax(np.asarray(r.modes) == 1, axis=1)
        est = np.asarray(r.means)[np.arange(T), plus, :2]
        return np.linalg.norm(est[8:] - pm[8:, 0], axis=1)

    np.testing.assert_array_less(err(re), 10.0)
    assert err(stuck)[0] > 5 * err(re)[0]
    # the lineage smoother does not smooth across the re-seed
    branch, sm = fb.smooth_lineage(re, dyn)
    np.testing.assert_allclose(sm.smoothed_means[6], re.means[6, branch[6]], atol=1e-9)


def test_lineage_smoother_is_the_rts_of_the_surviving_sequence(tiny_bank):
    """Given the lineage's mode sequence the model is linear: dense joint posterior == RTS."""
    b = tiny_bank
    res = fb.filter_bank(jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"],
                         jnp.asarray(b["pm"]), jnp.asarray(b["pc"]), num_branches=2)
    branch, sm = fb.smooth_lineage(res, b["dyn"])
    delta = np.asarray(res.modes)[np.arange(b["T"]), np.asarray(branch)]
    s = (1 - delta) // 2
    T = b["T"]
    ys = b["pm"][np.arange(T), s]
    Rs = b["pc"][np.arange(T), s]
    means, covs, _ = dense_filter(b["x0"], b["P0"], np.asarray(b["dyn"].F),
                                  np.asarray(b["dyn"].Q), np.asarray(b["H"]), Rs, ys,
                                  smooth=True)
    np.testing.assert_allclose(sm.smoothed_means, means, atol=1e-8)
    np.testing.assert_allclose(sm.smoothed_covs, covs, atol=1e-8)


def _merged(b, T, M, **kw):
    return fb.filter_bank(jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"],
                          jnp.asarray(b["pm"][:T]), jnp.asarray(b["pc"][:T]),
                          jnp.asarray(b["log_pi"][:T]),
                          log_initial_modes=jnp.asarray(b["log_init"]), num_branches=M,
                          num_components=b["C"], pseudo_log_jacobians=jnp.asarray(
                              b["log_jac"][:T]), merge_components=True, **kw)


def test_merged_components_first_step_is_the_exact_mixture(component_bank):
    """One step: each solution's child is the moment merge of the C component-conditional KF
    updates weighted by prior x likelihood x Jacobian, so the bank's MMSE moments and evidence are
    those of the exact 2C-term Gaussian sum (enumerated here with NumPy)."""
    b = component_bank
    res = _merged(b, 1, 2)
    H, x0, P0 = np.asarray(b["H"]), b["x0"], b["P0"]
    logw, means, covs = [], [], []
    for s in range(4):
        S = H @ P0 @ H.T + b["pc"][0, s]
        r = b["pm"][0, s] - H @ x0
        K = P0 @ H.T @ np.linalg.inv(S)
        means.append(x0 + K @ r)
        covs.append(P0 - K @ H @ P0)
        logw.append(b["log_init"][s] + b["log_jac"][0, s] - 0.5 * r @ np.linalg.solve(S, r)
                    - 0.5 * np.log(np.linalg.det(2 * np.pi * S)))
    logw = np.array(logw)
    w = np.exp(logw - np.logaddexp.reduce(logw))
    mean = w @ np.array(means)
    d = np.array(means) - mean
    cov = np.einsum("s,sij->ij", w, np.array(covs)) + np.einsum("s,si,sj->ij", w, d, d)
    np.testing.assert_allclose(res.mmse_mean[0], mean, atol=1e-9)
    np.testing.assert_allclose(res.mmse_cov[0], cov, atol=1e-8)
    np.testing.assert_allclose(res.log_likelihood, np.logaddexp.reduce(logw), atol=1e-9)
    # one branch per solution, weights = the solutions' total posterior weights
    np.testing.assert_allclose(np.sort(np.exp(res.log_weights[0])),
                               np.sort([w[:2].sum(), w[2:].sum()]), atol=1e-12)


def test_merged_components_with_one_combination_is_the_plain_bank(tiny_bank):
    b = tiny_bank
    args = (jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"], jnp.asarray(b["pm"]),
            jnp.asarray(b["pc"]), jnp.asarray(b["log_pi"]), jnp.asarray(b["flips"]))
    kw = dict(log_initial_modes=jnp.asarray(b["log_init"]), num_branches=2)
    plain = fb.filter_bank(*args, **kw)
    merged = fb.filter_bank(*args, merge_components=True, **kw)
    for a, m in zip(plain, merged, strict=True):
        np.testing.assert_allclose(np.asarray(m), np.asarray(a), atol=1e-10)


def test_merged_components_close_to_the_exact_gaussian_sum(component_bank):
    """T = 3 against the exact sum over all 4^3 (solution, combination) sequences.  Merging the
    combinations per branch (GPB1) is exact at the first step and an approximation after it (this
    fixture's random transitions give the combinations a strong memory, the hard case): with
    M = 2 branches the MMSE mean stays within 0.45 posterior sd of the exact one (measured 0.42),
    closer than the pruned bank with the same M (0.50; it is not exact at the first step)."""
    b = component_bank
    ref = enumerate_bank(b["x0"], b["P0"], np.asarray(b["dyn"].F), np.asarray(b["dyn"].Q),
                         np.asarray(b["H"]), b["pm"], b["pc"], b["log_pi"], b["log_init"],
                         log_jac=b["log_jac"])

    def err(res):
        sd = np.sqrt(np.diagonal(np.asarray(res.mmse_cov), axis1=1, axis2=2))
        return (np.abs(np.asarray(res.mmse_mean) - ref["mmse"]) / sd).max(axis=1)  # per step

    merged = err(_merged(b, b["T"], 2))
    pruned = err(fb.filter_bank(jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"],
                                jnp.asarray(b["pm"]), jnp.asarray(b["pc"]),
                                jnp.asarray(b["log_pi"]),
                                log_initial_modes=jnp.asarray(b["log_init"]), num_branches=2,
                                num_components=b["C"],
                                pseudo_log_jacobians=jnp.asarray(b["log_jac"])))
    np.testing.assert_allclose(merged[0], 0.0, atol=1e-8)
    assert merged.max() < 0.45
    assert merged.max() < pruned.max()


def test_transition_table_and_index_equal_the_per_step_tensor(component_bank):
    b = component_bank
    rng = np.random.default_rng(5)
    table = np.log(rng.dirichlet(np.ones(4), size=(3, 4)))
    index = np.array([2, 0, 2])
    args = (jnp.asarray(b["x0"]), jnp.asarray(b["P0"]), b["dyn"], b["H"], jnp.asarray(b["pm"]),
            jnp.asarray(b["pc"]))
    kw = dict(log_initial_modes=jnp.asarray(b["log_init"]), num_branches=4,
              num_components=b["C"], pseudo_log_jacobians=jnp.asarray(b["log_jac"]))
    full = fb.filter_bank(*args, jnp.asarray(table[index]), **kw)
    indexed = fb.filter_bank(*args, jnp.asarray(table), transition_index=jnp.asarray(index),
                             **kw)
    for a, m in zip(full, indexed, strict=True):
        np.testing.assert_array_equal(np.asarray(m), np.asarray(a))
