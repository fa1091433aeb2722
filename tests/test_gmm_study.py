"""The Table 6.2 metric (SPEC 7.7), label alignment, the Fisher floor, and the study end to end."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.analysis.studies import mixtures as g
from toapos.models.mixture import MixtureParams


def _noisy(truth, rng, runs=50, scale=0.3):
    return MixtureParams(
        jnp.clip(truth.weights + scale * 0.1 * rng.normal(size=(runs, 2)), 0.01, 0.99),
        truth.means + scale * rng.normal(size=(runs, 2, 2)),
        truth.covariances + scale * 0.1 * np.eye(2) * rng.random((runs, 2, 1, 1)),
    )


def test_total_equals_sum_of_groups_and_hand_values():
    rng = np.random.default_rng(0)
    for s, truth in g.SCENARIOS.items():
        est = g.align_to_truth(_noisy(truth, rng), truth)
        for cov in ("unique", "all"):
            e = g.group_squared_errors(est, truth, include_pi=s != 3, cov_entries=cov)
            parts = sum(v for k, v in e.items() if k != "total")
            np.testing.assert_allclose(e["total"], parts, rtol=1e-12)
            assert ("pi1" in e) == (s != 3)
    # one estimate by hand
    truth = g.SCENARIOS[1]
    est = MixtureParams(jnp.array([[0.6, 0.4]]), truth.means[None] + 0.1,
                        truth.covariances[None] + jnp.array([[[0.0, 0.2], [0.2, 0.0]]]))
    e = g.group_squared_errors(est, truth)
    assert e["mu1"][0] == pytest.approx(0.02) and e["pi1"][0] == pytest.approx(0.01)
    assert e["Sigma1"][0] == pytest.approx(0.04)  # one off-diagonal entry of the 3 unique ones
    e4 = g.group_squared_errors(est, truth, cov_entries="all")
    assert e4["Sigma1"][0] == pytest.approx(0.08)  # counted twice among the 4 entries
    # the thesis's table satisfies the same identity (SPEC 7.7), to its rounding
    for rows in g.THESIS_TABLE_6_2.values():
        for col in range(3):
            parts = sum(v[col] for k, v in rows.items() if k != "total")
            assert parts == pytest.approx(rows["total"][col], abs=2e-4)


def test_align_to_truth_undoes_label_swaps():
    rng = np.random.default_rng(1)
    truth = g.SCENARIOS[1]
    est = _noisy(truth, rng, runs=20, scale=0.1)
    swap = rng.random(20) < 0.5
    sw = lambda a: jnp.where(swap.reshape((-1,) + (1,) * (a.ndim - 1)), a[:, ::-1], a)
    swapped = MixtureParams(*(sw(a) for a in est))
    back = g.align_to_truth(swapped, truth)
    for a, b in zip(back, est, strict=True):
        np.testing.assert_allclose(a, b)


def test_fisher_floor_matches_complete_data_when_separated():
    """Far-apart components: the floor is the complete-data variance of each estimator."""
    truth = MixtureParams(jnp.array([0.3, 0.7]), jnp.array([[0.0, 0.0], [60.0, 60.0]]),
                          jnp.array([[[1.0, 0.3], [0.3, 0.5]], [[2.0, 0.0], [0.0, 1.0]]]))
    n = 1000
    f = g.fisher_floor(jax.random.PRNGKey(0), truth, n, 40_000)
    w, c = np.asarray(truth.weights), np.asarray(truth.covariances)
    assert f["mu1"] == pytest.approx(np.trace(c[0]) / (n * w[0]), rel=0.05)
    assert f["pi1"] == pytest.approx(w[0] * w[1] / n, rel=0.05)
    var_vech = lambda s: 2 * s[0, 0] ** 2 + (s[0, 0] * s[1, 1] + s[0, 1] ** 2) + 2 * s[1, 1] ** 2
    assert f["Sigma2"] == pytest.approx(var_vech(c[1]) / (n * w[1]), rel=0.08)
    assert f["total"] == pytest.approx(sum(f[k] for k in ("mu1", "mu2", "Sigma1", "Sigma2",
                                                           "pi1")))
    # scenario 3 (identical components): singular information, no floor
    f3 = g.fisher_floor(jax.random.PRNGKey(0), g.SCENARIOS[3], n, 40_000, include_pi=False)
    assert np.isnan(f3["mu1"]) and f3["condition"] == float("inf")


@pytest.mark.slow
def test_em_from_truth_attains_the_floor():
    from toapos.inference import em

    truth = g.SCENARIOS[1]
    xs, _ = g.simulate(jax.random.PRNGKey(3), truth, 400, 1000)
    fit = jax.jit(jax.vmap(lambda x: em.run_em(x, truth, max_iter=500, tol=1e-10).params))
    e = g.group_squared_errors(g.align_to_truth(fit(xs), truth), truth)
    f = g.fisher_floor(jax.random.PRNGKey(0), truth, 1000, 200_000)
    for grp in ("mu1", "mu2", "Sigma1", "Sigma2", "pi1", "total"):
        se = e[grp].std() / np.sqrt(len(e[grp]))
        assert abs(e[grp].mean() - f[grp]) < 4 * se + 0.02 * f[grp]


@pytest.mark.slow
def test_study_end_to_end_via_cli(tmp_path):
    from toapos.cli import main

    out = tmp_path / "study"
    assert main(["study", "mixtures", "--runs", "4", "--size", "150", "--fisher-samples",
                 "5000", "--out", str(out), "--quiet"]) == 0
    for name in ("report.md", "table_6_2.csv", "config.json", "errors_per_run.csv",
                 "figures/fig_6_2_scenarios.png", "figures/fig_6_3_trajectories.png",
                 "figures/fig_6_4_objectives.png"):
        assert (out / name).exists(), name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["runs"] == 4 and "nit" in cfg and cfg["tol"] == pytest.approx(np.exp(-6))
    text = (out / "report.md").read_text()
    assert "A-30" in text and "floor" in text
