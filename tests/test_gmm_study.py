"""``toapos study mixtures``: the Table 6.2 metric, label alignment, the Fisher floor, the signed
multi-start [S-1, S-2] against the literal start, the stalled-run detector [S-3], end to end."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.analysis.studies import mixtures as g
from toapos.inference import em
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
    # the thesis's table satisfies the same identity, to its rounding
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


def test_signed_start_reaches_both_signs_and_the_literal_start_does_not():
    x, _ = g.simulate(jax.random.PRNGKey(0), g.SCENARIOS[1], 1, 1000)
    x = x[0]
    keys = jax.random.split(jax.random.PRNGKey(1), 400)
    signed = jax.vmap(lambda k: g.signed_random_start(k, x, 2))(keys)
    literal = jax.vmap(lambda k: em.init_thesis_random(k, x, 2))(keys)
    bound = np.max(np.abs(np.asarray(x)), axis=0)
    m = np.asarray(signed.means)
    assert np.all(np.abs(m) <= bound)
    # u ~ U(-1, 1): each sign in about half of the draws (binomial, 400 x 2 per dimension)
    frac_neg = np.mean(m < 0, axis=(0, 1))
    assert np.all(np.abs(frac_neg - 0.5) < 4 * np.sqrt(0.25 / 800))
    # the literal start never puts a mean at negative e_1 (max x_1 > 0 here), where
    # mu^(2) = (-2, 1) lies
    assert np.all(np.asarray(literal.means)[..., 0] >= 0)
    np.testing.assert_allclose(signed.covariances[0, 1], np.max(np.abs(np.asarray(x))) * np.eye(2))
    np.testing.assert_allclose(signed.weights, 0.5)


def test_stalled_flags_the_merged_saddle_only():
    truth = g.SCENARIOS[1]
    pooled = jnp.mean(truth.means, axis=0)
    merged = MixtureParams(jnp.array([[0.44, 0.56]]), jnp.stack([pooled + 0.1, pooled - 0.1])[None],
                           truth.covariances[None] * 3)
    good = jax.tree.map(lambda a: a[None], truth)
    assert g.stalled(merged, truth, 0.5).tolist() == [True]
    assert g.stalled(good, truth, 0.5).tolist() == [False]


def _batch(cfg, method, runs=30, seed=5):
    xs, _ = g.simulate(jax.random.PRNGKey(11), g.SCENARIOS[1], runs, 1000)
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    params, _ = g._make_batch_fns(cfg)[method](keys, xs)
    return xs, keys, params


def test_best_of_starts_is_the_best_of_the_single_runs():
    """The kept EM fit has the highest final log-likelihood of its starts, each rerun alone."""
    cfg = g.StudyConfig(num_starts=3)
    xs, keys, params = _batch(cfg, "em", runs=4)

    @jax.jit
    def singles(key, x):  # each start alone, as an ordinary EM run
        reg = em.default_reg_covar(x, cfg.reg_covar_scale)
        return jax.vmap(lambda k: em.run_em(x, g.signed_random_start(k, x, 2),
                                            max_iter=cfg.max_iter, tol=cfg.tol,
                                            reg_covar=reg).objective)(jax.random.split(key, 3))

    for i in range(4):
        kept = em.log_likelihood(jax.tree.map(lambda a, i=i: a[i], params), xs[i])
        assert float(kept) == pytest.approx(float(jnp.max(singles(keys[i], xs[i]))), abs=1e-8)


@pytest.mark.slow
def test_signed_multi_start_removes_the_stalls_of_the_literal_start():
    """Scenario 1, 30 data sets: the literal single start [A-27] stalls at the merged saddle in
    about a quarter of them (P(no stall in 30) = 0.76^30 < 3e-4); four signed starts leave none
    (P(any) ~ 30 x 1.5e-4), and a single stall would add ~14 / 30 to the mean total error."""
    truth = g.SCENARIOS[1]
    for method in ("em", "qb"):
        _, _, lit = _batch(g.StudyConfig(start="thesis", num_starts=1), method)
        _, _, new = _batch(g.StudyConfig(), method)
        lit, new = g.align_to_truth(lit, truth), g.align_to_truth(new, truth)
        assert g.stalled(lit, truth, 0.5).mean() > 0.05
        assert not g.stalled(new, truth, 0.5).any()
        assert g.group_squared_errors(new, truth)["total"].mean() < 0.1


def test_config_rejects_bad_settings():
    for bad in (dict(start="both"), dict(num_starts=0), dict(methods=("em", "x")),
                dict(gibbs_burnin=100), dict(size=5)):
        with pytest.raises(ValueError, match=next(iter(bad)).split("_")[0]):
            g.StudyConfig(**bad).check()


@pytest.mark.slow
def test_gibbs_best_chain_removes_the_stalls():
    """Scenario 1, 40 data sets: a single Algorithm-6 chain from a prior draw fails in about a
    third of them (total squared error above the study's failed limit, 10 x the floor's 0.025;
    14 of 40 here, with weights as far off as 0.17 / 0.83 but their means apart, so the saddle
    test alone does not see them); the best of 8 chains fails in none."""
    truth = g.SCENARIOS[1]
    _, _, one = _batch(g.StudyConfig(gibbs_chains=1), "gibbs", runs=40)
    _, _, best = _batch(g.StudyConfig(), "gibbs", runs=40)
    one, best = g.align_to_truth(one, truth), g.align_to_truth(best, truth)
    limit = 10 * 0.025
    assert np.mean(g.group_squared_errors(one, truth)["total"] > limit) > 0.1  # ~1/3 expected
    assert not g.stalled(best, truth, 0.5).any()
    total = g.group_squared_errors(best, truth)["total"]
    assert np.all(total <= limit) and total.mean() < 0.2


@pytest.mark.slow
def test_study_end_to_end_via_cli(tmp_path):
    from toapos.cli import main

    out = tmp_path / "study"
    assert main(["study", "mixtures", "--runs", "4", "--size", "150", "--fisher-samples",
                 "5000", "--out", str(out), "--quiet"]) == 0
    for name in ("report.md", "table_6_2.csv", "shares.csv", "config.json", "errors_per_run.csv",
                 "figures/fig_6_2_scenarios.png", "figures/fig_6_3_trajectories.png",
                 "figures/fig_6_4_objectives.png"):
        assert (out / name).exists(), name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["runs"] == 4 and cfg["tol"] == pytest.approx(np.exp(-6))
    assert cfg["start"] == "signed" and cfg["num_starts"] == 4 and "S-1" in str(cfg)
    text = (out / "report.md").read_text()
    assert "thesis EM [A-30]" in text and "floor" in text and "stalled" in text
    assert "driven by" in text


def _synthetic_result(tmp_rng):
    """A MixturesResult built by hand: known per-run errors with one stalled EM run in scenario 1
    (the write contract does not need a single fit)."""
    cfg = g.StudyConfig(runs=6, size=40, methods=("em", "qb"))
    scen = g._scenarios(cfg)
    errors, stall, floors, examples = {}, {}, {}, {}
    for s, truth in scen.items():
        include_pi = s != 3
        floors[s] = {grp: 0.001 * (i + 1) for i, grp in enumerate(g.GROUPS)}
        floors[s]["total"] = sum(v for k, v in floors[s].items() if k != "total")
        floors[s]["condition"] = 10.0
        xs, labels = g.simulate(jax.random.PRNGKey(s), truth, 1, cfg.size)
        examples[s] = (np.asarray(xs[0]), np.asarray(labels[0]))
        for mi, m in enumerate(cfg.methods):
            est = g.align_to_truth(_noisy(truth, tmp_rng, runs=cfg.runs, scale=0.1 + 0.1 * mi),
                                   truth)
            if s == 1 and m == "em":  # run 2 at the merged saddle
                pooled = jnp.mean(truth.means, axis=0)
                est = est._replace(means=est.means.at[2].set(jnp.stack([pooled, pooled + 0.1])))
            errors[(s, m)] = g.group_squared_errors(est, truth, include_pi=include_pi)
            errors[(s, m, "all")] = g.group_squared_errors(est, truth, include_pi=include_pi,
                                                           cov_entries="all")
            if s == 1:
                stall[(s, m)] = g.stalled(est, truth, cfg.stall_separation)
    table = g._table(errors, floors, cfg.methods)
    shares = g._shares(errors, floors, stall, cfg.methods)
    it = cfg.max_iter + 1
    means = np.broadcast_to(np.asarray(scen[1].means), (it, 2, 2))
    obj = np.linspace(-3000.0, -2000.0, it)
    tr = {"em": means, "qb": means, "gibbs": means[:50], "em_objective": obj,
          "qb_objective": obj + 1.0, "em_stop": 20, "qb_stop": 30}
    return g.MixturesResult(cfg, table, shares, errors, floors, {"fit": 1.0}, examples, tr)


def test_write_reports_the_per_run_errors_it_was_given(tmp_path, check_png):
    """The written table is the per-run errors' mean / median (recomputed with pandas from
    errors_per_run.csv), the stalled share counts the one saddle run, and the report's headline
    rows carry those numbers and their assumption tags."""
    import pandas as pd

    result = _synthetic_result(np.random.default_rng(3))
    path = g.write(result, tmp_path)
    per_run = pd.read_csv(tmp_path / "errors_per_run.csv")
    table = pd.read_csv(tmp_path / "table_6_2.csv")
    assert len(per_run) == 3 * 2 * result.config.runs
    for (s, m), grp in per_run.groupby(["scenario", "method"]):
        for name in ("mu1", "Sigma2", "total"):
            row = table[(table.scenario == s) & (table.group == name)].iloc[0]
            assert row[m] == pytest.approx(grp[name].mean(), rel=1e-9)
            assert row[f"{m}_median"] == pytest.approx(grp[name].median(), rel=1e-9)
            se = grp[name].std(ddof=1) / np.sqrt(len(grp))
            assert row[f"{m}_se"] == pytest.approx(se, rel=1e-9)
    # the thesis's columns beside ours: the reading swaps the two last printed ones
    r1 = table[(table.scenario == 1) & (table.group == "total")].iloc[0]
    assert r1.thesis_em_a30 == r1.thesis_gibbs_printed == g.THESIS_TABLE_6_2[1]["total"][1]
    shares = pd.read_csv(tmp_path / "shares.csv").set_index(["scenario", "method"])
    assert shares.loc[(1, "em"), "stalled_share"] == pytest.approx(1 / 6)
    assert shares.loc[(1, "qb"), "stalled_share"] == 0.0
    assert np.isnan(shares.loc[(2, "em"), "stalled_share"])
    limit = 10.0 * result.floors[2]["total"]
    s2 = per_run[(per_run.scenario == 2) & (per_run.method == "qb")]
    assert shares.loc[(2, "qb"), "failed_share"] == pytest.approx(np.mean(s2.total > limit))
    text = path.read_text()
    em1 = per_run[(per_run.scenario == 1) & (per_run.method == "em")].total
    assert f"{em1.mean():.4f} / {em1.median():.4f}" in text
    assert "scenario 1, stalled share, EM | 16.7%" in text
    for tag in ("[S-1]", "[S-2]", "[S-3]", "[A-30]", "[A-28]"):
        assert tag in text
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["runs"] == 6 and cfg["methods"] == ["em", "qb"]
    assert cfg["fisher_condition"] == {"1": 10.0, "2": 10.0, "3": 10.0}
    for name in ("fig_6_2_scenarios", "fig_6_3_trajectories", "fig_6_4_objectives"):
        check_png(tmp_path / "figures" / f"{name}.png")
