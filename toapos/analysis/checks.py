"""Fit checks and posterior predictive checks of mixture error models (thesis Figs 6.6, 6.7).

- :func:`ks_statistic`: Kolmogorov-Smirnov distance between the data and the fitted mixture CDF
  (scipy's ``kstest``: statistic and p-value; for D > 1 per marginal, the marginal of a GMM
  being the GMM of the marginals).  The p-value ignores that the parameters were fitted to the
  same data (it is conservative, i.e. too large).
- :func:`pit_values`: probability integral transform F(e_n); uniform on [0, 1] when the model is
  right; :func:`pit_histogram` counts them.
- :func:`ecdf_band`: pointwise posterior predictive band of the empirical CDF (replicated data
  sets from the posterior predictive, one per draw).
- :func:`marginal_cdf`, :func:`marginal_pdf`: a fit's CDF and pdf on one coordinate.
- The figures of these checks (Fig. 6.6 histogram with every method's pdf [A-31], Fig. 6.7
  ECDF with predictive bands, PIT panels) are drawn in :mod:`toapos.analysis.plots`
  (``histogram_figure``, ``ecdf_figure``, ``pit_figure``); the old names here resolve there.

A fit's outlier background (``MixtureFit.background``, [N-36]) is part of its CDF, PIT and pdf
here: ``w0 U(a, b) + (1 - w0) sum_k pi_k N`` per marginal (a box's marginal is uniform).

This module imports no matplotlib.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from toapos.inference.mixture_fit import MixtureFit
from toapos.models.noise import MixtureParams, UniformBackground, mixture_cdf, mixture_log_prob

__all__ = [
    "as_columns",
    "ecdf_band",
    "histogram_bins",
    "ks_statistic",
    "marginal",
    "marginal_background",
    "marginal_cdf",
    "marginal_pdf",
    "pit_histogram",
    "pit_values",
]

def _params(fit_or_params) -> MixtureParams:
    if isinstance(fit_or_params, MixtureFit):
        f = fit_or_params
        return MixtureParams(np.asarray(f.weights), np.asarray(f.means), np.asarray(f.covariances))
    w, mu, cov = fit_or_params
    return MixtureParams(np.asarray(w), np.asarray(mu), np.asarray(cov))


def as_columns(data) -> np.ndarray:
    """Data ``(N,)`` or ``(N, D)`` as a float ``(N, D)`` array (one column for 1-D data)."""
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


def marginal_cdf(fit_or_params, dim: int, x: np.ndarray) -> np.ndarray:
    """CDF of coordinate ``dim`` of a fit at ``x`` ``(G,)``, its outlier background included."""
    return _cdf(marginal(fit_or_params, dim), x, marginal_background(fit_or_params, dim))


def marginal_pdf(fit_or_params, dim: int, x: np.ndarray) -> np.ndarray:
    """Density of coordinate ``dim`` of a fit at ``x`` ``(G,)`` [1/unit], background included."""
    m = MixtureParams(*(jnp.asarray(a) for a in marginal(fit_or_params, dim)))
    log_p = _mixture_log_prob(m, jnp.asarray(x)[:, None], marginal_background(fit_or_params, dim))
    return np.exp(np.asarray(log_p))


def pit_values(fit_or_params, data) -> np.ndarray:
    """Return the PIT u_n = F(e_n) per marginal.

    Args:
        fit_or_params: a :class:`MixtureFit` or ``MixtureParams``.
        data: ``(N,)`` or ``(N, D)``.

    Returns:
        ``(N, D)`` values in [0, 1].
    """
    x = as_columns(data)
    return np.stack([marginal_cdf(fit_or_params, j, x[:, j]) for j in range(x.shape[1])], -1)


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
    x = as_columns(data)
    per = []
    for j in range(x.shape[1]):
        res = stats.kstest(x[:, j], lambda v, j=j: marginal_cdf(fit_or_params, j, np.asarray(v)))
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
    from toapos.models.distributions import GaussianMixture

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


_FIGURES = ("histogram_figure", "ecdf_figure", "pit_figure")


def __getattr__(name):
    # the figures live with the other figures (analysis/plots.py); imported on use so that the
    # checks stay free of matplotlib
    if name in _FIGURES:
        from toapos.analysis import plots

        return getattr(plots, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
