"""Model selection: J(k), AIC, BIC (6.32)-(6.33) against hand-computed values; best k."""

import math

import numpy as np
import pytest

from toapos.inference.mixture_fit import fit_record, num_parameters
from toapos.inference.selection import information_criteria, select_components

# shared with tests/test_fit_cli.py: one 1-D data shape, so the jitted fitters compile once
N = 200


def bimodal(seed=0):
    rng = np.random.default_rng(seed)
    return np.r_[rng.normal(0.0, 1.0, N // 2), rng.normal(8.0, 1.5, N - N // 2)]


def test_num_parameters_by_hand():
    assert num_parameters(2, 2) == 11  # the thesis's J(2) for the 2-D study
    assert [num_parameters(k, 1) for k in (1, 2, 3, 10)] == [2, 5, 8, 29]  # 3k - 1
    assert num_parameters(3, 3) == 3 * 9 + 2  # 3 means + 6 covariance entries each, 2 weights


def test_information_criteria_by_hand():
    ic = information_criteria(-1234.5, 3, 1, 500)
    assert ic["num_parameters"] == 8
    assert ic["aic"] == pytest.approx(2469.0 + 16.0)
    assert ic["bic"] == pytest.approx(2469.0 + 8 * math.log(500))


def test_select_em_picks_two_components():
    x = bimodal()
    sel = select_components(x, 2, method="em", seed=0)
    assert [r["num_components"] for r in sel.criteria] == [1, 2]
    for r, fit in zip(sel.criteria, sel.fits, strict=True):
        assert r["log_likelihood"] == fit.log_likelihood  # plain log-likelihood
        j = 3 * r["num_components"] - 1 + 1  # + the outlier weight [N-36]
        assert r["num_parameters"] == j
        assert r["aic"] == pytest.approx(-2 * r["log_likelihood"] + 2 * j)
        assert r["bic"] == pytest.approx(-2 * r["log_likelihood"] + j * math.log(N))
        rec = fit_record(fit)
        assert rec["aic"] == pytest.approx(r["aic"]) and rec["bic"] == pytest.approx(r["bic"])
    assert sel.best_aic == 2 and sel.best_bic == 2
    d = sel.to_dict()
    assert set(d) >= {"criteria", "best_aic", "best_bic"}
    with pytest.raises(ValueError, match="min_components"):
        select_components(x, 0)


@pytest.mark.slow  # ~11 s: Gibbs over every order
def test_select_gibbs_adds_waic_and_loo():
    from toapos.analysis.diagnostics import waic_loo

    x = bimodal(1)
    sel = select_components(x, 2, method="gibbs", num_warmup=10, num_samples=50, num_chains=2,
                            outliers=None, criteria=lambda f: {
                                k: v for k, v in waic_loo(f).items() if k in ("waic", "loo")})
    for r in sel.criteria:
        assert np.isfinite(r["waic"]) and np.isfinite(r["loo"])
    # the bimodal data strongly prefer 2 components under every criterion
    assert sel.criteria[1]["waic"] < sel.criteria[0]["waic"]
    assert sel.to_dict()["best_loo"] == 2


@pytest.mark.slow
def test_select_with_gross_outliers_picks_the_inlier_k():
    """BIC with the background on a log with 7 % gross outliers: the K of the inliers (+-1)."""
    from test_em import _gross_outlier_log

    inl, out = _gross_outlier_log(np.random.default_rng(17), n=1500)
    x = np.random.default_rng(1).permutation(np.r_[inl, out])
    on_inliers = select_components(inl, 4, method="em", outliers=None)
    with_outliers = select_components(x, 4, method="em")
    assert abs(with_outliers.best_bic - on_inliers.best_bic) <= 1
    assert on_inliers.best_bic >= 2


def test_max_components_checked_before_any_fit():
    x = bimodal()
    with pytest.raises(ValueError, match="at most 50 components"):
        select_components(x, 500)
    with pytest.raises(ValueError, match="max_components 40 cannot be fitted: 100 data points"):
        select_components(x[:100], 40)


@pytest.mark.parametrize("dim, weighted, outliers", [
    (1, False, "uniform"), (1, True, None),
    pytest.param(2, False, "uniform", marks=pytest.mark.slow)])  # ~22 s: 2-D, 10 orders
def test_orders_in_one_call_equal_the_per_order_fits(dim, weighted, outliers):
    """fit_em_orders (every k padded to K_max zero-weight components, one vmap) = fit_mixture of
    each k alone, to 1e-8 -- the oracle is the per-k fitter.  Orders 1 and 3: one order padded
    by two components, one not (each order costs a compilation of the oracle per case, so the
    cases cover weights, D = 2, the background and none, not every product)."""
    from toapos.inference.batched import fit_em_orders
    from toapos.inference.mixture_fit import fit_mixture

    rng = np.random.default_rng(7)
    x = bimodal(2)[:, None] if dim == 1 else np.c_[bimodal(2), rng.normal(0, 2, N)]
    w = rng.integers(1, 4, N).astype(float) if weighted else None
    if outliers:  # a few counter-wrap rows for the background
        x = np.r_[x, np.full((6, dim), 3.4e5)]
        w = None if w is None else np.r_[w, np.ones(6)]
    batched = fit_em_orders(x, (1, 3), seed=4, weights=w, outliers=outliers)
    for k, fit in zip((1, 3), batched, strict=True):
        one = fit_mixture(x if dim > 1 else x[:, 0], k, method="em", seed=4, weights=w,
                          outliers=outliers)
        assert fit.means.shape == (k, dim)
        # 1e-8; with rows at 3.4e5 beside components of sd ~1 the fused 1-D kernel of
        # fit_mixture accumulates the moments in another order (1e-10 of the log-likelihood
        # per iteration, ~3e-7 of a variance after a few): 1e-6 there
        tol = 1e-6 if outliers and dim == 1 else 1e-8
        for field in ("weights", "means", "covariances"):
            np.testing.assert_allclose(getattr(fit, field), getattr(one, field), rtol=tol,
                                       atol=tol)
        assert abs(fit.log_likelihood - one.log_likelihood) < tol * max(1.0, abs(
            one.log_likelihood))
        np.testing.assert_allclose(fit.info["restart_log_likelihoods"],
                                   one.info["restart_log_likelihoods"], rtol=tol)
        assert abs(fit.num_iterations - one.num_iterations) <= 1
        assert (fit.background is None) == (one.background is None)
        if outliers:
            assert abs(float(fit.background.weight) - float(one.background.weight)) < 1e-8
            assert fit.info["num_gross_outliers"] == one.info["num_gross_outliers"] == 6
