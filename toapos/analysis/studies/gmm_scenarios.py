"""Old name of :mod:`toapos.analysis.studies.mixtures` (``toapos study mixtures``)."""
from toapos.analysis.studies.mixtures import *  # noqa: F403
from toapos.analysis.studies.mixtures import __all__  # noqa: F401
