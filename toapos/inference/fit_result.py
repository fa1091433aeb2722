"""The result of fitting a Gaussian mixture and its bookkeeping, shared by every method.

Imports no fitter: every backend (:mod:`~toapos.inference.em`, ``quasi_bayes``, ``gibbs``,
``nuts``) builds a :class:`MixtureFit`, and :func:`toapos.fit_mixture`
(:mod:`toapos.inference.mixture_fit`) dispatches to them.  Here: the container, the data and
weight checks every method shares (:func:`validate_data`, :func:`validate_weights`), the number
of free parameters and the information criteria (6.32)-(6.33) (:func:`information_criteria`,
the one place AIC and BIC are computed), the fit.json record (:func:`fit_record`;
docs/interfaces.md, "fit.json") and the warnings of degenerate fits (:func:`collapsed_components`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toapos.models.noise import UniformBackground

__all__ = [
    "MAX_COMPONENTS",
    "MixtureFit",
    "collapsed_components",
    "fit_record",
    "information_criteria",
    "num_distinct_rows",
    "num_parameters",
    "validate_data",
    "validate_weights",
]


@dataclass(frozen=True)
class MixtureFit:
    """A fitted K-component, D-dimensional Gaussian mixture, optionally with an outlier background.

    Point estimates of the Bayesian methods (gibbs, nuts) are posterior means after label
    alignment.  Arrays are NumPy (host) arrays.  The density is
    ``w0 U(x; a, b) + (1 - w0) sum_k pi_k N(x; mu_k, Sigma_k)`` with ``background = (w0, a, b)``
    (:mod:`toapos.models.noise`), or the plain mixture when ``background`` is None.

    Attributes:
        method: ``"em" | "gibbs" | "qb" | "nuts"``.
        weights: ``(num_components,)`` Gaussian mixing weights pi (sum to one).
        means: ``(num_components, dim)`` component means [data units].
        covariances: ``(num_components, dim, dim)`` component covariances [units^2].
        log_likelihood: log p(data | point estimate) (6.4), plain (not penalised), background
            included, weighted by ``sample_weights`` when given.
        num_iterations: iterations (EM/QB) or draws per chain after warm-up (gibbs/nuts).
        converged: EM/QB: stopping rule met before the cap; Bayesian: max r_hat < 1.01.
        objective_trace: ``(num_iterations,)`` objective per iteration (log-likelihood for EM,
            penalised log-likelihood (6.23) for QB, log joint for Gibbs; empty for NUTS).
        seconds: wall time of the fit, compilation included [s].
        samples: Bayesian methods only: dict of ``(num_chains, num_samples, ...)`` label-aligned
            draws with keys ``weights``, ``means``, ``covariances``.
        data: the data the fit saw, ``(num_samples, dim)`` (for diagnostics and checks).
        info: method-specific extras (e.g. ``num_divergences``, ``restart_log_likelihoods``).
        background: the outlier background (:class:`~toapos.models.noise.UniformBackground`
            with float ``weight`` and float (D = 1) or ``(D,)`` ``low``/``high``), or None.
        sample_weights: ``(num_samples,)`` frequency weights of the rows of ``data`` (None =
            one each); N of AIC/BIC is their sum.
    """

    method: str
    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    log_likelihood: float
    num_iterations: int
    converged: bool
    objective_trace: np.ndarray
    seconds: float
    samples: dict[str, np.ndarray] | None = None
    data: np.ndarray | None = field(default=None, repr=False)
    info: dict[str, Any] = field(default_factory=dict)
    background: UniformBackground | None = None
    sample_weights: np.ndarray | None = field(default=None, repr=False)

    @property
    def num_components(self) -> int:
        return int(self.weights.shape[0])

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    @property
    def num_samples(self) -> float:
        """N of AIC/BIC: the number of rows, or the sum of the sample weights (0 without data)."""
        if self.sample_weights is not None:
            return float(np.sum(self.sample_weights))
        return 0.0 if self.data is None else float(np.asarray(self.data).shape[0])

    def to_inference_data(self):
        """ArviZ InferenceData with posterior, log_likelihood and posterior_predictive groups.

        Only for the Bayesian methods (``gibbs``, ``nuts``); built by
        :func:`toapos.inference.inference_data.mixture_inference_data` (imported here, on
        use: that module imports this one).
        """
        if self.samples is None:
            raise ValueError(f"method {self.method!r} has no posterior samples")
        from toapos.inference.inference_data import mixture_inference_data

        return mixture_inference_data(self)


def num_parameters(num_components: int, dim: int, background: bool = False) -> int:
    """J(k) = k (d^2 + 3d)/2 + k - 1 free parameters of a full-covariance GMM (6.32).

    ``background=True`` adds one: the outlier weight w0 (its range is the data's, not fitted).
    """
    k, d = int(num_components), int(dim)
    return k * (d * d + 3 * d) // 2 + k - 1 + int(bool(background))


def information_criteria(log_likelihood: float, num_components: int, dim: int,
                         num_samples: float, *, background: bool = False) -> dict:
    """Return ``{"num_parameters": J, "aic": ..., "bic": ...}`` (6.32)-(6.33); lower is better.

    AIC = -2 log p + 2 J, BIC = -2 log p + J ln N (NaN without data, N = 0).  ``background``
    counts the outlier weight in J.
    """
    j = num_parameters(num_components, dim, background)
    ll = float(log_likelihood)
    return {
        "num_parameters": j,
        "aic": -2.0 * ll + 2.0 * j,
        "bic": -2.0 * ll + j * math.log(num_samples) if num_samples > 0 else float("nan"),
    }


def validate_weights(weights, num_rows: int) -> np.ndarray:
    """Check frequency weights for ``num_rows`` rows and return them as float64 ``(N,)``.

    Raises:
        ValueError: (one line, naming the 0-based row) for a wrong shape, a NaN/inf or negative
            weight, or weights that are all zero.
    """
    w = np.asarray(weights)
    if w.dtype.kind not in "fiub":
        raise ValueError(f"weights must be numeric, got dtype {w.dtype}")
    w = w.astype(np.float64).reshape(-1) if w.ndim <= 1 else w
    if w.shape != (num_rows,):
        raise ValueError(f"weights must have shape ({num_rows},), one per row, got "
                         f"{np.shape(weights)}")
    bad = ~np.isfinite(w)
    if bad.any():
        raise ValueError(f"weights must be finite, found {w[bad][0]} at row "
                         f"{int(np.flatnonzero(bad)[0])}")
    if (w < 0).any():
        row = int(np.flatnonzero(w < 0)[0])
        raise ValueError(f"weights must be non-negative, found {w[row]:g} at row {row}")
    if not (w > 0).any():
        raise ValueError("weights are all zero: nothing to fit")
    return w


MAX_COMPONENTS = 50
"""Most Gaussian components a fit or a model selection takes [N-38]."""


def num_distinct_rows(x: np.ndarray) -> int:
    """Number of distinct rows of ``(N, D)`` data (for D = 1 without ``np.unique``'s row view,
    which costs ~10x more: thousands of groups check their data one by one)."""
    x = np.asarray(x)
    if x.ndim == 2 and x.shape[1] == 1:
        v = np.sort(x[:, 0])
        return int(v.size and 1 + np.count_nonzero(v[1:] != v[:-1]))
    return int(np.unique(x, axis=0).shape[0])


def validate_data(data, num_components: int) -> np.ndarray:
    """Check data for a K-component fit and return it as a float ``(N, D)`` array.

    Raises:
        ValueError: (one line, naming the 0-based row where relevant) for data that are not 1-D or
            2-D, empty, non-finite (NaN/inf), constant, with fewer distinct points than
            components, with fewer points than free parameters J(K) (6.32), or for more than
            :data:`MAX_COMPONENTS` components.
    """
    x = np.asarray(data)
    if x.dtype.kind not in "fiu" and x.dtype != bool:
        raise ValueError(f"data must be numeric, got dtype {x.dtype}")
    x = x.astype(np.float64) if x.dtype.kind in "iub" else x
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"data must have shape (N,) or (N, D), got {np.shape(data)}")
    k = int(num_components)
    if k < 1:
        raise ValueError(f"num_components must be >= 1, got {num_components}")
    if k > MAX_COMPONENTS:
        raise ValueError(f"at most {MAX_COMPONENTS} components, got {k} (each is unrolled in "
                         "the compiled kernels; a mixture that large is a density estimate, not "
                         "an error model) [N-38]")
    n, d = x.shape
    if n == 0 or d == 0:
        raise ValueError("data are empty")
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"data contain {int(bad.sum())} non-finite value(s) (NaN or inf), first at row {row}"
        )
    j = num_parameters(k, d)
    if n < j:
        raise ValueError(
            f"{n} data points are fewer than the {j} free parameters of a {k}-component, "
            f"{d}-dimensional mixture (J(k), eq. 6.32); use fewer components"
        )
    distinct = num_distinct_rows(x)
    if distinct == 1:
        raise ValueError("data are constant (a single distinct value): no variance to model")
    if distinct < k:
        raise ValueError(
            f"only {distinct} distinct data values for {k} components; use at most {distinct}"
        )
    if np.any(np.var(x, axis=0) == 0):
        col = int(np.flatnonzero(np.var(x, axis=0) == 0)[0])
        raise ValueError(f"data dimension {col} is constant: the covariance would be singular")
    return x


def collapsed_components(covariances: np.ndarray, weights: np.ndarray, n: float,
                         reg: float, smallest: np.ndarray | None = None) -> list[int]:
    """Components collapsed onto (almost) a single point: variance at the floor or < 1 row.

    ``smallest``: the covariances' smallest eigenvalues ``(K,)`` when the caller has them (one
    ``eigvalsh`` over the fits of many groups), else computed here."""
    eig = np.linalg.eigvalsh(covariances)[:, 0] if smallest is None else smallest
    floor = max(10.0 * float(reg), 0.0)
    return [int(k) for k in np.flatnonzero((eig <= floor) | (weights * n < 1.0 + 1e-9))]


def warn_collapsed(covariances: np.ndarray, weights: np.ndarray, n: float, reg: float,
                   method: str, smallest: np.ndarray | None = None) -> None:
    """Warn (RuntimeWarning) when a component has collapsed (see :func:`collapsed_components`)."""
    import warnings

    collapsed = collapsed_components(covariances, weights, n, reg, smallest)
    if collapsed:
        warnings.warn(
            f"{method}: component(s) {collapsed} collapsed onto (nearly) a single point; their "
            f"covariance is held at the reg_covar floor {reg:.3g} (the likelihood is unbounded "
            "there). Consider fewer components or method='qb'.",
            RuntimeWarning,
            stacklevel=3,
        )


def check_finite_fit(fit: MixtureFit) -> MixtureFit:
    """Raise ``ValueError`` when a fit has non-finite parameters or log-likelihood."""
    for name in ("weights", "means", "covariances"):
        if not np.all(np.isfinite(getattr(fit, name))):
            raise ValueError(f"{fit.method}: the fit produced non-finite {name}; the data are "
                             "degenerate for this number of components")
    if not np.isfinite(fit.log_likelihood):
        raise ValueError(f"{fit.method}: non-finite log-likelihood at the estimate")
    return fit


def _floats(a) -> float | list:
    a = np.asarray(a, dtype=float)
    return float(a) if a.ndim == 0 else a.tolist()


def fit_record(fit: MixtureFit) -> dict[str, Any]:
    """The ``fit.json`` fields of one fit (docs/interfaces.md, "fit.json"), JSON-ready.

    ``method, num_components, dim, weights, means, covariances, log_likelihood, aic, bic,
    num_iterations, converged, seconds``; AIC/BIC from the plain log-likelihood (6.33), the
    background's weight counted; with a background also ``"outliers": {"weight": w0,
    "low": a, "high": b}`` (``low``/``high`` lists for D > 1).
    """
    ll = float(fit.log_likelihood)
    ic = information_criteria(ll, fit.num_components, fit.dim, fit.num_samples,
                              background=fit.background is not None)
    rec = {
        "method": fit.method,
        "num_components": fit.num_components,
        "dim": fit.dim,
        "weights": np.asarray(fit.weights, dtype=float).tolist(),
        "means": np.asarray(fit.means, dtype=float).tolist(),
        "covariances": np.asarray(fit.covariances, dtype=float).tolist(),
        "log_likelihood": ll,
        "aic": ic["aic"],
        "bic": ic["bic"],
        "num_iterations": int(fit.num_iterations),
        "converged": bool(fit.converged),
        "seconds": float(fit.seconds),
    }
    if fit.background is not None:
        bg = fit.background
        rec["outliers"] = {"weight": float(bg.weight), "low": _floats(bg.low),
                           "high": _floats(bg.high)}
    return rec
