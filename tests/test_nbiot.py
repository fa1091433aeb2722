"""The NB-IoT study's system level (SPEC.md 5.5-5.8) against brute force and exact cases."""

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


def test_report_is_exact_with_zero_errors_and_has_the_common_reference_covariance(cfg):
    net = nbiot.make_network(cfg)
    rng = np.random.default_rng(0)
    pos = np.array([400.0, 300.0])
    sinr, images = nbiot.cell_sinr(cfg, net, pos[None], np.zeros(len(net.sites)))
    cells = nbiot.select_cells(net, sinr[0], 4, cfg.detect_sinr_db)
    table = np.zeros((len(cfg.snr_grid_db), 5))
    sigma = np.linspace(10, 30, len(cfg.snr_grid_db))
    y, st, ref, mask, cov = nbiot._report(cfg, net, table, sigma, rng, pos, sinr[0], images[0],
                                          cells, 6)
    site = images[0][net.cell_site[cells]]
    r = np.linalg.norm(site - pos, axis=1)
    np.testing.assert_allclose(y[:3], r[1:] - r[0], atol=1e-9)
    assert mask.tolist() == [True] * 3 + [False] * 3
    s = sigma[nbiot._table_index(cfg, sinr[0][cells])]
    np.testing.assert_allclose(cov[:3, :3], np.diag(s[1:] ** 2) + s[0] ** 2)
    np.testing.assert_allclose(cov[3:, 3:], np.eye(3))


@pytest.fixture(scope="module")
def small(cfg):
    return dataclasses.replace(cfg, runs=2, static_positions_per_run=5, static_cells=(4,),
                               speeds_kmh=(10.0,), duration_s=48.0, gate_after_s=12.0,
                               channels=("EPA",))


def test_error_free_links_give_exact_static_fixes(small):
    zero = {"EPA": np.zeros((len(small.snr_grid_db), 3))}
    e = nbiot.static_errors(small, zero)[("EPA", 4)]
    assert e["converged"].all() and e["errors"].max() < 0.01


def test_error_free_rstd_tracks_converge(small):
    zero = {"EPA": np.zeros((len(small.snr_grid_db), 3))}
    dyn = nbiot.dynamic_errors(small, zero, cases=(nbiot.CASES[2],))
    d = dyn[("EPA", 3, 10.0)]
    # noise-free RSTDs of 6 cells: the EKF started at the serving site ends within metres
    assert np.all(d["errors"][:, -2:] < 5.0)
    assert d["budget"] == pytest.approx([75.0, 75.0])


@pytest.mark.slow
def test_quick_study_end_to_end(tmp_path):
    from toapos.cli import main

    assert main(["study", "nbiot", "--quick", "--quiet", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "report.md").read_text()
    assert "Table 4.3" in text and (tmp_path / "figures" / "nbiot_static_cdf.png").exists()
