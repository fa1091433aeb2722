"""Progress bars on stderr for long work; silent when ``quiet`` (the CLI's ``--quiet``)."""

from __future__ import annotations

import sys
from collections.abc import Iterable

from tqdm.auto import tqdm

__all__ = ["progress"]


def progress(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "",
             quiet: bool = False, unit: str = "it"):
    """Wrap ``iterable`` in a tqdm bar on stderr, or return a disabled bar when ``quiet``."""
    return tqdm(iterable, total=total, desc=desc, disable=quiet, file=sys.stderr, unit=unit,
                leave=False, dynamic_ncols=True)
