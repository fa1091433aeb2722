"""The NB-IoT study (thesis Sec. 4.3): system level against brute force, one-position rules and
exact cases; the tracker against the EKF of Algorithm 2; gating and re-starts [S-10]."""

import dataclasses

import numpy as np
import pytest

from toapos.analysis.studies import nbiot
from toapos.models.geometry import rhombic_sites, wrapped_images


def test_wrapped_images_are_the_nearest_periodic_copies():
    sites, wrap = rhombic_sites(4, 577.0)
    rng = np.random.default_rng(0)
    pos = rng.uniform(-3000, 5000, size=(50, 2))
    images = wrapped_images(pos, sites, wrap)
    # brute force over a wide range of lattice shifts
    m = np.arange(-6, 7)
    shifts = (m[:, None, None] * wrap[0] + m[None, :, None] * wrap[1]).reshape(-1, 2)
    cand = sites[None, :, None, :] + shifts[None, None, :, :]  # (1, S, n, 2)
    d = np.linalg.norm(cand - pos[:, None, None, :], axis=-1).min(axis=-1)
    np.testing.assert_allclose(np.linalg.norm(images - pos[:, None], axis=-1), d, atol=1e-9)
    # a site's image is the site itself up to whole wrap vectors
    coef = np.linalg.solve(wrap.T, (images - sites).reshape(-1, 2).T)
    np.testing.assert_allclose(coef, np.round(coef), atol=1e-9)


#: the tracker's measurement function per number of RSTD rows, one object per size: it is a
#: static argument of the compiled tracker, so tests of one size share its compilation
_H = {m: nbiot._tdoa_h(nbiot._tdoa_spec(m)) for m in (2, 3)}


@pytest.fixture(scope="module")
def cfg():
    return nbiot.quick_config()


def test_sinr_matches_a_direct_link_budget(cfg):
    net = nbiot.make_network(cfg)
    pos = np.array([[300.0, 200.0]])
    shadow = np.linspace(-5, 5, len(net.sites))
    sinr, images = nbiot.cell_sinr(cfg, net, pos, shadow)
    c = 7  # one cell, computed by hand
    site = images[0, net.cell_site]
    rx = []
    for k in range(len(net.cell_site)):
        d = max(np.linalg.norm(pos[0] - site[k]), cfg.min_distance_m)
        pl = 128.1 + 37.6 * np.log10(d / 1000)
        bearing = np.degrees(np.arctan2(*(pos[0] - site[k])[::-1]))
        off = (bearing - net.cell_azimuth[k] + 180) % 360 - 180
        gain = -min(12 * (off / 70) ** 2, 20)
        rx.append(10 ** ((cfg.tx_power_dbm - pl - shadow[net.cell_site[k]] + gain) / 10))
    rx = np.asarray(rx)
    noise = 10 ** ((-174 + 10 * np.log10(180e3) + 9) / 10)
    same = [k for k in range(len(rx)) if k % 6 == c % 6 and k != c]
    expected = 10 * np.log10(rx[c] / (noise + rx[same].sum()))
    assert sinr[0, c] == pytest.approx(expected, abs=1e-9)


def test_select_cells_prefers_unique_sites_and_the_strongest_reference(cfg):
    net = nbiot.make_network(cfg)
    sinr = np.full(len(net.cell_site), -30.0)
    sinr[[0, 1, 2]] = [10.0, 9.0, 8.0]  # three cells of site 0
    sinr[[3, 6]] = [5.0, 4.0]  # sites 1 and 2
    chosen = nbiot.select_cells(net, sinr, 3, -13.0)
    assert chosen[0] == 0 and len(set(net.cell_site[chosen])) == 3
    # only two sites heard -> a same-site cell fills the third slot
    sinr[6] = -20.0
    chosen = nbiot.select_cells(net, sinr, 3, -13.0)
    assert list(chosen) == [0, 3, 1]
    # fewer cells heard than asked -> fewer returned
    assert len(nbiot.select_cells(net, sinr, 6, -13.0)) == 4


def test_on_demand_cases_never_exceed_their_rolling_budget(cfg):
    rng = np.random.default_rng(3)
    for case in nbiot.CASES[3:]:
        window = int(round(60 / case.period_s))
        history = []
        for _ in range(300):
            ss = np.sort(rng.uniform(-15, 25, size=12))[::-1]
            used = int(sum(history[-(window - 1):]))
            history.append(nbiot._num_rstd(case, cfg, ss, used))
        sums = [sum(history[i:i + window]) for i in range(len(history) - window)]
        assert max(sums) <= case.budget_max
    periodic = nbiot.CASES[2]
    assert nbiot._num_rstd(periodic, cfg, np.zeros(12), 1000) == periodic.num_rstd


def test_batched_selection_equals_the_one_position_rule(cfg):
    """select_cells_batch against select_cells on random SINRs and hearability masks."""
    net = nbiot.make_network(cfg)
    rng = np.random.default_rng(4)
    n, c = 300, len(net.cell_site)
    sinr = rng.uniform(-25, 20, size=(n, c))
    heard = (sinr >= -13.0) & (rng.random((n, c)) < 0.8)
    want = rng.integers(2, 8, size=n)
    cells, valid = nbiot.select_cells_batch(net, sinr, heard, want, 9)
    for i in range(n):
        ref = nbiot.select_cells(net, sinr[i], int(want[i]), -13.0, heard=heard[i])
        np.testing.assert_array_equal(cells[i][valid[i]], ref)


def test_report_is_exact_with_zero_errors_and_has_the_common_reference_covariance(cfg):
    net = nbiot.make_network(cfg)
    pos = np.array([[400.0, 300.0]])
    sinr, images = nbiot.cell_sinr(cfg, net, pos, np.zeros(len(net.sites)))
    heard = sinr >= cfg.detect_sinr_db
    cells, valid = nbiot.select_cells_batch(net, sinr, heard, 4, 4)
    sigma = np.linspace(10, 30, sinr.shape[1])[None]
    y, st, ref, mask, cov = nbiot.build_reports(net, pos, images, cells, valid,
                                                np.zeros_like(sinr), sigma, 6)
    site = images[0][net.cell_site[cells[0]]]
    r = np.linalg.norm(site - pos[0], axis=1)
    np.testing.assert_allclose(y[0, :3], r[1:] - r[0], atol=1e-9)
    assert mask[0].tolist() == [True] * 3 + [False] * 3
    s = sigma[0, cells[0]]
    np.testing.assert_allclose(cov[0, :3, :3], np.diag(s[1:] ** 2) + s[0] ** 2)
    np.testing.assert_allclose(cov[0, 3:, 3:], np.eye(3))
    np.testing.assert_allclose(st[0, :3], site[1:])
    np.testing.assert_allclose(ref[0, :3], np.broadcast_to(site[0], (3, 2)))
    # link errors enter as TOA errors of the cells: y_j = (r_j + e_j) - (r_ref + e_ref)
    e = np.zeros_like(sinr)
    e[0, cells[0]] = [5.0, -3.0, 2.0, 7.0]
    y2 = nbiot.build_reports(net, pos, images, cells, valid, e, sigma, 6)[0]
    np.testing.assert_allclose(y2[0, :3] - y[0, :3], [-8.0, -3.0, 2.0])


def test_occasion_gain_ranks_the_cells_and_detection_hears_them():
    """draw_links: the occasion SINR is the mean SINR plus the drawn occasion's gain [S-6]."""
    grid = np.array([-10.0, 0.0, 10.0])
    tab = nbiot.LinkTable(grid, np.arange(6.0).reshape(3, 2) * np.ones((3, 2)),
                          np.array([[True, False]] * 3), np.array([[-20.0, 3.0]] * 3),
                          np.ones(3))
    rng = np.random.default_rng(0)
    err, occ, det = nbiot.draw_links(rng, tab, np.full((2000,), 1.0))
    row = 1  # 1 dB -> grid point 0 dB
    first = err == tab.errors_m[row, 0]
    np.testing.assert_allclose(occ[first], 1.0 - 20.0)
    np.testing.assert_allclose(occ[~first], 1.0 + 3.0)
    assert det[first].all() and not det[~first].any()
    assert abs(first.mean() - 0.5) < 4 * np.sqrt(0.25 / 2000)


def test_link_sigma_is_the_whole_spread_of_the_nearest_detected_occasions():
    grid = np.array([0.0, 10.0])
    occ = np.array([[0.0, 0.1, 9.0, 30.0], [10.0, 10.5, -5.0, 11.0]])
    err = np.array([[1.0, -1.0, 50.0, 100.0], [4.0, -4.0, 77.0, 0.0]])
    det = np.array([[True, True, True, False], [True, True, True, True]])
    s = nbiot.link_sigma(grid, occ, err, det, neighbours=3)
    # nearest 3 detected to 0 dB: errors 1, -1, 77 (at -5 dB); to 10 dB: 4, -4, 0 (10, 10.5, 11)
    np.testing.assert_allclose(s, [np.std([1.0, -1.0, 77.0], ddof=1),
                                   np.std([4.0, -4.0, 0.0], ddof=1)])


def test_batched_budget_equals_the_scalar_rule(cfg):
    rng = np.random.default_rng(5)
    ss = -np.sort(-rng.uniform(-15, 25, size=(200, 12)), axis=1)
    used = rng.integers(0, 90, size=200)
    for case in nbiot.CASES:
        batch = nbiot._num_rstd(case, cfg, ss, used)
        scalar = [nbiot._num_rstd(case, cfg, ss[i], int(used[i])) for i in range(200)]
        np.testing.assert_array_equal(batch, scalar)


def _linear_track(T=12, m=3, seed=0):
    """A CV truth seen through noise-free TDOAs of 4 fixed stations."""
    from toapos.models.dynamics import constant_velocity

    rng = np.random.default_rng(seed)
    stations = np.array([[0.0, 0.0], [600.0, 0.0], [0.0, 600.0], [600.0, 600.0]])
    truth = np.stack([100.0 + 5.0 * np.arange(T), 200.0 + 2.0 * np.arange(T)], axis=1)
    st = np.broadcast_to(stations[1:1 + m], (T, m, 2)).copy()
    rf = np.broadcast_to(stations[0], (T, m, 2)).copy()
    y = (np.linalg.norm(truth[:, None] - st, axis=-1)
         - np.linalg.norm(truth[:, None] - rf, axis=-1)) + rng.normal(0, 3.0, (T, m))
    mk = np.ones((T, m), bool)
    R = np.broadcast_to(9.0 * (np.eye(m) + 1.0), (T, m, m)).copy()
    return truth, y, st, rf, mk, R, constant_velocity(1.0, 0.5)


def test_tracker_without_rejections_is_the_ekf_of_algorithm_2():
    import jax.numpy as jnp

    from toapos.inference.kalman import extended_kalman_filter

    truth, y, st, rf, mk, R, dyn = _linear_track()
    h = _H[3]
    x0 = jnp.array([150.0, 150.0, 0.0, 0.0])
    P0 = jnp.diag(jnp.array([200.0**2, 200.0**2, 10.0**2, 10.0**2]))
    thr = jnp.full(4, jnp.inf)  # never reject
    T = y.shape[0]
    means, acc, rst, req = nbiot.track_with_restarts(
        x0, P0, dyn, jnp.asarray(R), jnp.asarray(y), (jnp.asarray(st), jnp.asarray(rf),
                                                      jnp.asarray(mk)),
        jnp.asarray(mk), jnp.zeros((T, 2)), jnp.zeros(T, jnp.int32), thr, P0, h=h,
        restart_after=2)
    ref = extended_kalman_filter(x0, P0, dyn, h, jnp.asarray(R), jnp.asarray(y),
                                 (jnp.asarray(st), jnp.asarray(rf), jnp.asarray(mk)),
                                 jnp.asarray(mk))
    np.testing.assert_allclose(np.asarray(means), np.asarray(ref.filtered_means), atol=1e-8)
    assert np.asarray(acc).all() and not np.asarray(rst).any() and not np.asarray(req).any()


def test_tracker_gates_the_whole_innovation_and_restarts_from_the_fix():
    import jax.numpy as jnp

    from toapos.inference.kalman import gate_thresholds

    truth, y, st, rf, mk, R, dyn = _linear_track(T=12)
    y = y.copy()
    y[4:8] += 900.0  # four corrupted reports
    h = _H[3]
    x0 = jnp.array([truth[0, 0], truth[0, 1], 5.0, 2.0])
    P0 = jnp.diag(jnp.array([20.0**2, 20.0**2, 1.0, 1.0]))
    thr = jnp.asarray(gate_thresholds(3, 0.99, "vector"))
    T = y.shape[0]
    fixes = truth + 7.0  # snapshot fixes a few metres off
    args = (x0, P0, dyn, jnp.asarray(R), jnp.asarray(y),
            (jnp.asarray(st), jnp.asarray(rf), jnp.asarray(mk)), jnp.asarray(mk),
            jnp.asarray(fixes))
    restart_cov = jnp.diag(jnp.array([50.0**2, 50.0**2, 10.0**2, 10.0**2]))
    # fixes unknown: the 3rd rejected report in a row onward asks for one
    means, acc, rst, req = (np.asarray(a) for a in nbiot.track_with_restarts(
        *args, jnp.zeros(T, jnp.int32), thr, restart_cov, h=h, restart_after=2))
    assert acc.tolist() == [True] * 4 + [False] * 4 + [True] * 4
    assert np.flatnonzero(req).tolist() == [6, 7] and not rst.any()
    # with the fixes available: re-start at report 6 from its fix, velocity 0; the corrupted
    # report 7 is rejected, the clean ones after it are taken
    state = np.ones(T, np.int32)
    means, acc, rst, req = (np.asarray(a) for a in nbiot.track_with_restarts(
        *args, jnp.asarray(state), thr, restart_cov, h=h, restart_after=2))
    assert np.flatnonzero(rst).tolist() == [6] and not req.any()
    np.testing.assert_allclose(means[6], [*fixes[6], 0.0, 0.0])
    assert acc.tolist() == [True] * 4 + [False] * 4 + [True] * 4
    assert np.all(np.linalg.norm(means[8:, :2] - truth[8:], axis=1) < 30.0)


def test_tracker_without_a_fix_stops_coasting_and_an_implausible_one_starts_at_the_site():
    import jax.numpy as jnp

    from toapos.inference.kalman import gate_thresholds

    truth, y, st, rf, mk, R, dyn = _linear_track(T=12)
    y = y.copy()
    y[4:8] += 900.0
    h = _H[3]
    x0 = jnp.array([truth[0, 0], truth[0, 1], 5.0, 2.0])
    P0 = jnp.diag(jnp.array([20.0**2, 20.0**2, 1.0, 1.0]))
    thr = jnp.asarray(gate_thresholds(3, 0.99, "vector"))
    T = y.shape[0]
    common = (x0, P0, dyn, jnp.asarray(R), jnp.asarray(y),
              (jnp.asarray(st), jnp.asarray(rf), jnp.asarray(mk)), jnp.asarray(mk),
              jnp.asarray(truth + 7.0))
    restart_cov = jnp.diag(jnp.array([50.0**2, 50.0**2, 10.0**2, 10.0**2]))
    # no fix available anywhere: at report 6 the filter keeps its position, velocity 0, P0
    means, acc, rst, req = (np.asarray(a) for a in nbiot.track_with_restarts(
        *common, jnp.full(T, 2, jnp.int32), thr, restart_cov, h=h, restart_after=2))
    assert np.flatnonzero(rst).tolist() == [6] and not req.any()
    np.testing.assert_allclose(means[6, 2:], 0.0)
    # an anchor 5 km away: every report is implausible -> re-start from the fix each time
    anchors = jnp.asarray(truth + 5000.0)
    means, acc, rst, req = (np.asarray(a) for a in nbiot.track_with_restarts(
        *common, jnp.ones(T, jnp.int32), thr, restart_cov, anchors, 1000.0, h=h,
        restart_after=2))
    assert rst.all() and not acc.any()
    np.testing.assert_allclose(means[:, :2], truth + 7.0)
    # ... and without a fix from the anchor itself (after which the filter is near the anchors)
    means, acc, rst, _ = (np.asarray(a) for a in nbiot.track_with_restarts(
        *common, jnp.full(T, 2, jnp.int32), thr, restart_cov, anchors, 1000.0, h=h,
        restart_after=2))
    assert rst[0] and not acc[0]
    np.testing.assert_allclose(means[0], [*(truth[0] + 5000.0), 0.0, 0.0])


def test_lazy_fixes_give_the_tracks_of_all_fixes_computed():
    """track_lazily computes only the fixes the tracker asks for; the tracks equal those of a
    run with every fix available from the start."""
    import jax
    import jax.numpy as jnp

    from toapos.inference.kalman import gate_thresholds

    runs = []
    for seed in range(3):
        truth, y, st, rf, mk, R, dyn = _linear_track(T=16, seed=seed)
        y = y.copy()
        y[3 + seed:8 + seed] += 700.0
        runs.append((truth, y, st, rf, mk, R))
    truth, y, st, rf, mk, R = (np.stack(a) for a in zip(*runs, strict=True))
    h = _H[3]
    x0 = jnp.asarray(np.concatenate([truth[:, 0], np.tile([5.0, 2.0], (3, 1))], axis=1))
    P0 = jnp.diag(jnp.array([20.0**2, 20.0**2, 1.0, 1.0]))
    thr = jnp.asarray(gate_thresholds(3, 0.99, "vector"))
    filt = jax.jit(jax.vmap(lambda *a: nbiot.track_with_restarts(*a, h=h, restart_after=2),
                            in_axes=(0, None, None, 0, 0, 0, 0, 0, 0, None, None)))

    def run_filter(fixes, state):
        return tuple(np.asarray(a) for a in filt(
            x0, P0, dyn, jnp.asarray(R), jnp.asarray(y),
            (jnp.asarray(st), jnp.asarray(rf), jnp.asarray(mk)), jnp.asarray(mk),
            jnp.asarray(fixes), jnp.asarray(state), thr, P0))

    asked = []

    def fixes_for(idx):
        asked.append(len(idx[0]))
        return truth[idx] + 4.0, np.ones(len(idx[0]), bool)

    eager = run_filter(truth + 4.0, np.ones((3, 16), np.int32))
    assert eager[2].sum() >= 3  # every run re-starts at least once
    for candidates in (None, np.ones((3, 16), bool)):
        asked.clear()
        lazy, state = nbiot.track_lazily(run_filter, fixes_for, (3, 16), candidates)
        for a, b in zip(lazy, eager, strict=True):  # means, accepted, restarted, requested
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float))
        assert sum(asked) == int((state == 1).sum()) < 3 * 16 / 2  # only some fixes computed


def test_config_rejects_bad_settings(cfg):
    for bad, word in ((dict(channels=("EPA", "XYZ")), "channels"),
                      (dict(gate_probability=1.5), "gate_probability"),
                      (dict(restart_after=0), "restart_after"),
                      (dict(static_cells=(2, 4)), "static_cells"),
                      (dict(witness_memory_s=-1.0), "witness_memory_s")):
        with pytest.raises(ValueError, match=word):
            dataclasses.replace(cfg, **bad).check()


@pytest.fixture(scope="module")
def small(cfg):
    # at most 3 RSTDs, so that the snapshots of the static fixture (4 cells) and the tracker's
    # share one compiled Gauss-Newton solver
    return dataclasses.replace(cfg, runs=2, static_positions_per_run=5, static_cells=(4,),
                               speeds_kmh=(10.0,), duration_s=48.0, channels=("EPA",),
                               max_rstd=3)


def _zero_tables(config):
    grid = np.asarray(config.snr_grid_db)
    z = nbiot.LinkTable(grid, np.zeros((len(grid), 3)), np.ones((len(grid), 3), bool),
                        np.zeros((len(grid), 3)), np.full(len(grid), 10.0))
    return {(ch, v): z for ch in config.channels for v in (0.0, *config.speeds_kmh)}


@pytest.fixture(scope="module")
def small_static(small):
    return nbiot.static_errors(small, _zero_tables(small))


@pytest.fixture(scope="module")
def small_dynamic(small):
    # cases 3 and 5: one report period (4 s), so one compilation of the tracker; case 5 has
    # two-RSTD reports (crossing fixes and witnesses [N-47, N-48]), case 3 five RSTDs
    return nbiot.dynamic_errors(small, _zero_tables(small), cases=(nbiot.CASES[2],
                                                                   nbiot.CASES[4]))


def test_error_free_links_give_exact_static_fixes(small_static):
    e = small_static[("EPA", 4)]
    assert e["converged"].all() and e["errors"].max() < 0.01
    assert np.all(np.isfinite(e["crlb"])) and np.all(e["crlb"] > 0)


def test_matched_process_noise_is_the_velocity_diffusion_of_the_trajectory(cfg):
    """[S-12]: sigma_w^2 = v^3 (1 - sin(a) / a) / L against the trajectory itself: sampled at
    its turns (one segment per report), the squared velocity increments per axis and second
    (2000 turns; |dv|^2 has cv 0.85 per turn, so a 2 % standard error)."""
    speed = 30.0
    L = cfg.turn_every_m
    period = L / (speed / 3.6)
    c = dataclasses.replace(cfg, duration_s=2001 * period)
    path = nbiot.trajectory(np.random.default_rng(3), c, speed, period, nbiot.make_network(c))
    vel = np.diff(path, axis=0) / period
    q = np.sum(np.diff(vel, axis=0) ** 2) / 2.0 / (len(vel) * period)
    assert nbiot.process_noise_sigma(c, speed) ** 2 == pytest.approx(q, rel=0.08)
    assert nbiot.process_noise_sigma(c, 30.0) == pytest.approx(1.025, abs=0.001)
    assert nbiot.process_noise_sigma(c, 3.0) == pytest.approx(1.025 / 10**1.5, abs=0.001)
    assert nbiot.process_noise_sigma(dataclasses.replace(c, ekf_sigma_w=0.5), 3.0) == 0.5


def test_tracking_rows_check_the_acceptance_target(cfg):
    """Per Table 4.3 row: the mean over the thesis's against MEAN_RATIO_TARGET (EPA <= 2x, ETU
    0.6-1.5x, bounds included) and the lost share against LOST_TARGET (2 %: 1 of 50 runs)."""
    T = 30
    dyn = {}
    for ch, mean, lost in (("EPA", 2.0 * 13, 1), ("ETU", 1.51 * 99, 0)):
        e = np.full((50, T), mean)
        e[:lost] = 300.0 * np.ones(T)
        e[lost:] = (mean * 50 - 300.0 * lost) / (50 - lost)  # keep the pooled mean
        dyn[(ch, 1, 3.0)] = {"errors": e, "accepted": np.ones((50, T), bool),
                             "cells": np.full((50, T), 3), "restarts": np.zeros(50),
                             "budget": np.full(50, 60.0)}
    e2 = dyn[("EPA", 1, 3.0)]["errors"].copy()
    e2[:2] = 300.0
    dyn[("EPA", 1, 10.0)] = dict(dyn[("EPA", 1, 3.0)], errors=e2)
    rows = {(r["channel"], r["speed_kmh"]): r for r in nbiot._tracking_rows(cfg, dyn)}
    assert rows[("EPA", 3.0)]["mean_over_thesis"] == pytest.approx(2.0)
    assert rows[("EPA", 3.0)]["meets_mean_target"] and rows[("EPA", 3.0)]["meets_lost_target"]
    assert rows[("EPA", 10.0)]["lost_runs"] == 0.04 and rows[("EPA", 10.0)]["diverged_runs"] == 0
    assert not rows[("EPA", 10.0)]["meets_lost_target"]
    assert rows[("ETU", 3.0)]["meets_mean_target"] is False


def test_failed_snapshots_report_the_serving_site(small):
    """Link errors of +-3 km break most 4-cell snapshots (runaway, iteration limit; 9 of the
    10): each failed one reports its serving cell's site [N-21], so its error is the UE's
    distance from that site -- finite, never NaN or infinite; converged ones keep the GN fix.
    (4 cells, as small_static: the same compiled solver.)"""
    cfg = small
    grid = np.asarray(cfg.snr_grid_db)
    wild = np.tile([3000.0, -3000.0, 0.0], (len(grid), 1))
    t = nbiot.LinkTable(grid, wild, np.ones_like(wild, bool), np.zeros_like(wild),
                        np.full(len(grid), 10.0))
    d = nbiot.static_errors(cfg, {(ch, 0.0): t for ch in cfg.channels})[("EPA", 4)]
    bad = ~d["converged"]
    assert bad.any() and np.all(np.isfinite(d["errors"]))
    np.testing.assert_allclose(d["errors"][bad], d["serving_m"][bad])
    assert np.all(d["serving_m"] < 2 * cfg.isd_m)


def test_error_free_rstd_tracks_converge(small_dynamic):
    d = small_dynamic[("EPA", 3, 10.0)]
    # noise-free RSTDs of 4 cells (case 3's 5 RSTDs capped at max_rstd = 3): the EKF started
    # at the first fix ends within metres; 3 RSTDs every 4 s = 45 per minute
    assert np.all(d["errors"][:, -2:] < 5.0)
    assert d["budget"] == pytest.approx([45.0, 45.0])


def test_write_reports_the_errors_it_was_given(small, small_static, small_dynamic, tmp_path,
                                               check_png):
    """write(result, dir): the tables are the result's errors (percentiles recomputed by sorting,
    a failed snapshot with its fallback's error, a run off by 500 m over its final minute lost
    [N-23]), and the report's headline rows carry them."""
    import copy
    import json

    import pandas as pd

    static, dynamic = copy.deepcopy(small_static), copy.deepcopy(small_dynamic)
    s4 = static[("EPA", 4)]
    s4["errors"] = np.linspace(1.0, 10.0, len(s4["errors"]))
    s4["converged"][-1] = False  # the largest error's snapshot failed
    d3 = dynamic[("EPA", 3, 10.0)]
    d3["errors"][0] = 500.0  # run 0 off for the whole drive, run 1 on track
    result = nbiot.NbiotResult(
        small, _zero_tables(small), static, dynamic, nbiot._static_rows(static),
        nbiot._tracking_rows(small, dynamic), nbiot.crlb_static(static),
        np.array([[0.0, 0.0], [100.0, 50.0]]), {"link_level": 0.0})
    path = nbiot.write(result, tmp_path)

    st = pd.read_csv(tmp_path / "static.csv").iloc[0]
    e = np.sort(s4["errors"])
    n = len(e)
    for p in (50, 67, 90):
        assert st[f"p{p}_m"] == pytest.approx(e[int(np.ceil(p / 100 * n)) - 1])
    assert st.failed_share == pytest.approx(1 / n)
    assert st.mean_converged_m == pytest.approx(np.mean(s4["errors"][:-1]))
    assert st.mean_m == pytest.approx(np.mean(s4["errors"]))
    assert st.thesis_p90_m == 76.0
    tr = pd.read_csv(tmp_path / "tracking.csv").set_index(["case"])
    assert tr.loc[3, "lost_runs"] == 0.5 and tr.loc[3, "diverged_runs"] == 0.0
    d5 = dynamic[("EPA", 5, 10.0)]["errors"]  # case 5: a 4 s period, the final minute = 15
    assert tr.loc[5, "lost_runs"] == np.mean([np.median(r[-15:]) > 200.0 for r in d5])
    assert tr.loc[3, "mean_m"] == pytest.approx(d3["errors"].mean())
    assert tr.loc[3, "p90_m"] == pytest.approx(np.percentile(d3["errors"], 90))
    assert tr.loc[3, "budget_per_min"] == pytest.approx(45.0)
    crlb = pd.read_csv(tmp_path / "crlb.csv").iloc[0]
    ok = s4["converged"]
    assert crlb.median_error_over_crlb == pytest.approx(np.median(s4["errors"][ok]
                                                                  / s4["crlb"][ok]))
    link = pd.read_csv(tmp_path / "link_table.csv")
    assert (link.detected_share == 1.0).all() and (link.sigma_R_m == 10.0).all()
    text = path.read_text()
    assert "Table 4.3 EPA: lost runs, worst row | 50.0%" in text
    assert f"| static p90, 4 cells, EPA [m] | {e[int(np.ceil(0.9 * n)) - 1]:.3g} | 76 |" in text
    for tag in ("[S-6]", "[S-7]", "[S-9]", "[S-10]", "[S-11]", "[N-23]", "[N-63]"):
        assert tag in text
    # cases 3 and 5 only: no case-2 row, so no gain table [N-65]; with case 3 in its place
    # the gain is the static p90 above over that row's p90
    assert "What the tracker adds" not in text
    assert not nbiot.tracking_gain_rows(result.static_rows, result.tracking_rows)
    (g,) = nbiot.tracking_gain_rows(result.static_rows, result.tracking_rows, case=3)
    assert g["gain"] == pytest.approx(st.p90_m / tr.loc[3, "p90_m"])
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["runs"] == 2 and len(cfg["cases"]) == 5 and "S-10" in cfg["not_from_thesis"]["EKF"]
    for name in ("layout", "link_level", "static_cdf", "ekf_time", "cases_2_3", "cases_3_4_5"):
        check_png(tmp_path / "figures" / f"nbiot_{name}.png")


@pytest.mark.slow
def test_quick_study_end_to_end(tmp_path):
    from toapos.cli import main

    assert main(["study", "nbiot", "--quick", "--quiet", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "report.md").read_text()
    assert "Table 4.3" in text and (tmp_path / "figures" / "nbiot_static_cdf.png").exists()
    assert "CRLB" in text and "driven by" in text and "S-10" in text
    for name in ("static.csv", "tracking.csv", "crlb.csv", "link_table.csv", "config.json"):
        assert (tmp_path / name).exists(), name


def _branch_roots(a, b, c, d1, d2, num=200_001, r_max=1e5):
    """Brute force for tdoa_intersections: walk the branch |x - b| - |x - a| = d1 by the
    bearing t around a (x = a + r(t) u(t), r from the squared equation, kept where r >= 0 and
    r + d1 >= 0), find the sign changes of |x - c| - |x - a| - d2 on a fine grid and refine each
    by bisection."""
    rel = b - a

    def point(t):
        u = np.stack([np.cos(t), np.sin(t)], axis=-1)
        den = 2.0 * (d1 + u @ rel)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = (rel @ rel - d1**2) / den
        ok = (r >= 0) & (r + d1 >= 0) & (r < r_max)
        return a + r[..., None] * u, ok

    def g(t):
        x, ok = point(t)
        return np.linalg.norm(x - c, axis=-1) - np.linalg.norm(x - a, axis=-1) - d2, ok

    t = np.linspace(-np.pi, np.pi, num)
    v, ok = g(t)
    roots = []
    for i in np.flatnonzero(ok[:-1] & ok[1:] & (np.sign(v[:-1]) != np.sign(v[1:]))):
        lo, hi = t[i], t[i + 1]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if np.sign(g(np.array([mid]))[0][0]) == np.sign(g(np.array([lo]))[0][0]):
                lo = mid
            else:
                hi = mid
        x, _ = point(np.array([lo]))
        if abs(g(np.array([lo]))[0][0]) < 1e-3:  # not a jump through infinity
            roots.append(x[0])
    return np.array(roots).reshape(-1, 2)


def test_two_rstd_intersections_equal_a_brute_force_scan_of_the_branch():
    """[N-47]: the closed form's candidates are exactly the crossings of the two hyperbolas:
    same number (0, 1 or 2) and positions as a scan along the first hyperbola, on random
    three-site geometries with noisy RSTDs (so that some have no crossing)."""
    rng = np.random.default_rng(11)
    counts = []
    for _ in range(40):
        sites = rng.uniform(-600, 600, size=(3, 2))
        x = rng.uniform(-800, 800, size=2)
        r = np.linalg.norm(sites - x, axis=1)
        d = r[1:] - r[0] + rng.normal(0.0, 60.0, size=2)
        cand, valid = nbiot.tdoa_intersections(sites[0], sites[1:], d)
        brute = _branch_roots(sites[0], sites[1], sites[2], d[0], d[1])
        near = np.linalg.norm(cand - sites[0], axis=-1) < 5e4  # the scan's range
        got = cand[valid & near]
        assert len(got) == len(brute), (got, brute)
        for p in brute:
            assert np.min(np.linalg.norm(got - p, axis=1)) < 1e-3
        rr = np.linalg.norm(got[:, None] - sites, axis=-1)
        np.testing.assert_allclose(rr[:, 1:] - rr[:, :1], np.broadcast_to(d, rr[:, 1:].shape),
                                   atol=1e-6)
        counts.append(len(got))
    assert {0, 2} <= set(counts)  # the cases that matter occur in the sample


def test_two_rstd_fix_takes_the_intersection_the_reference_cell_favours():
    """[N-47]: of two crossings the fix is the one where the reference cell's mean received
    power (antenna pattern and path loss of the link budget, computed here by hand) is larger;
    turning the reference sector towards the other crossing flips the choice; each candidate's
    covariance is J R J^T with J the derivative of the crossing in the RSTDs (central
    differences of the closed form)."""
    cfg = nbiot.quick_config()
    rng = np.random.default_rng(5)
    sites = np.array([[0.0, 0.0], [577.0, 0.0], [288.5, 500.0]])
    R = np.array([[40.0**2 + 30.0**2, 30.0**2], [30.0**2, 50.0**2 + 30.0**2]])
    found = 0
    while found < 5:
        x = rng.uniform(-700, 900, size=2)
        r = np.linalg.norm(sites - x, axis=1)
        d = r[1:] - r[0]
        cand, valid = nbiot.tdoa_intersections(sites[0], sites[1:], d)
        if not valid.all():
            continue
        found += 1
        y = np.concatenate([d, np.zeros(6)])[None]
        st = np.zeros((1, 8, 2))
        st[0, :2] = sites[1:]
        rf = np.broadcast_to(sites[0], (1, 8, 2)).copy()
        cov = np.eye(8)[None].copy()
        cov[0, :2, :2] = R
        for az in (30.0, 150.0, 270.0):
            fix, ok, c2, v2, ccov = nbiot.two_rstd_fixes(cfg, y, st, rf, cov, np.array([az]))
            bearing = np.degrees(np.arctan2(cand[:, 1], cand[:, 0]))
            off = (bearing - az + 180.0) % 360.0 - 180.0
            power = (-np.minimum(12.0 * (off / 70.0) ** 2, 20.0)
                     - 37.6 * np.log10(np.maximum(np.linalg.norm(cand, axis=1), 35.0) / 1000.0))
            assert ok[0]
            np.testing.assert_allclose(fix[0], cand[np.argmax(power)], atol=1e-9)
        for k in range(2):
            J = np.zeros((2, 2))
            for j in range(2):
                e = np.zeros(2)
                e[j] = 1e-3
                cp, _ = nbiot.tdoa_intersections(sites[0], sites[1:], d + e)
                cm, _ = nbiot.tdoa_intersections(sites[0], sites[1:], d - e)
                ip = np.argmin(np.linalg.norm(cp - cand[k], axis=1))
                im = np.argmin(np.linalg.norm(cm - cand[k], axis=1))
                J[:, j] = (cp[ip] - cm[im]) / 2e-3
            np.testing.assert_allclose(ccov[0, k], J @ R @ J.T, rtol=1e-4, atol=1e-6)


def test_tracker_restarts_when_every_crossing_of_repeated_two_rstd_reports_disagrees():
    """[N-48]: witness fixes far from an accepted track, report after report: after
    restart_after disagreeing witnesses the next one re-starts the filter at its fix; one
    crossing that agrees with the track (the other one far) keeps the track."""
    import jax.numpy as jnp

    from toapos.inference.kalman import gate_thresholds

    truth, y, st, rf, mk, R, dyn = _linear_track(T=12, m=2)
    h = _H[2]
    x0 = jnp.array([truth[0, 0], truth[0, 1], 5.0, 2.0])
    P0 = jnp.diag(jnp.array([20.0**2, 20.0**2, 1.0, 1.0]))
    thr = jnp.asarray(gate_thresholds(2, 0.99, "vector"))
    T = y.shape[0]
    far = truth + np.array([400.0, -300.0])
    witness = np.zeros(T, bool)
    witness[3:] = True
    ccov = np.broadcast_to(30.0**2 * np.eye(2), (T, 2, 2, 2)).copy()
    restart_cov = jnp.diag(jnp.array([50.0**2, 50.0**2, 1.0, 1.0]))
    common = (x0, P0, dyn, jnp.asarray(R), jnp.asarray(y),
              (jnp.asarray(st), jnp.asarray(rf), jnp.asarray(mk)), jnp.asarray(mk),
              jnp.asarray(far), jnp.asarray(witness.astype(np.int32)), thr, restart_cov, None,
              jnp.inf)
    # both crossings far: disagreements at 3, 4; the third (report 5) re-starts at its fix
    cands = np.stack([far, far + 50.0], axis=1)
    means, acc, rst, req = (np.asarray(a) for a in nbiot.track_with_restarts(
        *common, jnp.asarray(cands), jnp.asarray(ccov), jnp.asarray(witness), h=h,
        restart_after=2))
    assert acc[:5].all() and np.flatnonzero(rst)[:1].tolist() == [5]
    np.testing.assert_allclose(means[5], [*far[5], 0.0, 0.0])
    # one crossing on the track: never a witness re-start
    cands = np.stack([far, truth + 3.0], axis=1)
    means, acc, rst, req = (np.asarray(a) for a in nbiot.track_with_restarts(
        *common, jnp.asarray(cands), jnp.asarray(ccov), jnp.asarray(witness), h=h,
        restart_after=2))
    assert acc.all() and not rst.any()
    # NaN (missing) crossings are ignored: a witness with only a far one still disagrees
    cands = np.stack([far, np.full_like(far, np.nan)], axis=1)
    _, _, rst, _ = (np.asarray(a) for a in nbiot.track_with_restarts(
        *common, jnp.asarray(cands), jnp.asarray(ccov), jnp.asarray(witness), h=h,
        restart_after=2))
    assert np.flatnonzero(rst)[:1].tolist() == [5]


def test_pooled_witnesses_restart_a_track_that_every_single_witness_passes():
    """[N-63]: a still track (no RSTD rows, F = I, Q = 0: mean and P fixed) with witness fixes
    at a constant offset delta, each inside the per-report gate (d^2 = |delta|^2 / (s^2 + p^2)
    < chi2_2(0.99), so [N-48] never fires): the pooled offset is exactly delta and its
    covariance B^-1 + P with B = sum_k lambda^k C^-1 = (1 - lambda^n) / (1 - lambda) C^-1 after
    n witnesses, so the re-start comes at the first n (>= restart_after) whose closed-form
    d^2 = |delta|^2 / (s^2 (1 - lambda) / (1 - lambda^n) + p^2) exceeds the gate; at its fix.
    Without pooling (decay 0) the track is kept; witnesses with a second crossing (on the track)
    are not pooled, so they keep it too."""
    import jax.numpy as jnp
    from scipy.stats import chi2

    from toapos.inference.kalman import gate_thresholds
    from toapos.models.dynamics import LinearDynamics

    T, m, s, p, lam = 40, 2, 200.0, 20.0, 0.9
    delta = np.array([220.0, -130.0])
    x = np.array([1000.0, 500.0])
    dyn = LinearDynamics(jnp.eye(4), jnp.zeros((4, 4)))
    P0 = jnp.diag(jnp.array([p**2, p**2, 1.0, 1.0]))
    thr = jnp.asarray(gate_thresholds(m, 0.99, "vector"))
    gate = chi2.ppf(0.99, 2)
    assert delta @ delta / (s**2 + p**2) < gate  # every single witness agrees
    fixes = np.broadcast_to(x + delta, (T, 2)).copy()
    cands = np.stack([fixes, np.full_like(fixes, np.nan)], axis=1)
    ccov = np.broadcast_to(s**2 * np.eye(2), (T, 2, 2, 2)).copy()
    zeros = np.zeros((T, m))
    common = (jnp.asarray([*x, 0.0, 0.0]), P0, dyn, jnp.asarray(np.broadcast_to(np.eye(m),
                                                                                (T, m, m))),
              jnp.asarray(zeros), (jnp.asarray(np.zeros((T, m, 2))),
                                   jnp.asarray(np.zeros((T, m, 2))),
                                   jnp.asarray(np.zeros((T, m), bool))),
              jnp.asarray(np.zeros((T, m), bool)), jnp.asarray(fixes),
              jnp.asarray(np.ones(T, np.int32)), thr, P0)
    n = np.arange(1, T + 1)
    d2 = delta @ delta / (s**2 * (1 - lam) / (1 - lam**n) + p**2)
    expected = int(np.flatnonzero((d2 > gate) & (n >= 3))[0])

    h = _H[m]  # one static h: one compilation for all runs

    def run(cands, decay):
        return (np.asarray(a) for a in nbiot.track_with_restarts(
            *common, None, jnp.inf, jnp.asarray(cands), jnp.asarray(ccov),
            jnp.asarray(np.ones(T, bool)), witness_decay=decay, h=h, restart_after=3))

    means, acc, rst, _ = run(cands, lam)
    assert np.flatnonzero(rst).tolist()[:1] == [expected] and 3 <= expected < T - 1
    np.testing.assert_allclose(means[expected], [*(x + delta), 0.0, 0.0])
    _, _, rst, _ = run(cands, 0.0)
    assert not rst.any()
    on_track = cands.copy()
    on_track[:, 1] = x + 1.0
    _, _, rst, _ = run(on_track, lam)
    assert not rst.any()
    far_too = cands.copy()  # two crossings, both off the track: ambiguous, still not pooled
    far_too[:, 1] = x + 2.0 * delta
    _, _, rst, _ = run(far_too, lam)
    assert not rst.any()


def test_tracking_gain_is_the_static_p90_over_the_case_2_p90_beside_the_thesis():
    """[N-65]: gain = static p90 (4 cells) / tracking p90 (case 2) per channel and speed, by
    hand; the thesis's from S4.1 (76 / 495 m) and its Table 4.3 case-2 p90; other cases and
    cells are left out."""
    static = [{"channel": "ETU", "cells": 4, "p90_m": 550.0},
              {"channel": "ETU", "cells": 3, "p90_m": 900.0}]
    tracking = [{"channel": "ETU", "case": 2, "speed_kmh": 3.0, "p90_m": 110.0,
                 "thesis_p90_m": 180.0},
                {"channel": "ETU", "case": 1, "speed_kmh": 3.0, "p90_m": 130.0,
                 "thesis_p90_m": 178.0}]
    (row,) = nbiot.tracking_gain_rows(static, tracking)
    assert row["gain"] == pytest.approx(5.0)
    assert row["thesis_gain"] == pytest.approx(495.0 / 180.0)
    assert row["gain_over_thesis"] == pytest.approx(5.0 / (495.0 / 180.0))
    assert nbiot.tracking_gain_rows(static, tracking, cells=5) == []


def test_velocity_prior_is_the_spread_of_the_trajectorys_velocity(cfg):
    """[N-46]: per axis, the velocity of the path [N-22] has sd v / sqrt(2) (uniform heading);
    checked on 400 random paths' first velocities: both axes pooled exactly (the speed is
    constant), each axis alone within 4 Monte Carlo standard errors (1.8 % each)."""
    net = nbiot.make_network(cfg)
    rng = np.random.default_rng(8)
    v = 10.0
    c = dataclasses.replace(cfg, duration_s=8.0)
    vel = np.array([np.diff(nbiot.trajectory(rng, c, v, 4.0, net)[:2], axis=0)[0] / 4.0
                    for _ in range(400)])
    assert nbiot.velocity_std(cfg, v, None) == pytest.approx(v / 3.6 / np.sqrt(2))
    sd = nbiot.velocity_std(cfg, v, None)
    assert np.sqrt(np.mean(vel**2)) == pytest.approx(sd, rel=1e-9)
    np.testing.assert_allclose(np.sqrt(np.mean(vel**2, axis=0)), sd, rtol=0.07)
    assert nbiot.velocity_std(cfg, v, 7.0) == 7.0


def test_minutes_over_limit_counts_whole_windows():
    e = np.zeros((2, 7))
    e[0, 1:4] = 300.0  # run 0: the first whole window (reports 1-3) is over
    e[1, 4:6] = 250.0  # run 1: two of the last window's three reports are over
    assert nbiot._minutes_over(e, 200.0, 3) == pytest.approx(2 / 4)
    assert np.isnan(nbiot._minutes_over(e, 200.0, 10))


def test_tracker_starts_at_the_first_reports_fix():
    """[N-49]: with start_at_fix the first report re-starts the filter at its fix (velocity 0,
    the re-start covariance), is requested when its fix is unknown, and without a fix the run
    equals the plain start from x0 / P0."""
    import jax.numpy as jnp

    from toapos.inference.kalman import gate_thresholds

    truth, y, st, rf, mk, R, dyn = _linear_track(T=12)  # the shapes of the tests above
    h = _H[3]
    x0 = jnp.array([truth[0, 0] + 300.0, truth[0, 1] - 200.0, 0.0, 0.0])
    P0 = jnp.diag(jnp.array([400.0**2, 400.0**2, 4.0, 4.0]))
    thr = jnp.asarray(gate_thresholds(3, 0.99, "vector"))
    T = y.shape[0]
    fixes = truth + 6.0
    restart_cov = jnp.diag(jnp.array([30.0**2, 30.0**2, 4.0, 4.0]))

    def run(state, start):
        return [np.asarray(a) for a in nbiot.track_with_restarts(
            x0, P0, dyn, jnp.asarray(R), jnp.asarray(y),
            (jnp.asarray(st), jnp.asarray(rf), jnp.asarray(mk)), jnp.asarray(mk),
            jnp.asarray(fixes), jnp.asarray(state, jnp.int32), thr, restart_cov, h=h,
            restart_after=2, start_at_fix=start)]

    means, acc, rst, req = run(np.ones(T), True)
    np.testing.assert_allclose(means[0], [*fixes[0], 0.0, 0.0])
    assert rst[0] and not acc[0] and acc[1:].all()
    assert not run(np.zeros(T), True)[2][0] and run(np.zeros(T), True)[3][0]
    for a, b in zip(run(np.full(T, 2), True), run(np.full(T, 2), False), strict=True):
        np.testing.assert_allclose(a, b)
    assert not run(np.ones(T), False)[2][0]


def test_config_rejects_bad_coverage_settings(cfg):
    for bad in (dict(coverage_probability=1.0), dict(coverage_inflation=0.0),
                dict(coverage_bins=0), dict(coverage_metres=-1.0),
                dict(coverage_neighbour_min=-1)):
        with pytest.raises(ValueError, match="coverage"):
            dataclasses.replace(cfg, **bad).check()


def test_coverage_inflation_keeps_the_weight_per_metre_travelled(cfg):
    """[N-54]: max(1, coverage_metres / (v T_rep)); 1 at 30 km/h every 2 s, 10 at 3 km/h."""
    assert nbiot.coverage_inflation(cfg, 30.0, 2.0) == pytest.approx(1.0)
    assert nbiot.coverage_inflation(cfg, 3.0, 2.0) == pytest.approx(10.0)
    assert nbiot.coverage_inflation(cfg, 10.0, 4.0) == pytest.approx(1.5)
    assert nbiot.coverage_inflation(cfg, 30.0, 4.0) == 1.0
    fixed = dataclasses.replace(cfg, coverage_inflation=2.5)
    assert nbiot.coverage_inflation(fixed, 3.0, 2.0) == 2.5


def test_serving_power_and_sector_frame_match_a_hand_link_budget(cfg):
    """[N-54]: cell_power_dbm against the link budget by hand; a UE straight ahead of a sector
    is served by it, at (d, 0) in its sector frame; behind a site, by another sector."""
    net = nbiot.make_network(cfg)
    site = net.sites[5]
    az = np.radians(150.0)  # the second sector of every site
    pos = np.array([site + 200.0 * np.array([np.cos(az), np.sin(az)]),
                    site + 120.0 * np.array([np.cos(az + np.pi / 3), np.sin(az + np.pi / 3)])])
    shadow = np.linspace(-4, 4, len(net.sites))
    rx, images = nbiot.cell_power_dbm(cfg, net, pos, shadow)
    for i in range(len(pos)):
        for k in (3 * 5, 3 * 5 + 1, 3 * 5 + 2, 7):
            v = pos[i] - images[i, net.cell_site[k]]
            d = max(np.hypot(*v), cfg.min_distance_m)
            off = (np.degrees(np.arctan2(v[1], v[0])) - net.cell_azimuth[k] + 180) % 360 - 180
            hand = (cfg.tx_power_dbm - (128.1 + 37.6 * np.log10(d / 1000))
                    - shadow[net.cell_site[k]] - min(12 * (off / 70) ** 2, 20))
            assert rx[i, k] == pytest.approx(hand, abs=1e-9)
    serving = rx.argmax(axis=1)
    assert serving[0] == 3 * 5 + 1
    np.testing.assert_allclose(nbiot.sector_offsets(net, images, serving, pos)[0], [200.0, 0.0],
                               atol=1e-9)
    # 60 deg off the 150 deg sector = halfway to the 270 deg one: one of the two serves it,
    # at 60 deg to its azimuth (across = +-120 sin 60)
    assert serving[1] in (3 * 5 + 1, 3 * 5 + 2)
    off = nbiot.sector_offsets(net, images, serving, pos)[1]
    np.testing.assert_allclose([off[0], abs(off[1])], [60.0, 120.0 * np.sin(np.pi / 3)],
                               atol=1e-9)


def test_coverage_model_equals_a_grid_average_of_the_best_server_areas(cfg):
    """[N-54] without shadowing the coverage is the deterministic best-server area: the Monte
    Carlo model's mean and covariance equal those of a regular grid over the torus (an
    independent quadrature) within the Monte Carlo error; the across mean is 0 by symmetry."""
    c0 = dataclasses.replace(cfg, shadowing_db=0.0)
    model = nbiot.coverage_model(c0, bins=1, draws=1, positions_per_draw=40_000)
    net = nbiot.make_network(c0)
    g = (np.arange(300) + 0.5) / 300
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) @ net.wrap
    rx, images = nbiot.cell_power_dbm(c0, net, grid, np.zeros(len(net.sites)))
    off = nbiot.sector_offsets(net, images, rx.argmax(axis=1), grid)
    se = np.sqrt(np.diag(np.cov(off.T)) / 40_000)
    np.testing.assert_allclose(model.mean_m[0], off.mean(axis=0), atol=float(4 * se.max()))
    assert abs(model.mean_m[0, 1]) < 4 * se[1] and model.mean_m[0, 0] > 100.0
    np.testing.assert_allclose(model.cov_m2[0], np.cov(off.T), rtol=0.05,
                               atol=0.05 * np.cov(off.T).max())
    # with shadowing: stronger serving power, nearer the site (the classes are power quantiles)
    m8 = nbiot.coverage_model(cfg, draws=50, positions_per_draw=200)
    assert len(m8.edges_dbm) == cfg.coverage_bins - 1 and np.all(np.diff(m8.edges_dbm) > 0)
    assert np.all(np.diff(m8.mean_m[:, 0]) < 0)


def test_coverage_prior_rotates_the_sector_model_to_the_cell(cfg):
    net = nbiot.make_network(cfg)
    model = nbiot.CoverageModel(np.array([-80.0]), np.array([[300.0, 0.0], [200.0, 10.0]]),
                                np.array([np.diag([200.0**2, 100.0**2]),
                                          np.diag([120.0**2, 90.0**2])]))
    images = np.broadcast_to(net.sites, (2, *net.sites.shape))
    cell = np.array([3 * 2 + 1, 3 * 4 + 2])  # azimuths 150 and 270 deg
    mean, cov = nbiot.coverage_prior(model, net, images, cell, np.array([-90.0, -70.0]))
    a = np.radians(150.0)
    np.testing.assert_allclose(mean[0], net.sites[2] + 300.0 * np.array([np.cos(a), np.sin(a)]),
                               atol=1e-9)
    u = np.array([np.cos(a), np.sin(a)])
    np.testing.assert_allclose(cov[0], 200.0**2 * np.outer(u, u)
                               + 100.0**2 * (np.eye(2) - np.outer(u, u)), atol=1e-6)
    # 270 deg: along = -y, across (to the left) = +x; the strong class
    np.testing.assert_allclose(mean[1], net.sites[4] + np.array([10.0, -200.0]), atol=1e-9)
    np.testing.assert_allclose(cov[1], np.diag([90.0**2, 120.0**2]), atol=1e-6)


def _coverage_step(x0, P0, z, C, threshold, max_rows=np.inf):
    """One report with no RSTDs through the tracker with a coverage pseudo-measurement."""
    import jax.numpy as jnp

    from toapos.models.dynamics import constant_velocity

    h = _H[2]  # the same static h every call: one compilation
    T = 1
    mk = np.zeros((T, 2), bool)
    zeros2 = jnp.zeros((T, 2, 2))
    means, acc, rst, req = nbiot.track_with_restarts(
        jnp.asarray(x0), jnp.asarray(P0), constant_velocity(2.0, 0.1),
        jnp.broadcast_to(jnp.eye(2), (T, 2, 2)), jnp.zeros((T, 2)), (zeros2, zeros2,
                                                                    jnp.asarray(mk)),
        jnp.asarray(mk), jnp.zeros((T, 2)), jnp.full(T, 2, jnp.int32), jnp.full(3, jnp.inf),
        jnp.asarray(P0), None, jnp.inf, None, None, None, jnp.asarray(z)[None],
        jnp.asarray(C)[None], threshold, max_rows, h=h, restart_after=3)
    return np.asarray(means)[0]


def test_coverage_constraint_is_the_hand_computed_kalman_update_outside_its_region():
    """[N-54]: outside the region the step is the linear Kalman update with H = [I 0]
    (K = P H^T (H P H^T + C)^-1, computed here in NumPy); inside it the state is untouched;
    threshold 0 conditions at every report."""
    x0 = np.array([0.0, 0.0, 1.0, -2.0])
    A = np.array([[4.0, 1.0, 0.5, 0.0], [1.0, 3.0, 0.0, 0.2], [0.5, 0.0, 1.0, 0.1],
                  [0.0, 0.2, 0.1, 2.0]])
    P0 = 100.0 * A @ A.T
    C = np.array([[150.0**2, 3000.0], [3000.0, 120.0**2]])
    H = np.eye(2, 4)
    thr = 5.991  # chi2_2(0.95)
    for z, outside in ((np.array([600.0, -100.0]), True), (np.array([100.0, 50.0]), False)):
        d2 = (z - x0[:2]) @ np.linalg.solve(C, z - x0[:2])
        assert (d2 > thr) == outside
        K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + C)
        expected = x0 + K @ (z - H @ x0) if outside else x0
        np.testing.assert_allclose(_coverage_step(x0, P0, z, C, thr), expected, rtol=1e-9,
                                   atol=1e-9)
    z = np.array([100.0, 50.0])
    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + C)
    np.testing.assert_allclose(_coverage_step(x0, P0, z, C, 0.0), x0 + K @ (z - x0[:2]),
                               rtol=1e-9, atol=1e-9)
    # a report with more RSTDs than coverage_max_rows (here 0 > -1) is left alone
    np.testing.assert_allclose(_coverage_step(x0, P0, z, C, 0.0, -1.0), x0, atol=1e-12)


def _non_collinear_by_hand(net, images, cells, valid, heard, tol_deg):
    out = cells.copy()
    for i in range(len(cells)):
        if valid[i].sum() != 3:
            continue
        p = images[i, net.cell_site[cells[i]]]

        def line(q, p=p):
            u, w = p[1] - p[0], q - p[0]
            return abs(u[0] * w[1] - u[1] * w[0]) <= np.sin(np.radians(tol_deg)) * (
                np.hypot(*u) * np.hypot(*w))

        if not line(p[2]):
            continue
        seen = {net.cell_site[c] for c in cells[i, :3]}
        for j in range(3, cells.shape[1]):
            c = cells[i, j]
            s = net.cell_site[c]
            if heard[i, c] and s not in seen and not line(p[j]):
                out[i, 2], out[i, j] = cells[i, j], cells[i, 2]
                break
            seen.add(s)
    return out


def test_three_cell_reports_avoid_a_collinear_third_site(cfg):
    """[N-55] against a loop over the ranked cells, on random SINRs at random positions; a
    lattice row (sites 0, 1, 2 of the rhombus) is collinear and gets replaced."""
    net = nbiot.make_network(cfg)
    rng = np.random.default_rng(9)
    n, c = 400, len(net.cell_site)
    pos = rng.uniform(size=(n, 2)) @ net.wrap
    images = wrapped_images(pos, net.sites, net.wrap)
    sinr = rng.uniform(-25, 20, size=(n, c))
    heard = (sinr >= -13.0) & (rng.random((n, c)) < 0.8)
    want = rng.integers(3, 5, size=n)
    cells, valid = nbiot.select_cells_batch(net, sinr, heard, want, 9)
    got = nbiot.prefer_non_collinear(net, images, cells, valid, heard)
    np.testing.assert_array_equal(got, _non_collinear_by_hand(net, images, cells, valid, heard,
                                                              5.0))
    assert np.any(got != cells) and np.all(got[want == 4] == cells[want == 4])
    # a row of the lattice: sites 0, 1, 2 are collinear; site 4 (next row) is the alternative
    s = np.full(c, -30.0)
    s[[0, 3, 6, 12]] = [10.0, 9.0, 8.0, 7.0]
    h = s > -13.0
    x = net.sites[1][None] + 1.0
    im = wrapped_images(x, net.sites, net.wrap)
    assert nbiot._collinear(im[0, 0], im[0, 1], im[0, 2], 1e-6)
    cl, vl = nbiot.select_cells_batch(net, s[None], h[None], 3, 4)
    assert cl[0, :3].tolist() == [0, 3, 6]
    assert nbiot.prefer_non_collinear(net, im, cl, vl, h[None])[0, :3].tolist() == [0, 3, 12]


def test_neighbour_class_is_the_neighbours_site_and_azimuth_in_the_serving_sector_frame(cfg):
    """[N-69]: by hand -- the neighbour's site relative to the serving site, rotated into the
    serving cell's sector frame (along its azimuth, across to the left), in 10 m units, and the
    azimuth difference; the same class for the same relative layout anywhere in the lattice."""
    net = nbiot.make_network(cfg)
    images = np.broadcast_to(net.sites, (2, *net.sites.shape))
    cell = np.array([3 * 5 + 1, 3 * 5 + 1])  # site 5, azimuth 150 deg
    nb = np.array([3 * 6 + 2, 3 * 5 + 0])  # site 6 at 270 deg; the same site at 30 deg
    got = nbiot.neighbour_class(net, images, cell, nb)
    a = np.radians(150.0)
    v = net.sites[6] - net.sites[5]
    along, across = np.cos(a) * v[0] + np.sin(a) * v[1], -np.sin(a) * v[0] + np.cos(a) * v[1]
    np.testing.assert_array_equal(got[0], [round(along / 10), round(across / 10), 120])
    np.testing.assert_array_equal(got[1], [0, 0, 240])


def test_neighbour_coverage_classes_are_the_grouped_offsets(cfg):
    """[N-69] against a loop: every class of coverage_model(neighbour_min=k) is the mean and
    covariance of the offsets of exactly the positions with that power bin and neighbour
    class (recomputed here from the link budget with the model's random stream), and only
    classes with >= k positions are kept; coverage_prior takes a class when the report has it
    and the power bin's model otherwise."""
    model = nbiot.coverage_model(cfg, draws=20, positions_per_draw=200, neighbour_min=25)
    net = nbiot.make_network(cfg)
    rng = np.random.default_rng([cfg.seed, 54])
    pos = rng.uniform(size=(20, 200, 2)) @ net.wrap
    shadow = rng.normal(0.0, cfg.shadowing_db, size=(20, 1, len(net.sites)))
    rx, images = nbiot.cell_power_dbm(cfg, net, pos, shadow)
    cell, nb = rx.argmax(axis=-1), np.argsort(-rx, axis=-1)[..., 1]
    b = np.searchsorted(model.edges_dbm, rx.max(axis=-1)).ravel()
    cls = nbiot.neighbour_class(net, images, cell, nb).reshape(-1, 3)
    off = nbiot.sector_offsets(net, images, cell, pos).reshape(-1, 2)
    groups = {}
    for i in range(len(b)):
        groups.setdefault((int(b[i]), *map(int, cls[i])), []).append(i)
    kept = {k for k, v in groups.items() if len(v) >= 25}
    assert set(model.neighbour) == kept and len(kept) > 3
    for k in kept:
        np.testing.assert_allclose(model.neighbour[k][0], off[groups[k]].mean(axis=0))
        np.testing.assert_allclose(model.neighbour[k][1], np.cov(off[groups[k]].T))
    # the prior: a report of a kept class gets it, one of a missing class its bin's model
    i_kept = groups[next(iter(kept))][0]
    i_miss = next(v[0] for k, v in groups.items() if k not in kept)
    idx = np.array([i_kept, i_miss])
    flat = (lambda a: a.reshape(-1, *a.shape[2:])[idx])  # noqa: E731
    mean, cov = nbiot.coverage_prior(model, net, flat(images), flat(cell),
                                     flat(rx.max(axis=-1)), flat(nb))
    plain = dataclasses.replace(model, neighbour=None)
    m0, c0 = nbiot.coverage_prior(plain, net, flat(images), flat(cell), flat(rx.max(axis=-1)))
    np.testing.assert_allclose(mean[1], m0[1])
    np.testing.assert_allclose(cov[1], c0[1])
    k = (int(b[i_kept]), *map(int, cls[i_kept]))
    back = nbiot.sector_offsets(net, flat(images)[:1], flat(cell)[:1], mean[:1])[0]
    np.testing.assert_allclose(back, model.neighbour[k][0], atol=1e-9)
