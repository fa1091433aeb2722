"""KS, PIT and posterior predictive ECDF bands against known-correct models; figures build."""

import jax
import matplotlib.pyplot as plt
import numpy as np
import pytest
from scipy import stats

from toapos.analysis.checks import (
    ecdf_band,
    histogram_bins,
    ks_statistic,
    pit_histogram,
    pit_values,
)
from toapos.analysis.plots import ecdf_figure, histogram_figure, pit_figure
from toapos.inference.mixture_fit import MixtureFit
from toapos.models.noise import mixture_distribution, mixture_params

TRUE = mixture_params([0.7, 0.3], [0.0, 20.0], [4.0, 100.0])
TRUE_2D = mixture_params(
    [0.5, 0.5], [[1.0, 2.0], [-2.0, 1.0]], [np.diag([1.0, 0.25]), [[1.0, 0.3], [0.3, 0.5]]]
)


def scipy_cdf(params, j=0):
    w, mu, cov = (np.asarray(a) for a in params)
    return lambda x: sum(
        w[k] * stats.norm(mu[k, j], np.sqrt(cov[k, j, j])).cdf(x) for k in range(len(w))
    )


def draw(params, n, seed):
    return np.asarray(mixture_distribution(params).sample(jax.random.PRNGKey(seed), (n,)))


def test_ks_matches_scipy_one_dimensional():
    x = draw(TRUE, 500, 1)[:, 0]
    got = ks_statistic(TRUE, x)
    want = stats.kstest(x, scipy_cdf(TRUE))
    assert got["statistic"] == pytest.approx(want.statistic, rel=1e-10)
    assert got["pvalue"] == pytest.approx(want.pvalue, rel=1e-8)
    assert got["pvalue"] > 1e-3  # the right model is not rejected at this seed
    # a wrong model (a single Gaussian with the same mean and variance) is rejected
    wrong = mixture_params([1.0], [x.mean()], [x.var()])
    assert ks_statistic(wrong, x)["pvalue"] < 1e-4


def test_ks_per_marginal_two_dimensional():
    x = draw(TRUE_2D, 400, 2)
    got = ks_statistic(TRUE_2D, x)
    assert len(got["per_dim"]) == 2
    for j in range(2):
        want = stats.kstest(x[:, j], scipy_cdf(TRUE_2D, j))
        assert got["per_dim"][j]["statistic"] == pytest.approx(want.statistic, rel=1e-10)
    assert got["statistic"] == max(r["statistic"] for r in got["per_dim"])


def test_pit_is_uniform_under_the_true_model():
    n, bins = 4000, 10
    x = draw(TRUE, n, 3)
    u = pit_values(TRUE, x)
    assert u.shape == (n, 1) and np.all((u >= 0) & (u <= 1))
    counts, edges = pit_histogram(u, bins)
    assert counts.sum() == n and edges[0] == 0 and edges[-1] == 1
    p = 1 / bins
    # every bin within 4 binomial standard deviations of n/bins
    assert np.all(np.abs(counts - n * p) < 4 * np.sqrt(n * p * (1 - p)))
    # and a misspecified model (means shifted by 3 m) makes the PIT visibly non-uniform
    off = mixture_params([0.7, 0.3], [3.0, 23.0], [4.0, 100.0])
    c_off, _ = pit_histogram(pit_values(off, x), bins)
    assert np.max(np.abs(c_off - n * p)) > 6 * np.sqrt(n * p * (1 - p))


def _degenerate_posterior_fit(params, data, draws=200):
    """A Bayesian-looking fit whose posterior is a point mass at ``params``."""
    w, mu, cov = (np.asarray(a) for a in params)
    rep = lambda a: np.broadcast_to(a, (2, draws) + a.shape).copy()  # noqa: E731
    return MixtureFit(
        method="nuts",
        weights=w,
        means=mu,
        covariances=cov,
        log_likelihood=0.0,
        num_iterations=draws,
        converged=True,
        objective_trace=np.zeros(0),
        seconds=0.0,
        samples={"weights": rep(w), "means": rep(mu), "covariances": rep(cov)},
        data=np.asarray(data),
    )


def test_ecdf_band_covers_the_true_cdf():
    n = 300
    x = draw(TRUE, n, 4)
    fit = _degenerate_posterior_fit(TRUE, x)
    grid = np.linspace(-10, 60, 71)
    lo, hi = ecdf_band(fit, grid, num_draws=400, level=0.9)
    f = scipy_cdf(TRUE)(grid)
    # the replicated ECDFs scatter around F; the band brackets it (up to one step 1/n)
    assert np.all(lo - 1.0 / n <= f) and np.all(f <= hi + 1.0 / n)
    # width near the median: 2 * 1.645 * sqrt(F (1 - F) / n), within 35%
    i = int(np.argmin(np.abs(f - 0.5)))
    want = 2 * 1.645 * np.sqrt(f[i] * (1 - f[i]) / n)
    assert hi[i] - lo[i] == pytest.approx(want, rel=0.35)


def test_ecdf_band_needs_draws():
    fit = _degenerate_posterior_fit(TRUE, draw(TRUE, 50, 5))
    from dataclasses import replace

    with pytest.raises(ValueError, match="no posterior draws"):
        ecdf_band(replace(fit, samples=None, method="em"), np.zeros(3))


def test_histogram_bins_use_one_metre_unless_too_many():
    edges = histogram_bins(np.array([-3.2, 0.5, 7.9]), 1.0)
    np.testing.assert_allclose(np.diff(edges), 1.0)
    assert edges[0] <= -3.2 and edges[-1] >= 7.9
    wide = histogram_bins(np.linspace(0, 1e5, 1000), 1.0)
    assert len(wide) <= 201


def test_figures_draw_the_data_and_model_values():
    """The figures show what they claim, against scipy: histogram bars = the density histogram,
    pdf curves = the mixture pdf, the ECDF = i/N at the sorted data, CDF curves = the mixture
    CDF, PIT bars = the normalised histogram of the model CDF at the data."""
    x = draw(TRUE, 300, 6)
    fits = {"em": TRUE, "nuts": _degenerate_posterior_fit(TRUE, x)}
    w, mu, cov = (np.asarray(a) for a in TRUE)
    pdf = lambda g: sum(w[k] * stats.norm(mu[k, 0], np.sqrt(cov[k, 0, 0])).pdf(g)  # noqa: E731
                        for k in range(len(w)))
    cdf = scipy_cdf(TRUE)
    fig = histogram_figure(x, fits, title="serving")
    ax = fig.axes[0]
    edges = histogram_bins(x[:, 0], 1.0)
    np.testing.assert_allclose([b.get_height() for b in ax.containers[0]],
                               np.histogram(x[:, 0], bins=edges, density=True)[0], rtol=1e-12)
    assert len(ax.lines) == 2
    for line in ax.lines:
        np.testing.assert_allclose(line.get_ydata(), pdf(line.get_xdata()), rtol=1e-6)
    lo, hi = ecdf_band(fits["nuts"], np.linspace(x.min(), x.max(), 50))
    fig2 = ecdf_figure(x, fits, bands={"nuts": (np.linspace(x.min(), x.max(), 50), lo, hi)})
    step, *models = fig2.axes[0].lines
    np.testing.assert_array_equal(step.get_xdata(), np.sort(x[:, 0]))
    np.testing.assert_allclose(step.get_ydata(), np.arange(1, 301) / 300)
    assert len(models) == 2
    for line in models:
        np.testing.assert_allclose(line.get_ydata(), cdf(line.get_xdata()), atol=1e-7)
    fig3 = pit_figure({"em": pit_values(TRUE, x), "nuts": pit_values(fits["nuts"], x)})
    want = np.histogram(cdf(x[:, 0]), bins=np.linspace(0, 1, 11))[0] / 300 * 10
    assert len(fig3.axes) == 2
    for ax3 in fig3.axes:
        np.testing.assert_allclose([b.get_height() for b in ax3.containers[0]], want, atol=1e-12)
    for f in (fig, fig2, fig3):
        plt.close(f)
