"""The Chapter 5 study: geometry constraints, handover resolution, the symmetric start [S-4]
against the disc start, the alpha rule of (5.24), the checks of the thesis's statements, run and
write."""

import dataclasses
import json

import numpy as np
import pytest

from toapos.analysis.studies import two_bs as st
from toapos.models.geometry import hex_sites

CFG = st.TwoBSConfig(runs=24, num_steps=60, seed=3)


@pytest.fixture(scope="module")
def results():
    disc = st.run_two_bs(dataclasses.replace(CFG, init="disc"))
    sym = st.run_two_bs(CFG)
    return disc, sym


def test_sites_and_trajectory_meet_table_83():
    names, sites = st.site_positions()
    # same 7 points as hex_sites(1, 1500), up to order (1299 ~ 1500 sqrt(3)/2)
    hexes = hex_sites(1, 1500.0)
    d = np.linalg.norm(sites[:, None] - hexes[None], axis=-1)
    assert np.all(d.min(axis=1) < 1.0)
    t, truth, vel = st.flower_trajectory(st.TwoBSConfig())
    np.testing.assert_allclose(truth[0], [600.0, 0.0], atol=1e-9)
    pairs = st.select_pairs(truth, sites)
    bs = {n: i for i, n in enumerate(names)}
    assert np.all(pairs["serving"][:19] == bs["BS5"])
    assert np.all(pairs["neighbour"][:18] == bs["BS1"]) and pairs["neighbour"][18] == bs["BS2"]
    assert np.flatnonzero(pairs["pair_changed"])[0] == 18 and t[18] == 19.0
    np.testing.assert_allclose(truth[17], [690.0, 390.0], atol=8.0)  # thesis (690, 390)
    # velocities are the derivative of the positions
    np.testing.assert_allclose(np.gradient(truth, t, axis=0)[1:-1], vel[1:-1], rtol=0.02, atol=0.3)


def test_select_pairs_role_swap():
    sites = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 3000.0]])
    path = np.array([[400.0, 10.0], [450.0, 10.0], [550.0, 10.0], [600.0, 500.0], [700, 1800]])
    p = st.select_pairs(path, sites)
    np.testing.assert_array_equal(p["role_swap"], [False, False, True, False, False])
    np.testing.assert_array_equal(p["pair_changed"], [False, False, False, False, True])


def test_weights_equal_then_collapse_and_handover_resolves(results):
    disc, sym = results
    c = st.checks(sym)
    # mirror-symmetric start: weights exactly 1/2 until the first pair change, then collapse
    assert c["weights_before_first_change_max_abs_dev_from_half_median_run"] < 1e-6
    assert c["fraction_runs_collapsed_at_first_change"] > 0.95
    # the handover resolves the ambiguity: selected mode = truth on the first segment after it
    seg = slice(18, 30)
    agree = sym["selected_modes"][:, seg] == sym["true_modes"][seg][None]
    assert np.mean(agree.all(axis=1)) > 0.9
    # the selected estimate is then close to the truth, far closer than the shadow (~780 m away)
    assert np.median(sym["err_sel"][:, 18]) < 60.0
    # before the change the MMSE estimate sits between both solutions: about half the separation
    half_sep = np.abs(sym["local_y"][17])
    assert abs(np.sqrt(np.mean(sym["err_mmse"][:, 17] ** 2)) - half_sep) < 0.25 * half_sep
    assert np.all(np.isfinite(disc["err_mmse"])) and np.all(np.isfinite(sym["err_sel"]))


def _alpha_oracle(local_y, pair_changed, close):
    """Plain-Python [A-15] on positions, as (5.24) is written: 1/2 from the start and from every
    step where truth and mirror image (2 |local y| apart) are closer than ``close``, until the
    next change of the BS pair."""
    alive, out = True, []
    for t, (y, changed) in enumerate(zip(local_y, pair_changed, strict=True)):
        alive = t == 0 or 2 * abs(y) < close or (alive and not changed)
        out.append(0.5 if alive else 1.0)
    return np.array(out)


def test_crlb_and_bound(results):
    disc, sym = results
    c = st.checks(sym)
    assert c["fraction_crlb_below_80m_away_from_collinear"] == 1.0
    assert np.isfinite(sym["pm_bound"]).all()
    assert CFG.close_speed is None  # positions only by default, as (5.24) is written
    expected = _alpha_oracle(sym["local_y"], sym["pair_changed"], CFG.close_factor * CFG.sigma_dl)
    np.testing.assert_array_equal(sym["alpha"], expected)
    # the flower re-arms the ambiguity at the petal minimum on the BS5-BS2 baseline (t = 36 s)
    assert sym["alpha"][35] == 0.5 and sym["alpha"][20] == 1.0
    # the velocity test (an option): the crossing at speed does not re-arm it
    # CFG's 24 runs: the number of runs is an array shape and close_speed a traced value, so
    # this is the fixture's compiled program (6 runs compiled one of their own)
    vel = st.run_two_bs(dataclasses.replace(CFG, close_speed=2.0))
    np.testing.assert_array_equal(vel["alpha"][:18], 0.5)
    np.testing.assert_array_equal(vel["alpha"][18:], 1.0)
    # three studies on one route: the bound and the noise-free solutions compiled once each
    # (they were a new jit(vmap(lambda)) per call)
    assert st._crlb_along._cache_size() == 1 and st._noise_free_solutions._cache_size() == 1


def test_disc_start_commits_the_bank_before_the_first_pair_change(results):
    disc, sym = results
    d, s = st.checks(disc), st.checks(sym)
    # the 50 m disc with P0 sd 10 m: the median run's best weight leaves 1/2 long before t = 19 s
    assert d["weights_before_first_change_max_abs_dev_from_half_median_run"] > 0.4
    assert s["weights_before_first_change_max_abs_dev_from_half_median_run"] < 1e-6


def test_run_and_write_outputs(tmp_path, check_png):
    # CFG's 24 runs: every variant but the Gauss one (its own pseudo method, static) reuses
    # the fixture's program
    result = st.run(CFG)
    labels = [lab for lab, _, _ in result.variants]
    assert "init disc" in labels and any("velocity" in lab for lab in labels)
    path = st.write(result, tmp_path)
    text = path.read_text()
    assert "Checks of the thesis's statements" in text and "init closest-bs" in text
    assert "S-4" in text
    assert "driven by" in text
    for name in ("trajectory", "crlb", "weights", "rmse", "scatter", "cdf"):
        check_png(tmp_path / "figures" / f"two_bs_{name}.png")
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["config"]["runs"] == CFG.runs == 24 and "dt" in cfg["not_from_thesis"]
    assert cfg["config"]["init"] == "closest-bs" and cfg["config"]["close_speed"] is None
    summ = json.loads((tmp_path / "summary.json").read_text())
    assert summ["main"]["first_pair_change_s"] == 19.0


def test_config_rejects_bad_settings():
    for bad in (dict(init="middle"), dict(close_speed=-1.0), dict(pseudo="ekf"),
                dict(stay=1.5)):
        with pytest.raises(ValueError, match=next(iter(bad)).split("_")[0]):
            st.study_inputs(dataclasses.replace(CFG, **bad))


@pytest.mark.slow
def test_measured_targets_at_200_runs():
    """Issue 10's targets at the defaults: mean RMSE / PM <= 2, 95 % selected error <= 100 m."""
    c = st.checks(st.run_two_bs(st.TwoBSConfig(runs=200)))
    assert c["rmse_over_pm_mean"] <= 2.0
    assert c["err95_selected_m"] <= 100.0
