"""The result of fitting a Gaussian mixture, shared by every method (DESIGN.md 5, "Mixtures")."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["METHODS", "MixtureFit", "fit_mixture", "fit_record", "num_parameters", "validate_data"]


@dataclass(frozen=True)
class MixtureFit:
    """A fitted K-component, D-dimensional Gaussian mixture.

    Point estimates of the Bayesian methods (gibbs, nuts) are posterior means after label
    alignment.  Arrays are NumPy (host) arrays.

    Attributes:
        method: ``"em" | "gibbs" | "qb" | "nuts"``.
        weights: ``(num_components,)`` mixing weights.
        means: ``(num_components, dim)`` component means [data units].
        covariances: ``(num_components, dim, dim)`` component covariances [units^2].
        log_likelihood: log p(data | point estimate) (6.4), plain, not penalised.
        num_iterations: iterations (EM/QB) or draws per chain after warm-up (gibbs/nuts).
        converged: EM/QB: stopping rule met before the cap; Bayesian: max r_hat < 1.01.
        objective_trace: ``(num_iterations,)`` objective per iteration (log-likelihood for EM,
            penalised log-likelihood (6.23) for QB, log joint for Gibbs; empty for NUTS).
        seconds: wall time of the fit, compilation included [s].
        samples: Bayesian methods only: dict of ``(num_chains, num_samples, ...)`` label-aligned
            draws with keys ``weights``, ``means``, ``covariances``.
        data: the data the fit saw, ``(num_samples, dim)`` (for diagnostics and checks).
        info: method-specific extras (e.g. ``num_divergences``, ``restart_log_likelihoods``).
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

    @property
    def num_components(self) -> int:
        return int(self.weights.shape[0])

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def to_inference_data(self):
        """ArviZ InferenceData with posterior, log_likelihood and posterior_predictive groups.

        Only for the Bayesian methods (``gibbs``, ``nuts``); built by
        :func:`toapos.analysis.diagnostics.mixture_inference_data`.
        """
        if self.samples is None:
            raise ValueError(f"method {self.method!r} has no posterior samples")
        from toapos.analysis.diagnostics import mixture_inference_data

        return mixture_inference_data(self)


# ----------------------------------------------------------------------------------------------
# fit_mixture: the one entry point (DESIGN.md 5)
# ----------------------------------------------------------------------------------------------

METHODS = ("em", "gibbs", "qb", "nuts")


def num_parameters(num_components: int, dim: int) -> int:
    """J(k) = k (d^2 + 3d)/2 + k - 1 free parameters of a full-covariance GMM (6.32)."""
    k, d = int(num_components), int(dim)
    return k * (d * d + 3 * d) // 2 + k - 1


def validate_data(data, num_components: int) -> np.ndarray:
    """Check data for a K-component fit and return it as a float ``(N, D)`` array.

    Raises:
        ValueError: (one line, naming the 0-based row where relevant) for data that are not 1-D or
            2-D, empty, non-finite (NaN/inf), constant, with fewer distinct points than
            components, or with fewer points than free parameters J(K) (6.32).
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
    distinct = np.unique(x, axis=0).shape[0]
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


def _warn_collapsed(covariances: np.ndarray, weights: np.ndarray, n: int, reg: float, method):
    """Warn when a component has collapsed onto (almost) a single point (variance at the floor)."""
    import warnings

    eig = np.linalg.eigvalsh(covariances)[:, 0]
    floor = max(10.0 * float(reg), 0.0)
    collapsed = [int(k) for k in np.flatnonzero((eig <= floor) | (weights * n < 1.0 + 1e-9))]
    if collapsed:
        warnings.warn(
            f"{method}: component(s) {collapsed} collapsed onto (nearly) a single point; their "
            f"covariance is held at the reg_covar floor {reg:.3g} (the likelihood is unbounded "
            "there). Consider fewer components or method='qb'.",
            RuntimeWarning,
            stacklevel=3,
        )


def _check_finite_fit(fit: MixtureFit) -> MixtureFit:
    for name in ("weights", "means", "covariances"):
        if not np.all(np.isfinite(getattr(fit, name))):
            raise ValueError(f"{fit.method}: the fit produced non-finite {name}; the data are "
                             "degenerate for this number of components")
    if not np.isfinite(fit.log_likelihood):
        raise ValueError(f"{fit.method}: non-finite log-likelihood at the estimate")
    return fit


def fit_mixture(
    data,
    num_components: int,
    *,
    method: str = "em",
    seed: int = 0,
    max_iter: int | None = None,
    tol: float | None = None,
    num_restarts: int | None = None,
    prior=None,
    num_warmup: int | None = None,
    num_samples: int | None = None,
    num_chains: int | None = None,
    init: str | None = None,
    reg_covar: float | None = None,
    point_estimate: str = "mean",
    a_rule: str = "K",
) -> MixtureFit:
    """Fit a K-component Gaussian mixture by ``em``, ``gibbs``, ``qb`` or ``nuts`` (DESIGN.md 5).

    Args:
        data: ``(N,)`` or ``(N, D)`` observations [units].
        num_components: K.
        method: ``"em"`` (Algorithm 5), ``"gibbs"`` (Algorithm 6), ``"qb"`` (Algorithm 7) or
            ``"nuts"`` (NumPyro NUTS, :func:`toapos.inference.nuts.fit_nuts`).
        seed: integer seed of every random choice.
        max_iter: EM/QB iteration cap (default 100, the thesis's).
        tol: EM/QB stopping threshold on the objective increase (default exp(-6) [A-28]).
        num_restarts: EM/QB parallel restarts (default 4 for EM, 1 for QB).
        prior: :class:`~toapos.models.mixture.MixturePrior` for gibbs/qb/nuts
            (default :func:`~toapos.models.mixture.default_prior`, SPEC 8.4 [NIT]).
        num_warmup: burn-in draws per chain (gibbs default 100, nuts default 500).
        num_samples: kept draws per chain (gibbs default 1000, nuts default 500).
        num_chains: chains (default 8 for gibbs, batched in one compiled call; 2 for nuts).
        init: EM/QB start: ``"mixed"`` (default: k-means++ and the thesis's random init
            alternately), ``"kmeans++"``, ``"random"`` [A-27]; QB also ``"prior"`` (draws from the
            priors (6.22) [A-18]).  Gibbs: ``"kmeans++"`` (default, one start per chain) or
            ``"prior"`` (Algorithm 6's prior draw).
        reg_covar: EM covariance floor [units^2] (default 1e-6 x mean data variance; QB default 0,
            its penalty B already keeps covariances positive definite).
        point_estimate: gibbs: ``"mean"`` (posterior mean after label alignment [A-16]) or
            ``"last"``.
        a_rule: QB: ``"K"`` (a = nu0 - K as printed) or ``"D"`` (a = nu0 - D) [A-17].

    Returns:
        :class:`MixtureFit`.

    Raises:
        ValueError: degenerate data (see :func:`validate_data`) or bad options.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    x = validate_data(data, num_components)
    k = int(num_components)
    if method == "em":
        from toapos.inference.em import fit_mixture_em

        fit = fit_mixture_em(x, k, seed=seed, max_iter=max_iter, tol=tol,
                             num_restarts=num_restarts, init=init, reg_covar=reg_covar)
    elif method == "qb":
        from toapos.inference.quasi_bayes import fit_mixture_qb

        fit = fit_mixture_qb(x, k, seed=seed, max_iter=max_iter, tol=tol, prior=prior,
                             num_restarts=num_restarts, init=init, reg_covar=reg_covar,
                             a_rule=a_rule)
    elif method == "gibbs":
        from toapos.inference.gibbs import fit_mixture_gibbs

        fit = fit_mixture_gibbs(x, k, seed=seed, prior=prior, num_warmup=num_warmup,
                                num_samples=num_samples, num_chains=num_chains,
                                point_estimate=point_estimate, init=init)
    else:
        try:
            from toapos.inference.nuts import fit_nuts
        except ImportError as err:  # pragma: no cover - depends on the other helper's module
            raise ValueError(f"method 'nuts' is not available yet: {err}") from err
        import time

        import jax

        from toapos.models.mixture import default_prior

        t0 = time.perf_counter()
        fit = fit_nuts(
            jax.random.PRNGKey(seed), x, k,
            prior=default_prior(x, k) if prior is None else prior,
            num_warmup=500 if num_warmup is None else num_warmup,
            num_samples=500 if num_samples is None else num_samples,
            num_chains=2 if num_chains is None else num_chains,
        )
        if not fit.seconds:
            from dataclasses import replace

            fit = replace(fit, seconds=time.perf_counter() - t0)
    return _check_finite_fit(fit)


def fit_record(fit: MixtureFit) -> dict[str, Any]:
    """The ``fit.json`` fields of one fit (DESIGN.md 5), JSON-ready (lists and floats).

    ``method, num_components, dim, weights, means, covariances, log_likelihood, aic, bic,
    num_iterations, converged, seconds``; AIC/BIC from the plain log-likelihood (6.33).
    """
    import math

    n = 0 if fit.data is None else int(np.asarray(fit.data).shape[0])
    j = num_parameters(fit.num_components, fit.dim)
    ll = float(fit.log_likelihood)
    return {
        "method": fit.method,
        "num_components": fit.num_components,
        "dim": fit.dim,
        "weights": np.asarray(fit.weights, dtype=float).tolist(),
        "means": np.asarray(fit.means, dtype=float).tolist(),
        "covariances": np.asarray(fit.covariances, dtype=float).tolist(),
        "log_likelihood": ll,
        "aic": -2.0 * ll + 2.0 * j,
        "bic": -2.0 * ll + j * math.log(n) if n > 0 else float("nan"),
        "num_iterations": int(fit.num_iterations),
        "converged": bool(fit.converged),
        "seconds": float(fit.seconds),
    }
