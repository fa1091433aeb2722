"""Field logs: schema, reading, validation and atomic writing (DESIGN.md 4).

pandas lives here, in ``cli`` and in ``analysis`` only; the numerical core never sees a DataFrame.

Every user mistake raises :class:`InputError` with one line that names the file, the 1-based row
(as a spreadsheet shows it: the header is row 1, the first data row is row 2), the column and what
was expected.  The CLI prints that line and exits with status 2.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "InputError",
    "atomic_path",
    "write_json",
    "write_table",
    "write_text",
]


class InputError(ValueError):
    """A user mistake in an input file or option: one line, shown without a traceback.

    Args:
        message: what was wrong and what was expected.
        path: the file concerned, if any.
        row: 1-based spreadsheet row (header = 1), if any.
        column: the column concerned, if any.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | os.PathLike | None = None,
        row: int | None = None,
        column: str | None = None,
    ):
        self.path = None if path is None else str(path)
        self.row = row
        self.column = column
        self.detail = message
        where = []
        if self.path is not None:
            where.append(self.path)
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column '{column}'")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` only on success.

    A failure inside the block removes the temporary file and leaves ``path`` untouched, so an
    earlier result is never lost or half-written.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix, dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def _json_default(obj: Any):
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "__array__"):
        return np.asarray(obj).tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically; NumPy/JAX arrays become lists."""
    text = json.dumps(obj, indent=2, default=_json_default, allow_nan=False) + "\n"
    return write_text(path, text)


def write_table(path: str | os.PathLike, frame) -> Path:
    """Write a pandas DataFrame atomically as CSV or Parquet, by the extension of ``path``.

    Raises:
        InputError: for an extension other than ``.csv`` or ``.parquet``.
    """
    target = Path(path)
    ext = target.suffix.lower()
    if ext not in (".csv", ".parquet"):
        raise InputError("expected an output file ending in .csv or .parquet", path=target)
    with atomic_path(target) as tmp:
        if ext == ".csv":
            frame.to_csv(tmp, index=False)
        else:
            frame.to_parquet(tmp, index=False)
    return target
