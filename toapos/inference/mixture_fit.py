"""``fit_mixture``: the one entry point of every mixture fitter (DESIGN.md 5, "Mixtures").

The container and its bookkeeping live in :mod:`toapos.inference.fit_result` (re-exported here).
"""

from __future__ import annotations

import numpy as np

from toapos.inference.em import fit_mixture_em
from toapos.inference.fit_result import (
    MixtureFit,
    check_finite_fit,
    fit_record,
    information_criteria,
    num_parameters,
    validate_data,
    validate_weights,
)
from toapos.inference.quasi_bayes import fit_mixture_qb

__all__ = ["METHODS", "MixtureFit", "fit_mixture", "fit_record", "information_criteria",
           "num_parameters", "validate_data", "validate_weights"]

METHODS = ("em", "gibbs", "qb", "nuts")
WEIGHTED_METHODS = ("em", "qb")
"""Methods that take sample weights (the Bayesian samplers do not)."""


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
        num_restarts: EM/QB parallel restarts (default 4).
        prior: :class:`~toapos.models.mixture.MixturePrior` for gibbs/qb/nuts
            (default :func:`~toapos.models.mixture.default_prior`, SPEC 8.4 [NIT]).
        num_warmup: burn-in draws per chain (gibbs default 500 [N-37], nuts default 500).
        num_samples: kept draws per chain (gibbs default 1000, nuts default 500).
        num_chains: chains (default 8 for gibbs, batched in one compiled call; 2 for nuts).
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

    Returns:
        :class:`MixtureFit`.

    Raises:
        ValueError: degenerate data (see :func:`validate_data`) or bad options.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    w = None
    if weights is not None:
        if method not in WEIGHTED_METHODS:
            raise ValueError(f"sample weights need method em or qb, not {method!r}")
        raw = np.asarray(data)
        w = validate_weights(weights, raw.shape[0] if raw.ndim else 0)
        data, w = raw[w > 0], w[w > 0]
    x = validate_data(data, num_components)
    k = int(num_components)
    if method == "em":
        fit = fit_mixture_em(x, k, seed=seed, max_iter=max_iter, tol=tol,
                             num_restarts=num_restarts, init=init, reg_covar=reg_covar,
                             weights=w)
    elif method == "qb":
        fit = fit_mixture_qb(x, k, seed=seed, max_iter=max_iter, tol=tol, prior=prior,
                             num_restarts=num_restarts, init=init, reg_covar=reg_covar,
                             a_rule=a_rule, weights=w)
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
    return check_finite_fit(fit)
