"""Raw table cells -> typed columns, vectorised with pyarrow (the cell rules of docs/field-logs.md).

Private helpers of :mod:`toapos.io`.  A *column of cells* is one of

* a pyarrow text array (``string``/``large_string``): every CSV column, Parquet and in-memory
  text;
* a pyarrow boolean array (Parquet or in-memory booleans, nulls allowed);
* a pyarrow float64 array (a CSV number column parsed by the reader; null = empty cell);
* a NumPy numeric array (Parquet or in-memory numbers; NaN = null for floats);
* a NumPy object array (in-memory cells of mixed Python types: the rare, slow, exact path).

Each conversion gives exactly what the Python rules give cell by cell (``str.strip``, ``float``,
``re.fullmatch``; the frozen cell-by-cell reader in ``tests/reference/python_field_log.py`` is the
oracle).  Where a C kernel's rule could differ from Python's (non-ASCII digits, underscores in
numbers, ``nan``/``inf`` spellings) the cell goes through the Python function, called once per
*distinct* value.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

#: The characters ``str.strip()`` removes (``c.isspace()``), so trimming in C matches Python.
WHITESPACE = ("\t\n\x0b\x0c\r\x1c\x1d\x1e\x1f \x85\xa0\u1680\u2000\u2001\u2002\u2003\u2004\u2005"
              "\u2006\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000")
#: Decimal numbers on which pyarrow's parser and Python's ``float`` agree (both correctly rounded).
#: pyarrow reads a *finite* number only from this syntax (and ``nan``/``inf`` spellings, which are
#: non-finite, so bad, for both); Python also reads ``1_000``, non-ASCII digits and surrounding
#: spaces, so a column that pyarrow cannot cast goes through this pattern and Python.
_PLAIN_NUMBER = r"^[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?$"
_INT_DECIMAL = re.compile(r"([+-]?\d+)\.0*")
_ASCII_INT_DECIMAL = r"^([+-]?[0-9]+)\.0*$"


def is_text(cells) -> bool:
    return isinstance(cells, (pa.Array, pa.ChunkedArray)) and (
        pa.types.is_string(cells.type) or pa.types.is_large_string(cells.type)
        or pa.types.is_string_view(cells.type))


def is_float(cells) -> bool:
    """A pyarrow float64 column (CSV numbers parsed by the reader; null = empty cell)."""
    return isinstance(cells, pa.Array) and pa.types.is_float64(cells.type)


def all_finite(cells: pa.Array) -> bool:
    """Whether every non-null value of a pyarrow float column is finite."""
    x = cells.to_numpy(zero_copy_only=False)
    return bool(np.isfinite(x).sum() == len(cells) - cells.null_count)


def empty(cells) -> np.ndarray:
    """Empty cells of a stored column (text ``""``, a null number)."""
    if is_float(cells):
        return to_numpy(pc.is_null(cells)) if cells.null_count else np.zeros(len(cells), bool)
    return equal(cells, "")


def is_bool(cells) -> bool:
    return isinstance(cells, pa.Array) and pa.types.is_boolean(cells.type)


def to_numpy(mask) -> np.ndarray:
    """A pyarrow boolean result as a NumPy bool array (nulls -> False)."""
    return mask.fill_null(False).to_numpy(zero_copy_only=False)


def item(cells, i: int) -> Any:
    """The Python value of cell ``i`` (``None`` for a null)."""
    if isinstance(cells, pa.Array):
        return cells[i].as_py()
    return cells[i]


def map_distinct(cells, fn: Callable[[Any], Any], type: pa.DataType | None = None) -> pa.Array:
    """``fn`` applied to every cell, computed once per distinct value (exact Python semantics).

    ``cells`` is a pyarrow array without nulls or a hashable NumPy array; ``type`` is the result
    type (default string).
    """
    type = pa.string() if type is None else type
    if isinstance(cells, pa.Array):
        encoded = pc.dictionary_encode(cells)
        mapped = pa.array([fn(v) for v in encoded.dictionary.to_pylist()], type=type)
        return mapped.take(encoded.indices)
    try:
        codes, uniques = pd.factorize(cells, use_na_sentinel=False)
    except TypeError:  # unhashable cells (lists, dicts): one call per cell
        return pa.array([fn(v) for v in cells], type=type)
    mapped = pa.array([fn(v) for v in uniques], type=type)
    return mapped.take(pa.array(codes))


# --- one cell (messages and the exact fallbacks) ------------------------------------------------


def float_text(v: float) -> str:
    if math.isnan(v):
        return ""
    if v.is_integer() and abs(v) < 1e16:
        return str(int(v))
    return repr(v)


def cell_text(v: Any) -> str:
    if v is None or v is pd.NA:
        return ""
    if isinstance(v, str):
        return v.strip()
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return float_text(float(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return str(v).strip()


def id_text(text: str) -> str:
    m = _INT_DECIMAL.fullmatch(text)
    return m.group(1) if m else text


def q(text: str, limit: int = 40) -> str:
    """Quote a user's cell for a one-line message: escaped line breaks, long cells shortened."""
    text = str(text)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return "'" + text.replace("\r", "\\r").replace("\n", "\\n").replace("\t", "\\t") + "'"


def found(cells, i: int) -> str:
    """How a message shows cell ``i``: quoted text, "an empty cell" or "NaN/null"."""
    v = item(cells, i)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        numeric = isinstance(cells, np.ndarray) and cells.dtype != object
        return "NaN/null" if numeric else "an empty cell"
    if isinstance(v, str) and not v.strip():
        return "an empty cell"
    return q(cell_text(v))


def _python_float(text: str) -> float:
    """``float(text)``, NaN when it is not a number (the caller marks it bad)."""
    try:
        return float(text)
    except ValueError:
        return math.nan


# --- whole columns --------------------------------------------------------------------------------


def trimmed(cells) -> pa.Array:
    """Text cells trimmed as ``str.strip`` trims; null -> ``""``.

    pyarrow's ``utf8_trim_whitespace`` removes exactly the characters ``str.isspace`` names (a test
    checks every code point).  Text columns are stored trimmed (see :func:`text_cells`).
    """
    return pc.utf8_trim_whitespace(cells.fill_null(""))


def text_cells(cells) -> pa.Array:
    """A pyarrow text column as stored in a table: one chunk, trimmed, nulls as ``""``.

    Every message shows cells trimmed and an empty or null cell as "an empty cell", so nothing a
    message needs is lost.
    """
    if isinstance(cells, pa.ChunkedArray):
        cells = cells.combine_chunks()
    if not pa.types.is_string_view(cells.type):
        data = cells.buffers()[2]
        octets = np.frombuffer(data, dtype=np.uint8) if data is not None else np.zeros(0, np.uint8)
        if octets.size == 0 or (octets.min() > 0x20 and octets.max() < 0x80):
            return cells.fill_null("")  # no whitespace anywhere (all of it is <= 0x20 or not ASCII)
    return trimmed(cells)


def text_bytes(text: pa.Array) -> int | None:
    """Bytes of all the cells of a string array (from its offsets; None for other arrays)."""
    if not (pa.types.is_string(text.type) or pa.types.is_large_string(text.type)) or \
            not isinstance(text, pa.Array):
        return None
    if len(text) == 0:
        return 0
    width = np.int64 if pa.types.is_large_string(text.type) else np.int32
    offsets = np.frombuffer(text.buffers()[1], dtype=width, count=len(text) + 1,
                            offset=text.offset * np.dtype(width).itemsize)
    return int(offsets[-1] - offsets[0])


def _has_byte(text: pa.Array, byte: int) -> bool:
    """Whether the cells' bytes may hold ``byte`` (True unless the data buffer shows it does
    not: a scan of the bytes, without a per-cell call)."""
    size = text_bytes(text)
    if size is None:
        return True
    if size == 0:
        return False
    width = np.int64 if pa.types.is_large_string(text.type) else np.int32
    start = int(np.frombuffer(text.buffers()[1], dtype=width, count=1,
                              offset=text.offset * np.dtype(width).itemsize)[0])
    data = np.frombuffer(text.buffers()[2], dtype=np.uint8, count=size, offset=start)
    return bool((data == byte).any())


def encode(text: pa.Array) -> tuple[np.ndarray, list[str]]:
    """``(codes, values)``: ``text == values[codes]`` for a text column without nulls."""
    if len(text) and text.null_count == 0 and text_bytes(text) == 0:  # every cell empty
        return np.zeros(len(text), dtype=np.int64), [""]
    encoded = pc.dictionary_encode(text)
    return (encoded.indices.to_numpy(zero_copy_only=False).astype(np.int64),
            encoded.dictionary.to_pylist())


def as_text(cells) -> pa.Array:
    """Cells as trimmed text, ``""`` for empty/null (a pyarrow string array)."""
    if is_text(cells):
        return cells  # stored trimmed
    if is_bool(cells):
        return pc.if_else(cells, "true", "false").fill_null("")
    if isinstance(cells, pa.Array):
        cells = cells.to_numpy(zero_copy_only=False)
    if cells.dtype.kind in "iu":
        return pc.cast(pa.array(cells), pa.string())
    if cells.dtype.kind == "f":
        return map_distinct(cells.astype(np.float64), float_text)
    return map_distinct(cells, cell_text)


def as_ids(cells) -> pa.Array:
    """Cells as ids: trimmed text; an integer-valued decimal like ``1.0`` reads as ``1``."""
    text = as_text(cells)
    if not _has_byte(text, 0x2E) or not pc.any(pc.match_substring(text, ".")).as_py():
        return text  # no decimal point anywhere: nothing to rewrite
    ascii_only = pc.all(pc.string_is_ascii(text)).as_py()
    if ascii_only is not False:  # on ASCII, RE2's [0-9] is Python's \d
        return pc.replace_substring_regex(text, pattern=_ASCII_INT_DECIMAL, replacement=r"\1")
    return map_distinct(text, id_text)


def lower(text: pa.Array) -> pa.Array:
    """``str.lower`` of every cell (once per distinct value: exact for any alphabet)."""
    return map_distinct(text, str.lower)


def equal(text: pa.Array, value: str) -> np.ndarray:
    return to_numpy(pc.equal(text, value))


def isin(text: pa.Array, values) -> np.ndarray:
    return to_numpy(pc.is_in(text, value_set=pa.array(list(values), type=pa.string())))


def as_numbers(cells) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse cells as floats: ``(values, missing, bad)``; bad = unparsable, boolean or non-finite.

    ``values`` is NaN where missing or bad.
    """
    if isinstance(cells, np.ndarray) and cells.dtype.kind in "fiu":
        x = cells.astype(np.float64)
        missing = np.isnan(x)
        return x, missing, np.isinf(x)
    if is_bool(cells):
        missing = to_numpy(pc.is_null(cells))
        return np.full(len(cells), np.nan), missing, ~missing
    if is_float(cells):
        x = cells.to_numpy(zero_copy_only=False)  # nulls as NaN
        if not cells.null_count:
            return x, np.zeros(len(x), dtype=bool), ~np.isfinite(x)
        missing = to_numpy(pc.is_null(cells))
        return x, missing, ~missing & ~np.isfinite(x)
    if is_text(cells):
        t = cells  # stored trimmed
        n = len(t)
        missing = equal(t, "")
        try:  # every cell a number pyarrow reads: its finite values are Python's (see above)
            x = pc.cast(t if not missing.any() else t.filter(pa.array(~missing)),
                        pa.float64()).to_numpy(zero_copy_only=False, writable=True)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            pass
        else:
            if missing.any():
                full = np.full(n, np.nan)
                full[~missing] = x
                x = full
            bad = ~missing & ~np.isfinite(x)
            x[bad] = np.nan
            return x, missing, bad
        plain = to_numpy(pc.match_substring_regex(t, _PLAIN_NUMBER))
        x = np.full(n, np.nan)
        if plain.any():
            try:
                x[plain] = pc.cast(t.filter(pa.array(plain)), pa.float64()).to_numpy()
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                plain[:] = False  # leave every cell to Python below
        other = ~plain & ~missing
        if other.any():
            x[other] = map_distinct(t.filter(pa.array(other)), _python_float,
                                    pa.float64()).to_numpy(zero_copy_only=False)
        bad = ~missing & ~np.isfinite(x)
        x[bad] = np.nan
        return x, missing, bad
    if isinstance(cells, pa.Array):
        cells = np.asarray(cells.to_pylist(), dtype=object)
    n = len(cells)
    x = np.full(n, np.nan)
    missing = np.zeros(n, dtype=bool)
    bad = np.zeros(n, dtype=bool)
    for i, v in enumerate(cells):
        if isinstance(v, (bool, np.bool_)):
            bad[i] = True
            continue
        t = cell_text(v)
        if not t:
            missing[i] = True
            continue
        f = _python_float(t)
        if math.isfinite(f):
            x[i] = f
        else:
            bad[i] = True
    return x, missing, bad


def longer_than(cells: pa.Array, limit: int) -> bool:
    """Whether some text cell has more than ``limit`` characters."""
    if len(cells) == 0 or (pc.max(pc.binary_length(cells)).as_py() or 0) <= limit:
        return False  # no cell has that many bytes, so none that many characters
    return (pc.max(pc.utf8_length(cells)).as_py() or 0) > limit


def str_series(text: pa.Array) -> pd.Series:
    """A pyarrow string array as a pandas ``str`` column (no per-cell Python objects)."""
    return pa.chunked_array([text], type=text.type).to_pandas().astype(str)
