"""Fit checks and posterior predictive checks of mixture error models (thesis Figs 6.6, 6.7).

- :func:`ks_statistic`: Kolmogorov-Smirnov distance between the data and the fitted mixture CDF
  (scipy's ``kstest``: statistic and p-value; for D > 1 per marginal, the marginal of a GMM
  being the GMM of the marginals).  The p-value ignores that the parameters were fitted to the
  same data (it is conservative, i.e. too large).
- :func:`pit_values`: probability integral transform F(e_n); uniform on [0, 1] when the model is
  right; :func:`pit_histogram` counts them.
- :func:`ecdf_band`: pointwise posterior predictive band of the empirical CDF (replicated data
  sets from the posterior predictive, one per draw).
- Figures: :func:`histogram_figure` (Fig. 6.6: density histogram with every method's pdf,
  [A-31]), :func:`ecdf_figure` (Fig. 6.7: ECDF against every method's CDF, predictive bands for
  the Bayesian methods), :func:`pit_figure`.

A fit's outlier background (``MixtureFit.background``, [N-36]) is part of its CDF, PIT and pdf
here: ``w0 U(a, b) + (1 - w0) sum_k pi_k N`` per marginal (a box's marginal is uniform).

Matplotlib lives here (analysis), never in models/inference.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

from toapos.inference.mixture_fit import MixtureFit
from toapos.models.mixture import MixtureParams
from toapos.models.noise import (
    GaussianMixture,
    UniformBackground,
    mixture_cdf,
    mixture_log_prob,
)

__all__ = [
    "ecdf_band",
    "ecdf_figure",
    "histogram_bins",
    "histogram_figure",
    "ks_statistic",
    "marginal",
    "marginal_background",
    "pit_figure",
    "pit_histogram",
    "pit_values",
]

# thesis colours of Fig. 6.7 (QB red, EM blue, Gibbs black), NUTS added in green-free purple
METHOD_COLOURS = {"qb": "tab:red", "em": "tab:blue", "gibbs": "black", "nuts": "tab:purple"}


def _params(fit_or_params) -> MixtureParams:
    if isinstance(fit_or_params, MixtureFit):
        f = fit_or_params
        return MixtureParams(np.asarray(f.weights), np.asarray(f.means), np.asarray(f.covariances))
    w, mu, cov = fit_or_params
    return MixtureParams(np.asarray(w), np.asarray(mu), np.asarray(cov))


def _data(data) -> np.ndarray:
    x = np.asarray(data, dtype=np.float64)
    return x[:, None] if x.ndim == 1 else x


def marginal(fit_or_params, dim: int) -> MixtureParams:
    """Return the 1-D marginal mixture of coordinate ``dim`` (weights, means[:, dim], Sigma_dd)."""
    w, mu, cov = _params(fit_or_params)
    return MixtureParams(w, mu[:, dim : dim + 1], cov[:, dim : dim + 1, dim : dim + 1])


def marginal_background(fit_or_params, dim: int) -> UniformBackground | None:
    """The outlier background of a fit on coordinate ``dim`` (a box's marginal is uniform too)."""
    bg = getattr(fit_or_params, "background", None)
    if bg is None:
        return None
    low, high = np.atleast_1d(bg.low), np.atleast_1d(bg.high)
    return UniformBackground(jnp.asarray(float(bg.weight)), jnp.asarray(float(low[dim])),
                             jnp.asarray(float(high[dim])))


_mixture_cdf = jax.jit(mixture_cdf)
_mixture_log_prob = jax.jit(mixture_log_prob)


def _cdf(params: MixtureParams, x: np.ndarray, background=None) -> np.ndarray:
    p = MixtureParams(*(jnp.asarray(a) for a in params))
    return np.asarray(_mixture_cdf(p, jnp.asarray(x), background))


def _marginal_cdf(fit_or_params, dim: int, x: np.ndarray) -> np.ndarray:
    """CDF of coordinate ``dim`` of a fit, its outlier background included."""
    return _cdf(marginal(fit_or_params, dim), x, marginal_background(fit_or_params, dim))


def pit_values(fit_or_params, data) -> np.ndarray:
    """Return the PIT u_n = F(e_n) per marginal.

    Args:
        fit_or_params: a :class:`MixtureFit` or ``MixtureParams``.
        data: ``(N,)`` or ``(N, D)``.

    Returns:
        ``(N, D)`` values in [0, 1].
    """
    x = _data(data)
    return np.stack([_marginal_cdf(fit_or_params, j, x[:, j]) for j in range(x.shape[1])], -1)


def ks_statistic(fit_or_params, data) -> dict:
    """Return the KS statistic and p-value of the data against the fitted mixture CDF.

    Args:
        fit_or_params: a :class:`MixtureFit` or ``MixtureParams``.
        data: ``(N,)`` or ``(N, D)``.

    Returns:
        ``{"statistic", "pvalue", "per_dim": [{"dim", "statistic", "pvalue"}, ...]}`` with
        ``statistic`` the largest and ``pvalue`` the smallest over the marginals (D = 1: the
        plain one-sample KS test).
    """
    x = _data(data)
    per = []
    for j in range(x.shape[1]):
        res = stats.kstest(x[:, j], lambda v, j=j: _marginal_cdf(fit_or_params, j, np.asarray(v)))
        per.append({"dim": j, "statistic": float(res.statistic), "pvalue": float(res.pvalue)})
    return {
        "statistic": max(r["statistic"] for r in per),
        "pvalue": min(r["pvalue"] for r in per),
        "per_dim": per,
    }


def pit_histogram(pit: np.ndarray, num_bins: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Counts of PIT values in ``num_bins`` equal bins of [0, 1]: ``(counts, edges)``."""
    return np.histogram(np.asarray(pit).ravel(), bins=num_bins, range=(0.0, 1.0))


@jax.jit
def _replicas(keys, w, mu, cov, n_template):
    def one(key, ww, mm, cc):
        return GaussianMixture(ww, mm, jnp.linalg.cholesky(cc)).sample(key, n_template.shape)

    return jax.lax.map(lambda a: one(*a), (keys, w, mu, cov))


def ecdf_band(
    fit: MixtureFit,
    grid: np.ndarray,
    *,
    dim: int = 0,
    num_draws: int = 200,
    level: float = 0.9,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Return the pointwise posterior predictive band of the ECDF of coordinate ``dim``.

    For ``num_draws`` posterior draws (evenly thinned), one data set of the observed size is
    replicated from that draw's mixture; the band holds the ``(1 - level)/2`` and
    ``(1 + level)/2`` quantiles of the replicated ECDFs at each grid point.

    Args:
        fit: a gibbs or nuts :class:`MixtureFit`.
        grid: ``(G,)`` evaluation points [data units].

    Returns:
        ``(lower (G,), upper (G,))``.
    """
    if fit.samples is None or fit.data is None:
        raise ValueError(f"method {fit.method!r} has no posterior draws for a predictive band")
    s = fit.samples
    flat = [
        np.asarray(s[n]).reshape((-1,) + np.shape(s[n])[2:])
        for n in ("weights", "means", "covariances")
    ]
    m = flat[0].shape[0]
    idx = np.linspace(0, m - 1, min(num_draws, m)).round().astype(int)
    w, mu, cov = (jnp.asarray(a[idx]) for a in flat)
    n = fit.data.shape[0]
    keys = jax.random.split(jax.random.PRNGKey(seed), idx.size)
    reps = np.sort(np.asarray(_replicas(keys, w, mu, cov, jnp.zeros(n)))[..., dim], axis=1)
    ecdfs = np.stack([np.searchsorted(r, grid, side="right") / n for r in reps])
    lo, hi = np.quantile(ecdfs, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return lo, hi


def histogram_bins(x: np.ndarray, binwidth: float | None = 1.0, max_bins: int = 200) -> np.ndarray:
    """Bin edges of width ``binwidth`` (1 m as in Fig. 6.6) or, if that would give more than
    ``max_bins`` bins (or ``binwidth`` is None), the Freedman-Diaconis rule."""
    x = np.asarray(x)
    lo, hi = float(np.min(x)), float(np.max(x))
    if binwidth is not None and (hi - lo) / binwidth <= max_bins:
        start = np.floor(lo / binwidth) * binwidth
        return np.arange(start, hi + binwidth, binwidth)
    return np.histogram_bin_edges(x, bins="fd")[: max_bins + 1]


def _label(name: str, fit_or_params) -> str:
    return name.upper() if name in METHOD_COLOURS else name


def histogram_figure(
    data,
    fits: Mapping[str, object],
    *,
    dim: int = 0,
    binwidth: float | None = 1.0,
    unit: str = "m",
    title: str = "",
    limits: tuple[float, float] | None = None,
):
    """Density histogram of the data with each fit's mixture pdf (thesis Fig. 6.6, [A-31]).

    Args:
        data: ``(N,)`` or ``(N, D)``; the histogram shows coordinate ``dim``.
        fits: method name -> :class:`MixtureFit` or ``MixtureParams``.
        binwidth: bin width [unit] (1 m in the thesis); see :func:`histogram_bins`.
        limits: ``(low, high)``: show only this range (e.g. without gross outliers); the bars
            stay densities of all N rows, as the pdfs.

    Returns:
        a matplotlib Figure.
    """
    x_all = _data(data)[:, dim]
    x = x_all if limits is None else x_all[(x_all >= limits[0]) & (x_all <= limits[1])]
    edges = histogram_bins(x, binwidth)
    fig, ax = plt.subplots(figsize=(7, 4))
    scale = np.full(x.size, 1.0 / (x_all.size * np.diff(edges).mean()))
    ax.hist(x, bins=edges, weights=scale, color="0.8", edgecolor="0.6",
            label=f"data (N={x_all.size}" + ("" if x.size == x_all.size
                                               else f", {x.size} shown") + ")")
    grid = np.linspace(edges[0], edges[-1], 800)
    for name, f in fits.items():
        m = MixtureParams(*(jnp.asarray(a) for a in marginal(f, dim)))
        pdf = np.exp(np.asarray(_mixture_log_prob(m, jnp.asarray(grid)[:, None],
                                                  marginal_background(f, dim))))
        ax.plot(grid, pdf, color=METHOD_COLOURS.get(name), lw=1.6, label=_label(name, f))
    ax.set_xlabel(f"error [{unit}]")
    ax.set_ylabel(f"density [1/{unit}]")
    ax.set_title(title or "Histogram and fitted mixture densities")
    ax.legend(frameon=False)
    fig.tight_layout()
    return fig


def ecdf_figure(
    data,
    fits: Mapping[str, object],
    *,
    dim: int = 0,
    bands: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
    unit: str = "m",
    title: str = "",
    limits: tuple[float, float] | None = None,
):
    """Empirical CDF against each fit's CDF, with predictive bands (thesis Fig. 6.7).

    Args:
        data: ``(N,)`` or ``(N, D)``.
        fits: method name -> fit or params.
        bands: method name -> ``(grid, lower, upper)`` from :func:`ecdf_band`.
        limits: ``(low, high)``: show only this range; the ECDF is still that of all rows.

    Returns:
        a matplotlib Figure.
    """
    x = np.sort(_data(data)[:, dim])
    fig, ax = plt.subplots(figsize=(7, 4))
    lo, hi = (x[0], x[-1]) if limits is None else limits
    grid = np.linspace(lo, hi, 800)
    for name, (g, band_lo, band_hi) in (bands or {}).items():
        ax.fill_between(
            g,
            band_lo,
            band_hi,
            step="post",
            color=METHOD_COLOURS.get(name, "0.5"),
            alpha=0.15,
            label=f"{_label(name, None)} 90% predictive band",
        )
    ax.step(
        x,
        np.arange(1, x.size + 1) / x.size,
        where="post",
        color="tab:green",
        lw=2,
        label="empirical CDF",
    )
    for name, f in fits.items():
        ax.plot(
            grid,
            _marginal_cdf(f, dim, grid),
            color=METHOD_COLOURS.get(name),
            lw=1.2,
            ls="--",
            label=_label(name, f),
        )
    ax.set_xlabel(f"error [{unit}]")
    ax.set_ylabel("cumulative probability")
    ax.set_ylim(0, 1)
    ax.set_xlim(lo, hi)
    ax.set_title(title or "Empirical CDF and fitted mixture CDFs")
    ax.legend(frameon=False, loc="lower right")
    fig.tight_layout()
    return fig


def pit_figure(pits: Mapping[str, np.ndarray], *, num_bins: int = 10, title: str = ""):
    """PIT histograms, one panel per method, with the uniform level and its 95% binomial band.

    Args:
        pits: method name -> PIT values ``(N,)`` or ``(N, D)`` (all marginals pooled).

    Returns:
        a matplotlib Figure.
    """
    names = list(pits)
    fig, axes = plt.subplots(
        1, len(names), figsize=(3.2 * len(names), 3), squeeze=False, sharey=True
    )
    for ax, name in zip(axes[0], names, strict=True):
        counts, edges = pit_histogram(pits[name], num_bins)
        n = counts.sum()
        p = 1.0 / num_bins
        ax.bar(
            edges[:-1],
            counts / n * num_bins,
            width=np.diff(edges),
            align="edge",
            color=METHOD_COLOURS.get(name, "0.5"),
            alpha=0.6,
            edgecolor="white",
        )
        half = 1.96 * np.sqrt(p * (1 - p) / n) * num_bins
        ax.axhspan(1 - half, 1 + half, color="0.85", zorder=0)
        ax.axhline(1.0, color="0.3", lw=1)
        ax.set_title(_label(name, None))
        ax.set_xlabel("PIT  F(e)")
    axes[0][0].set_ylabel("density")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
