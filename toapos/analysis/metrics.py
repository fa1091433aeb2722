"""Position-error metrics: RMSE, error percentiles, empirical CDFs ([A-10])."""

from __future__ import annotations

import numpy as np

__all__ = [
    "horizontal_errors", "rmse", "error_percentiles", "error_cdf", "error_summary",
]

#: The percentiles reported with every positioning result [%].
PERCENTILES = (67.0, 90.0, 95.0)


def horizontal_errors(estimates: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean horizontal errors ``(N,)`` [m] of ``estimates`` and ``truth`` ``(N, 2)`` [m]."""
    d = np.asarray(estimates, float) - np.asarray(truth, float)
    return np.hypot(d[..., 0], d[..., 1])


def _finite(errors) -> np.ndarray:
    e = np.asarray(errors, float).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        raise ValueError("no finite errors to summarise")
    return e


def rmse(errors) -> float:
    """Root-mean-square of the (finite) errors [m]: sqrt(mean(e^2))."""
    e = _finite(errors)
    return float(np.sqrt(np.mean(e**2)))


def error_percentiles(errors, percentiles=PERCENTILES) -> dict[float, float]:
    """Error percentiles [m] of the pooled per-epoch errors (linear interpolation), keyed by %."""
    e = _finite(errors)
    return {float(p): float(np.percentile(e, p)) for p in percentiles}


def error_cdf(errors) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF: sorted errors [m] and F = (1..N)/N, for a step plot."""
    e = np.sort(_finite(errors))
    return e, np.arange(1, e.size + 1) / e.size


def error_summary(errors) -> dict[str, float]:
    """``{"n", "rmse_m", "p67_m", "p90_m", "p95_m", "mean_m", "median_m"}`` of the errors."""
    e = _finite(errors)
    pct = error_percentiles(e)
    return {
        "n": int(e.size),
        "rmse_m": rmse(e),
        "mean_m": float(np.mean(e)),
        "median_m": float(np.median(e)),
        **{f"p{int(p)}_m": v for p, v in pct.items()},
    }


def __getattr__(name):
    # the figure lives with the other figures (analysis/plots.py); imported on use so that the
    # metrics stay free of matplotlib
    if name == "error_cdf_figure":
        from toapos.analysis.plots import error_cdf_figure

        return error_cdf_figure
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
