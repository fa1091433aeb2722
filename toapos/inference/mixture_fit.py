"""``fit_mixture``: the one entry point of every mixture fitter (docs/interfaces.md, "Python API").

It validates the data, then dispatches through :data:`BACKENDS`, a table of each method's
``fit_mixture_<method>`` and the options it takes.  The container and its bookkeeping live in
:mod:`toapos.inference.fit_result` (re-exported here).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import jax
import numpy as np

from toapos.inference.em import check_background_share
from toapos.inference.fit_result import (
    MixtureFit,
    check_finite_fit,
    fit_record,
    information_criteria,
    num_parameters,
    validate_data,
    validate_weights,
)

__all__ = ["BACKENDS", "METHODS", "MixtureFit", "fit_mixture", "fit_record",
           "information_criteria", "num_parameters", "validate_data", "validate_weights"]


def fit_mixture_nuts(x, num_components, *, seed=0, prior=None, num_warmup=None,
                     num_samples=None, num_chains=None, outliers="uniform"):
    """NUTS on the mixture program: :func:`toapos.inference.nuts.fit_nuts` with its defaults
    (500 warm-up and 500 kept draws per chain, 2 chains; the outlier background by default)."""
    from toapos.inference.nuts import fit_nuts

    t0 = time.perf_counter()
    fit = fit_nuts(
        jax.random.PRNGKey(seed), x, num_components, prior=prior,
        num_warmup=500 if num_warmup is None else num_warmup,
        num_samples=500 if num_samples is None else num_samples,
        num_chains=2 if num_chains is None else num_chains, outliers=outliers,
    )
    return fit if fit.seconds else replace(fit, seconds=time.perf_counter() - t0)


@dataclass(frozen=True)
class Backend:
    """One row of :data:`BACKENDS`: where a method's fitter lives and the options it takes.

    The fitter's module is imported on first use (:attr:`fit`): the samplers import NumPyro,
    a third of a second that an EM fit does not need.
    """

    module: str
    function: str
    options: tuple[str, ...]

    @property
    def fit(self) -> Callable[..., MixtureFit]:
        return getattr(importlib.import_module(self.module), self.function)

    @property
    def weights(self) -> bool:
        return "weights" in self.options

    @property
    def outliers(self) -> bool:
        return "outliers" in self.options


_EMQB = ("seed", "max_iter", "tol", "num_restarts", "init", "reg_covar", "weights", "outliers")
BACKENDS: dict[str, Backend] = {
    "em": Backend("toapos.inference.em", "fit_mixture_em", (*_EMQB, "row_tol", "start_rows",
                                                            "screen_iter")),
    "qb": Backend("toapos.inference.quasi_bayes", "fit_mixture_qb", (*_EMQB, "prior", "a_rule")),
    "gibbs": Backend("toapos.inference.gibbs", "fit_mixture_gibbs",
                     ("seed", "prior", "num_warmup", "num_samples", "num_chains",
                      "point_estimate", "init", "outliers", "kernel")),
    "nuts": Backend("toapos.inference.mixture_fit", "fit_mixture_nuts",
                    ("seed", "prior", "num_warmup", "num_samples", "num_chains", "outliers")),
}
"""method -> (``fit_mixture_<method>``, the :func:`fit_mixture` options it takes)."""

METHODS = ("em", "gibbs", "qb", "nuts")
WEIGHTED_METHODS = tuple(m for m in METHODS if BACKENDS[m].weights)
"""Methods that take sample weights."""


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
    weights=None,
    outliers: str | None = "uniform",
    row_tol: float | None = None,
    start_rows: int | None = None,
    screen_iter: int | None = None,
    kernel: str | None = None,
) -> MixtureFit:
    """Fit a K-component Gaussian mixture by ``em``, ``gibbs``, ``qb`` or ``nuts``.

    The interface: docs/interfaces.md, "Python API".

    Args:
        data: ``(N,)`` or ``(N, D)`` observations [units].
        num_components: K.
        method: ``"em"`` (Algorithm 5), ``"gibbs"`` (Algorithm 6), ``"qb"`` (Algorithm 7) or
            ``"nuts"`` (NumPyro NUTS, :func:`toapos.inference.nuts.fit_nuts`).
        seed: integer seed of every random choice.
        max_iter: EM/QB iteration cap (default 100, the thesis's).
        tol: EM/QB stopping threshold on the objective increase (default exp(-6) [A-28]).
        num_restarts: EM/QB parallel restarts (default 4).
        prior: :class:`~toapos.models.mixture.MixturePrior` for gibbs/qb/nuts
            (default :func:`~toapos.models.mixture.default_prior`, [N-24]).
        num_warmup: burn-in draws per chain (gibbs default 500 [N-37], nuts default 500).
        num_samples: kept draws per chain (gibbs: 500 for the default kernel, each the last of
            8 iterations [N-66], 1000 for ``kernel="imh"``/``"alg6"``; nuts default 500).
        num_chains: chains (gibbs: 16 for the default kernel, 8 for ``"imh"``/``"alg6"``
            [N-66], batched in one compiled call; 2 for nuts).
        init: EM/QB start: ``"mixed"`` (default: k-means++ and the thesis's random init
            alternately), ``"kmeans++"``, ``"random"`` [A-27]; QB also ``"prior"`` (draws from the
            priors (6.22) [A-18]).  Gibbs: ``"kmeans++"`` (default, one start per chain) or
            ``"prior"`` (Algorithm 6's prior draw).
        reg_covar: EM covariance floor [units^2] (default 1e-6 x the mean squared robust scale,
            1.4826 MAD, of the data [N-25]; QB default 0, its penalty B already keeps
            covariances positive definite).
        point_estimate: gibbs: ``"mean"`` (posterior mean after label alignment [A-16]) or
            ``"last"``.
        a_rule: QB: ``"K"`` (a = nu0 - K as printed) or ``"D"`` (a = nu0 - D) [A-17].
        weights: em/qb: ``(N,)`` non-negative frequency weights of the rows: the weighted
            log-likelihood ``sum_n w_n log p(x_n)`` is maximised, so integer weights fit like the
            row-expanded data; rows of weight 0 are dropped; N of AIC/BIC is ``sum(weights)``.
        outliers: ``"uniform"`` (default): a uniform outlier background over the data range
            (a box for D > 1) beside the K Gaussian components, in every method (EM/QB fit w0,
            Gibbs/NUTS sample it; ``MixtureFit.background``) [N-36]; None: the plain mixture.
        row_tol: EM: per-row part of the stopping threshold ``max(tol, row_tol * N)`` (default
            1e-6 [N-57], or 0 when ``tol`` is given: then ``tol`` is the threshold, the thesis's
            absolute rule).
        start_rows: EM with at least 65,536 rows: the restarts run on a random subsample of
            this many rows (default 32,768), the best continues on all rows [N-58]; 0 runs
            them on all rows.
        screen_iter: EM: after this many iterations only the best restart continues (default
            10 [N-59]; 0 runs every restart to the end).
        kernel: gibbs only: ``"joint"`` (default: Algorithm-6 sweeps plus label-symmetrised
            independence MH moves on (psi, w0) [N-51]), ``"imh"`` (the earlier independence
            moves, w0 fixed in them [N-37]) or ``"alg6"`` (Algorithm 6 alone, the thesis's).

    Returns:
        :class:`MixtureFit`.

    Raises:
        ValueError: degenerate data (see :func:`validate_data`) or bad options.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    backend = BACKENDS[method]
    w = None
    if weights is not None:
        if not backend.weights:
            raise ValueError(f"sample weights need method {' or '.join(WEIGHTED_METHODS)}, "
                             f"not {method!r}")
        raw = np.asarray(data)
        w = validate_weights(weights, raw.shape[0] if raw.ndim else 0)
        data, w = raw[w > 0], w[w > 0]
    x = validate_data(data, num_components)
    if outliers not in ("uniform", None):
        raise ValueError(f"outliers must be 'uniform' or None, got {outliers!r}")
    if kernel is not None and method != "gibbs":
        raise ValueError(f"kernel is an option of method 'gibbs', not {method!r}")
    options = {"seed": seed, "max_iter": max_iter, "tol": tol, "num_restarts": num_restarts,
               "prior": prior, "num_warmup": num_warmup, "num_samples": num_samples,
               "num_chains": num_chains, "init": init, "reg_covar": reg_covar,
               "point_estimate": point_estimate, "a_rule": a_rule, "weights": w,
               "outliers": outliers, "row_tol": row_tol, "start_rows": start_rows,
               "screen_iter": screen_iter, "kernel": kernel}
    fit = backend.fit(x, int(num_components), **{name: options[name] for name in backend.options})
    return check_finite_fit(check_background_share(fit))
