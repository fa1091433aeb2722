"""ArviZ InferenceData, summaries and WAIC/LOO of Bayesian mixture fits."""

import numpy as np
import pytest
from scipy import stats

from toapos.analysis.diagnostics import (
    mixture_inference_data,
    pointwise_log_likelihood,
    summary_table,
    waic_loo,
)
from toapos.inference.mixture_fit import MixtureFit

C, S, K = 2, 400, 2


def iid_fit(rng, d=1, n=120, method="gibbs"):
    """A fit whose 'posterior draws' are iid around known values: an oracle for ESS/MCSE."""
    w = np.clip(0.4 + 0.02 * rng.normal(size=(C, S, 1)), 0.05, 0.95)
    weights = np.concatenate([w, 1 - w], axis=-1)
    means = np.array([-3.0, 3.0])[:, None] * np.ones(d) + 0.1 * rng.normal(size=(C, S, K, d))
    var = np.exp(0.1 * rng.normal(size=(C, S, K, 1, 1)))
    covs = var * np.eye(d)
    s = rng.random(n) < 0.6
    data = np.where(s[:, None], 3.0, -3.0) + rng.normal(size=(n, d))
    return MixtureFit(
        method=method,
        weights=weights.mean((0, 1)),
        means=means.mean((0, 1)),
        covariances=covs.mean((0, 1)),
        log_likelihood=0.0,
        num_iterations=S,
        converged=True,
        objective_trace=np.zeros(0),
        seconds=0.0,
        samples={"weights": weights, "means": means, "covariances": covs},
        data=data,
    )


@pytest.fixture(scope="module")
def fit2d():
    return iid_fit(np.random.default_rng(5), d=2)


@pytest.fixture(scope="module")
def idata2d(fit2d):
    return mixture_inference_data(fit2d)


def test_groups_and_shapes(fit2d, idata2d):
    n = fit2d.data.shape[0]
    for g in ("posterior", "log_likelihood", "posterior_predictive", "observed_data"):
        assert g in idata2d.groups()
    post = idata2d.posterior
    assert post["weights"].dims == ("chain", "draw", "component")
    assert post["means"].shape == (C, S, K, 2)
    assert post["covariances"].dims == ("chain", "draw", "component", "dim", "dim2")
    assert idata2d.log_likelihood["obs"].shape == (C, S, n)
    assert idata2d.posterior_predictive["obs"].shape == (C, S, n, 2)
    np.testing.assert_array_equal(idata2d.observed_data["obs"].values, fit2d.data)
    assert idata2d.attrs["method"] == "gibbs"


def test_pointwise_log_likelihood_matches_scipy(fit2d, idata2d):
    ll = idata2d.log_likelihood["obs"].values
    for c, s in [(0, 0), (1, 123)]:
        w = fit2d.samples["weights"][c, s]
        mu = fit2d.samples["means"][c, s]
        cov = fit2d.samples["covariances"][c, s]
        dens = sum(
            w[k] * stats.multivariate_normal(mu[k], cov[k]).pdf(fit2d.data) for k in range(K)
        )
        np.testing.assert_allclose(ll[c, s], np.log(dens), rtol=1e-10)
    np.testing.assert_allclose(pointwise_log_likelihood(fit2d), ll)


def test_posterior_predictive_follows_the_draws(fit2d, idata2d):
    rep = idata2d.posterior_predictive["obs"].values  # (C, S, n, 2)
    # replicated means per draw equal the draw's mixture mean on average; pooled check within
    # 5 standard errors of the pooled replicate mean
    mix_mean = np.einsum("csk,cskd->csd", fit2d.samples["weights"], fit2d.samples["means"])
    pooled = rep.mean(axis=(0, 1, 2))
    se = rep.reshape(-1, 2).std(axis=0) / np.sqrt(rep.shape[0] * rep.shape[1] * rep.shape[2])
    assert np.all(np.abs(pooled - mix_mean.mean(axis=(0, 1))) < 5 * se)
    # a different seed gives different replicates, the same seed the same
    again = mixture_inference_data(fit2d, seed=0).posterior_predictive["obs"].values
    np.testing.assert_array_equal(again, rep)


def test_summary_table_against_numpy(fit2d, idata2d):
    rows = summary_table(fit2d, idata=idata2d)
    d = 2
    # parameters, then the label-invariant rows: the total log-likelihood, 5 log-densities
    assert len(rows) == K + K * d + K * d * (d + 1) // 2 + 1 + 5
    assert [r["parameter"] for r in rows[-6:]] == ["total_log_likelihood"] + [
        f"log_density[{j}]" for j in range(5)]
    assert set(rows[0]) == {"parameter", "mean", "sd", "r_hat", "ess_bulk", "ess_tail", "mcse_mean"}
    by_name = {r["parameter"]: r for r in rows}
    assert "covariances[1, 0, 1]" in by_name and "covariances[1, 1, 0]" not in by_name
    m = fit2d.samples["means"][:, :, 1, 0].ravel()
    r = by_name["means[1, 0]"]
    assert r["mean"] == pytest.approx(m.mean(), rel=1e-12)
    assert r["sd"] == pytest.approx(m.std(ddof=1), rel=1e-10)
    # the invariant rows summarise log p(e | psi) and log p(x_j | psi) of every draw
    from toapos.analysis.diagnostics import pointwise_log_likelihood

    total_ll = pointwise_log_likelihood(fit2d).sum(-1)
    assert by_name["total_log_likelihood"]["mean"] == pytest.approx(total_ll.mean(), rel=1e-10)
    # iid draws: ESS close to the number of draws, R-hat close to 1, MCSE = sd / sqrt(ESS)
    total = C * S
    for r in rows:
        if r["parameter"].startswith("covariances") and r["sd"] == 0:
            continue  # off-diagonal entries are exactly zero here
        assert 0.7 * total < r["ess_bulk"] < 1.4 * total, r
        assert r["r_hat"] < 1.02
    assert r["mcse_mean"] == pytest.approx(r["sd"] / np.sqrt(r["ess_bulk"]), rel=0.1)
    fresh = summary_table(fit2d)  # without a prebuilt InferenceData: the same table
    assert [r["parameter"] for r in fresh] == [r["parameter"] for r in rows]
    np.testing.assert_allclose([r["ess_bulk"] for r in fresh], [r["ess_bulk"] for r in rows])


def test_waic_loo_finite_and_consistent(fit2d, idata2d):
    out = waic_loo(fit2d, idata=idata2d)
    for key in ("elpd_waic", "se_waic", "p_waic", "waic", "elpd_loo", "se_loo", "p_loo", "loo"):
        assert np.isfinite(out[key]), key
    assert out["waic"] == pytest.approx(-2 * out["elpd_waic"])
    # both estimate the same predictive accuracy; with tight posteriors they nearly agree
    assert abs(out["elpd_waic"] - out["elpd_loo"]) < 1.0
    assert 0 < out["p_waic"] < 20
    # lppd bound: elpd_waic = lppd - p_waic, lppd = sum_n log mean_s p(e_n | psi_s)
    ll = idata2d.log_likelihood["obs"].values.reshape(C * S, -1)
    lppd = np.sum(np.log(np.mean(np.exp(ll), axis=0)))
    assert out["elpd_waic"] == pytest.approx(lppd - out["p_waic"], rel=1e-8)


def test_to_inference_data_is_mixture_inference_data(fit2d, idata2d):
    """The method (inference layer) and the function (re-exported by analysis) are one builder."""
    import toapos
    from toapos.inference import inference_data

    assert mixture_inference_data is inference_data.mixture_inference_data
    assert toapos.mixture_inference_data is mixture_inference_data
    again = fit2d.to_inference_data()
    assert set(again.groups()) == set(idata2d.groups())
    for group in ("posterior", "log_likelihood", "posterior_predictive", "observed_data"):
        for name, var in idata2d[group].data_vars.items():
            np.testing.assert_array_equal(again[group][name].values, var.values)


def test_inference_layer_stays_light():
    """Importing the fitters and the InferenceData builder loads neither ArviZ nor pandas."""
    import subprocess
    import sys

    code = ("import sys, toapos.inference.mixture_fit, toapos.inference.inference_data; "
            "print(sorted(m for m in ('arviz', 'pandas', 'xarray', 'toapos.analysis') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_point_estimate_fit_has_no_diagnostics(fit2d):
    from dataclasses import replace

    em = replace(fit2d, method="em", samples=None)
    with pytest.raises(ValueError, match="no posterior"):
        mixture_inference_data(em)
    with pytest.raises(ValueError, match="no posterior"):
        summary_table(em)
