"""Former name of :mod:`toapos.inference.snapshot` (the snapshot position estimators).

Kept so that code written against the earlier layout keeps working; new code imports
:mod:`toapos.inference.snapshot`, and the noise containers from :mod:`toapos.models.noise`.
"""

from toapos.inference.snapshot import *  # noqa: F403
from toapos.inference.snapshot import __all__ as _snapshot_all
from toapos.models.noise import GaussianNoise, MixtureNoise
from toapos.models.position import negative_log_likelihood

__all__ = [*_snapshot_all, "GaussianNoise", "MixtureNoise", "negative_log_likelihood"]
