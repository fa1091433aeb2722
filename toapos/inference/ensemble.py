"""Former name of :mod:`toapos.inference.emcee_driver` (the emcee ensemble sampler driver)."""

from toapos.inference.emcee_driver import *  # noqa: F403
from toapos.inference.emcee_driver import __all__  # noqa: F401
