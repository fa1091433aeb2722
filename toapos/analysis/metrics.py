"""Position-error metrics: RMSE, error percentiles, empirical CDFs ([A-10])."""

from __future__ import annotations

import numpy as np

__all__ = [
    "horizontal_errors", "rmse", "error_percentiles", "error_cdf", "error_summary",
    "error_cdf_figure",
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


def error_cdf_figure(errors_by_label: dict, *, title: str = "Horizontal position error CDF",
                     xmax: float | None = None):
    """One figure with the empirical error CDF of each labelled error set; returns the Figure.

    Args:
        errors_by_label: ``{label: errors (N,) [m]}``.
        xmax: x-axis limit [m] (default: the largest 99th percentile).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    tops = []
    for label, errors in errors_by_label.items():
        x, f = error_cdf(errors)
        p95 = float(np.percentile(x, 95))
        ax.step(x, f, where="post", label=f"{label} (95 %: {p95:.1f} m)")
        tops.append(float(np.percentile(x, 99)))
    for level in (0.67, 0.90, 0.95):
        ax.axhline(level, color="0.7", lw=0.6, ls=":")
    ax.set_xlim(0, xmax or max(tops))
    ax.set_ylim(0, 1.0)
    ax.set_xlabel("horizontal error [m]")
    ax.set_ylabel("empirical CDF")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig
