"""toapos: timing-based radio positioning with realistic, non-Gaussian NLOS errors.

The curated public API (docs/interfaces.md, "Python API").  Names are imported lazily on first
use, so ``import toapos`` (and the CLI's ``--help``) stays fast; ``dir(toapos)`` lists them all.

>>> import toapos
>>> fit = toapos.fit_mixture(errors, 3, method="qb")              # doctest: +SKIP
>>> positions = toapos.locate(log.measurements, log.stations)     # doctest: +SKIP
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> module that defines it
_EXPORTS = {
    # field logs
    "FieldLog": "toapos.io",
    "InputError": "toapos.io",
    "read_log": "toapos.io",
    "read_measurements": "toapos.io",
    "read_stations": "toapos.io",
    "errors_from_log": "toapos.io",
    # campaigns
    "CampaignConfig": "toapos.models.campaign",
    "simulate_campaign": "toapos.models.campaign",
    # mixtures
    "MixtureParams": "toapos.models.noise",
    "MixturePrior": "toapos.models.mixture",
    "default_prior": "toapos.models.mixture",
    "MixtureFit": "toapos.inference.mixture_fit",
    "fit_mixture": "toapos.inference.mixture_fit",
    "select_components": "toapos.inference.selection",
    "fit_groups": "toapos.analysis.network",
    "Selection": "toapos.inference.selection",
    "mixture_log_prob": "toapos.models.noise",
    "mixture_distribution": "toapos.models.distributions",
    "mixture_model": "toapos.models.mixture",
    "mixture_inference_data": "toapos.inference.inference_data",
    "summary_table": "toapos.analysis.diagnostics",
    # positioning and tracking
    "locate": "toapos.analysis.locate",
    "calibrate": "toapos.analysis.calibrate",
    "track": "toapos.analysis.track",
    "kalman_filter": "toapos.inference.kalman",
    "extended_kalman_filter": "toapos.inference.kalman",
    "unscented_transform": "toapos.inference.kalman",
    "filter_bank": "toapos.inference.filter_bank",
    "select_states": "toapos.inference.filter_bank",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'toapos' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
