"""ArviZ InferenceData of a Bayesian mixture fit (gibbs, nuts): ``MixtureFit.to_inference_data``.

:func:`mixture_inference_data` turns a :class:`~toapos.inference.fit_result.MixtureFit` with
label-aligned draws into an ``arviz.InferenceData`` with the groups

- ``posterior``: ``weights (chain, draw, component)``, ``means (chain, draw, component, dim)``,
  ``covariances (chain, draw, component, dim, dim2)``, and the label-invariant summaries of
  :mod:`toapos.inference.convergence`: ``total_log_likelihood (chain, draw)`` (log p(e | psi),
  6.4) and ``log_density (chain, draw, point)`` (the mixture log-density at the fixed points,
  coordinate ``point_value``), whose R-hat and ESS label switching cannot fake or hide;
- ``log_likelihood``: ``obs (chain, draw, observation)``, log p(e_n | psi_draw) per
  observation (6.3), what ``az.waic``/``az.loo`` need;
- ``posterior_predictive``: ``obs (chain, draw, observation, dim)``, one replicated data set per
  draw (label s_n ~ Cat(pi), then e_n ~ N(mu^(s_n), Sigma^(s_n)));
- ``observed_data``: ``obs (observation, dim)``;
- ``sample_stats``: ``lp`` (log joint density, nuts: of the unconstrained parameters) and
  ``diverging`` for NUTS.

It lives in the inference layer so that :meth:`MixtureFit.to_inference_data` needs nothing from
above; the summaries, WAIC and PSIS-LOO built on it are in :mod:`toapos.analysis.diagnostics`
(which re-exports :func:`mixture_inference_data`).  ArviZ and xarray are imported only inside
:func:`mixture_inference_data`, as in :mod:`toapos.inference.convergence`, so importing this
module stays light.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from toapos.inference.convergence import invariant_draws
from toapos.inference.fit_result import MixtureFit
from toapos.models.distributions import GaussianMixture, MixtureWithBackground
from toapos.models.mixture import MixtureParams
from toapos.models.noise import UniformBackground, mixture_log_prob

__all__ = ["mixture_inference_data", "pointwise_log_likelihood", "posterior_variables"]


def _draws(fit: MixtureFit) -> MixtureParams:
    if fit.samples is None:
        raise ValueError(
            f"method {fit.method!r} has no posterior draws (only gibbs and nuts have diagnostics)"
        )
    s = fit.samples
    return MixtureParams(
        np.asarray(s["weights"]), np.asarray(s["means"]), np.asarray(s["covariances"])
    )


def _flat(draws: MixtureParams) -> tuple[MixtureParams, tuple[int, int]]:
    c, d = draws.weights.shape[:2]
    return MixtureParams(*(jnp.asarray(a.reshape((c * d,) + a.shape[2:])) for a in draws)), (c, d)


def _background(fit: MixtureFit, num_draws: int, dtype):
    """The per-draw outlier background ``(C * S,)`` leaves, or None for a plain mixture."""
    if fit.background is None or "outlier_weight" not in (fit.samples or {}):
        return None
    w0 = jnp.asarray(np.asarray(fit.samples["outlier_weight"]).reshape(num_draws), dtype)
    return UniformBackground(w0, *(jnp.broadcast_to(jnp.asarray(a, dtype),
                                                    (num_draws,) + np.shape(a))
                                   for a in (fit.background.low, fit.background.high)))


@jax.jit
def _pointwise(draws: MixtureParams, x: jax.Array, background=None) -> jax.Array:
    if background is None:
        return jax.lax.map(lambda p: mixture_log_prob(p, x), draws)
    return jax.lax.map(lambda a: mixture_log_prob(a[0], x, a[1]), (draws, background))


@jax.jit
def _replicate(keys: jax.Array, draws: MixtureParams, x: jax.Array, background=None):
    def one(key, p, b):
        mix = GaussianMixture(p.weights, p.means, jnp.linalg.cholesky(p.covariances))
        d = mix if b is None else MixtureWithBackground(mix, b)
        return d.sample(key, (x.shape[0],))

    if background is None:
        return jax.lax.map(lambda a: one(a[0], a[1], None), (keys, draws))
    return jax.lax.map(lambda a: one(*a), (keys, draws, background))


def _invariant(fit: MixtureFit) -> dict:
    """The fit's label-invariant summaries (computed by the sampler, else here)."""
    inv = (fit.info or {}).get("invariant")
    if inv is None:
        if fit.data is None:
            raise ValueError("the fit carries no data; cannot evaluate label-invariant summaries")
        draws = _draws(fit)
        bg = _background(fit, int(np.prod(draws.weights.shape[:2])), np.float64)
        if bg is not None:
            bg = UniformBackground(*(np.asarray(a).reshape(draws.weights.shape[:2]
                                                            + np.shape(a)[1:]) for a in bg))
        inv = invariant_draws(draws, np.asarray(fit.data), background=bg)
    return inv


def posterior_variables(fit: MixtureFit) -> tuple[dict, dict, dict]:
    """Posterior variables, their dims and extra coords (parameters + invariant summaries).

    Returns:
        ``(posterior, dims, coords)``: ``{name: (chain, draw, ...) array}`` with the aligned
        ``weights``/``means``/``covariances`` (and ``outlier_weight``), ``total_log_likelihood``
        and ``log_density``; their ArviZ dims; coords ``point`` (and ``point_value`` for D = 1).
    """
    draws = _draws(fit)
    inv = _invariant(fit)
    d = draws.means.shape[-1]
    pts = np.asarray(inv["points"])
    posterior = {"weights": draws.weights, "means": draws.means,
                 "covariances": draws.covariances,
                 "total_log_likelihood": np.asarray(inv["log_likelihood"]),
                 "log_density": np.asarray(inv["log_density"])}
    if "outlier_weight" in (fit.samples or {}):
        posterior["outlier_weight"] = np.asarray(fit.samples["outlier_weight"])
    dims = {"weights": ["component"], "means": ["component", "dim"],
            "covariances": ["component", "dim", "dim2"], "log_density": ["point"]}
    coords = {"point": np.arange(pts.shape[0])}
    if d == 1:
        coords["point_value"] = ("point", pts[:, 0])
    return posterior, dims, coords


def pointwise_log_likelihood(fit: MixtureFit) -> np.ndarray:
    """Return log p(e_n | psi_draw) for every draw and observation (6.3).

    Returns:
        ``(num_chains, num_samples, N)`` array.
    """
    flat, (c, d) = _flat(_draws(fit))
    x = jnp.asarray(fit.data, flat.means.dtype)
    bg = _background(fit, c * d, flat.means.dtype)
    return np.asarray(_pointwise(flat, x, bg)).reshape(c, d, -1)


def mixture_inference_data(fit: MixtureFit, *, seed: int = 0):
    """Build the ArviZ InferenceData of a gibbs or nuts fit (groups in the module docstring).

    Args:
        fit: a Bayesian :class:`MixtureFit` (``samples`` and ``data`` set).
        seed: seed of the posterior predictive replicates.

    Returns:
        ``arviz.InferenceData``.
    """
    import arviz as az
    import xarray as xr

    draws = _draws(fit)
    if fit.data is None:
        raise ValueError("the fit carries no data; cannot build log_likelihood/observed_data")
    c, s, k, d = draws.means.shape
    flat, _ = _flat(draws)
    x = jnp.asarray(fit.data, flat.means.dtype)
    bg = _background(fit, c * s, flat.means.dtype)
    loglik = np.asarray(_pointwise(flat, x, bg)).reshape(c, s, -1)
    keys = jax.random.split(jax.random.PRNGKey(seed), c * s)
    replicas = np.asarray(_replicate(keys, flat, x, bg)).reshape(c, s, x.shape[0], d)
    sample_stats = {}
    info = fit.info or {}
    if "potential_energy" in info:
        sample_stats["lp"] = -np.asarray(info["potential_energy"]).reshape(c, s)
    if fit.method == "nuts" and "diverging" in info:
        sample_stats["diverging"] = np.asarray(info["diverging"]).reshape(c, s).astype(bool)
    posterior, dims, extra = posterior_variables(fit)
    coords = {
        "component": np.arange(k),
        "dim": np.arange(d),
        "dim2": np.arange(d),
        "observation": np.arange(x.shape[0]),
        "point": extra["point"],
    }
    dims["obs"] = ["observation", "dim"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        idata = az.from_dict(
            posterior=posterior,
            posterior_predictive={"obs": replicas},
            observed_data={"obs": np.asarray(fit.data)},
            sample_stats=sample_stats or None,
            coords=coords,
            dims=dims,
            attrs={"method": fit.method, "num_components": k, "dim": d},
        )
    # pointwise log-likelihood: one value per observation (the data point is the vector e_n)
    loglik_da = xr.DataArray(
        loglik,
        dims=("chain", "draw", "observation"),
        coords={
            "chain": idata.posterior.chain,
            "draw": idata.posterior.draw,
            "observation": coords["observation"],
        },
    )
    idata.add_groups(log_likelihood=xr.Dataset({"obs": loglik_da}))
    if "point_value" in extra:
        idata.posterior = idata.posterior.assign_coords(point_value=extra["point_value"])
    return idata
