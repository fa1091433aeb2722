"""The result of fitting a Gaussian mixture, shared by every method (DESIGN.md 5, "Mixtures")."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["MixtureFit"]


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
