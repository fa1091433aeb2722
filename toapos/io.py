"""Field logs: schema, reading, validation and atomic writing (docs/field-logs.md).

pandas lives here, in ``cli`` and in ``analysis`` only; the numerical core never sees a DataFrame.

Every user mistake raises :class:`InputError` with one line that names the file, the 1-based row
(as a spreadsheet shows it: the header is row 1, the first data row is row 2), the column and what
was expected.  The CLI prints that line and exits with status 2.
"""

from __future__ import annotations

import codecs
import contextlib
import csv
import dataclasses
import glob
import json
import math
import os
import re
import stat
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from io import StringIO
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from toapos import _cells
from toapos.constants import SPEED_OF_LIGHT

__all__ = [
    "KINDS",
    "MEASUREMENT_COLUMNS",
    "STATION_COLUMNS",
    "TIMING_KINDS",
    "FieldLog",
    "GroupedValues",
    "InputError",
    "ValueTable",
    "ValuesPart",
    "atomic_path",
    "combine_value_parts",
    "frame_values_part",
    "group_codes",
    "errors_from_log",
    "log_from_frames",
    "read_log",
    "read_grouped_values",
    "read_measurements",
    "read_stations",
    "WHERE_HELP",
    "parse_where",
    "read_value_table",
    "read_values_part",
    "summarize_errors",
    "table_files",
    "write_json",
    "write_table",
    "where_mask",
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
        text = f"{prefix}: {message}" if prefix else message
        super().__init__(" ".join(text.splitlines()))  # one line, whatever the user's cells hold

    def __reduce__(self):  # keeps path/row/column across processes (Dask workers)
        return _input_error, (self.detail, self.path, self.row, self.column)


def _input_error(detail, path, row, column) -> InputError:
    return InputError(detail, path=path, row=row, column=column)


def _output_mode(target: Path) -> int:
    """Permissions of a new output: the existing file's, else 0o666 minus the umask.

    (``mkstemp`` creates 0o600 files; a result should be as readable as any ``open()``-ed file.)
    """
    with contextlib.suppress(OSError):
        return target.stat().st_mode & 0o7777
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _hold(target: Path) -> int | None:
    """An open descriptor of the file ``target`` (on POSIX), so that replacing it does not free
    its blocks inside ``os.replace`` (tens of ms for a file of 100 MB); None if there is none."""
    if os.name != "posix":
        return None
    try:  # (non-blocking: a FIFO there must not wait for a writer)
        fd = os.open(target, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        return None
    return fd


def _release(fd: int | None):
    """Close ``fd`` of a replaced output on a thread (returned; None without ``fd``): the file
    system frees the old file's blocks there, while the caller goes on."""
    if fd is None:
        return None
    import threading

    thread = threading.Thread(target=os.close, args=(fd,), daemon=True)
    thread.start()
    return thread


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` only on success.

    A failure inside the block removes the temporary file and leaves ``path`` untouched, so an
    earlier result is never lost or half-written.

    Raises:
        InputError: the output cannot be created there (its folder is a file, no permission,
            ``path`` is a directory).
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix,
                                   dir=target.parent)
    except OSError as err:
        raise InputError(f"cannot write the output here ({err.strerror or err})",
                         path=target) from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, _output_mode(target))
        old = _hold(target)
        try:
            os.replace(tmp_path, target)
        except OSError as err:
            raise InputError(f"cannot write the output here ({err.strerror or err})",
                             path=target) from None
        finally:
            _release(old)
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
        if ext == ".parquet":
            if isinstance(frame, pd.DataFrame):  # what to_parquet(index=False) does, minus pandas
                import pyarrow.parquet as pq

                table = pa.Table.from_pandas(frame, preserve_index=False)
                # dictionary pages for the text, flag and integer columns only: a float column of
                # measurements rarely repeats, and trying (then dropping) a dictionary for it
                # costs a quarter of the write (the same table reads back)
                pq.write_table(table, tmp, use_dictionary=[
                    f.name for f in table.schema if not pa.types.is_floating(f.type)])
            else:
                frame.to_parquet(tmp, index=False)
        elif not (isinstance(frame, pd.DataFrame) and _write_csv_arrow(frame, tmp)):
            frame.to_csv(tmp, index=False)
    return target


#: Below 2**53 every integer is a float64, so an integral float's ``repr`` is its digits + ``.0``.
_EXACT_INTEGERS = 2.0**53


def _float_text(x: np.ndarray) -> pa.Array:
    """float64 cells as ``repr`` writes them (Python's shortest round trip), NaN as ``""``.

    Each distinct value is formatted once where values repeat: in runs (a truth position on
    every row of its epoch), else when a sample of the column shows few distinct values (SNRs,
    times).  Values are compared by their bits, so 0.0 and -0.0 stay apart.
    """
    n = len(x)
    if n < 64:
        return _float_cells(x)
    bits = np.ascontiguousarray(x).view(np.int64)
    change = bits[1:] != bits[:-1]
    runs = int(change.sum()) + 1

    def by_runs() -> pa.Array:  # the first value of each run, repeated
        starts = np.concatenate([[0], np.flatnonzero(change) + 1])
        return _float_cells(x[starts]).take(pa.array(np.concatenate([[0], np.cumsum(change)])))

    if runs <= n // 8:
        return by_runs()
    if len(np.unique(bits[:4096])) < 1024:  # few distinct values in a sample: hash them
        codes, distinct = pd.factorize(bits)
        if len(distinct) < n // 4:
            return _float_cells(distinct.view(np.float64)).take(pa.array(codes))
    return by_runs() if runs <= 3 * n // 4 else _float_cells(x)


def _float_cells(x: np.ndarray) -> pa.Array:
    """float64 cells as ``repr`` writes them, NaN as ``""``, each cell formatted on its own.

    Four kinds of cells, each formatted in one vectorised call, then put back in order:

    * integral values below 2**53 (not -0.0): the int64's digits and ``.0`` (exact: every such
      integer is a float64, so no shorter decimal reads back as it);
    * other finite values with 1e-4 <= |x| < 1e10: pyarrow's cast (the same shortest digits
      as ``repr``, laid out the same in that range; pyarrow switches to an exponent at 1e10 and
      below 1e-6, Python's ``repr`` at 1e16 and below 1e-4);
    * NaN: empty;
    * the rest (tiny, huge, infinite, -0.0): Python's ``repr``, one call per cell.
    """
    n = len(x)
    with np.errstate(invalid="ignore"):
        size = np.abs(x)
        nan = np.isnan(x)
        whole = (x == np.trunc(x)) & (size < _EXACT_INTEGERS) & ~((x == 0) & np.signbit(x))
        plain = ~whole & (size >= 1e-4) & (size < 1e10)  # NaN and inf compare False
    odd = ~(whole | plain | nan)
    if 8 * int(np.count_nonzero(plain)) >= 7 * n:  # mostly plain: cast all, mend the rest
        return _mend(pc.cast(pa.array(x), pa.string()), ~plain, x)
    parts, places = [], []
    for mask, make in (
            (plain, lambda v: pc.cast(pa.array(v), pa.string())),
            (whole, lambda v: pc.binary_join_element_wise(
                pc.cast(pa.array(v.astype(np.int64)), pa.string()), ".0", "")),
            (nan, lambda v: pa.repeat(pa.scalar("", pa.string()), len(v))),
            (odd, lambda v: pa.array([repr(float(c)) for c in v], type=pa.string()))):
        if mask.all():
            return make(x)
        at = np.flatnonzero(mask)
        if at.size:
            parts.append(make(x[at]))
            places.append(at)
    if not parts:
        return pa.array([], type=pa.string())
    order = np.empty(n, dtype=np.int64)
    order[np.concatenate(places)] = np.arange(n, dtype=np.int64)
    return pa.concat_arrays(parts).take(pa.array(order))


def _mend(text: pa.Array, wrong: np.ndarray, x: np.ndarray) -> pa.Array:
    """``text`` (pyarrow's cast of every cell of ``x``) with the ``wrong`` cells (not plain:
    NaN, integral, tiny, huge) formatted as :func:`_float_cells` formats them, in one
    sequential pass (no gather of the whole column)."""
    at = np.flatnonzero(wrong)
    if not at.size:
        return text
    return pc.replace_with_mask(text, pa.array(wrong), _float_cells(x[at]))


def _csv_cells(column: pd.Series) -> pa.Array | None:
    """One column as pyarrow cells that pyarrow writes exactly as ``DataFrame.to_csv`` would.

    float64 as ``repr`` (shortest round trip; NaN empty), integers as digits, booleans as
    ``True``/``False`` (NA empty), text as is.  ``None`` for any other dtype.
    """
    dtype = column.dtype
    if dtype == np.float64:
        return _float_text(column.to_numpy())
    if pd.api.types.is_integer_dtype(dtype):
        return pa.array(column)
    if pd.api.types.is_bool_dtype(dtype):
        flags = pa.array(column, type=pa.bool_())
        return pc.if_else(flags, "True", "False").fill_null("")
    if isinstance(dtype, pd.StringDtype) or (
            isinstance(dtype, pd.CategoricalDtype) and
            pd.api.types.is_string_dtype(dtype.categories.dtype)):
        text = pa.array(column.astype(str) if isinstance(dtype, pd.CategoricalDtype) else column)
        if not (pa.types.is_string(text.type) or pa.types.is_large_string(text.type)):
            text = pc.cast(text, pa.string())  # (the writer takes large_string as it is)
        return text.fill_null("") if text.null_count else text
    if pd.api.types.is_object_dtype(dtype):
        try:
            return pa.array(column.to_numpy(), type=pa.string()).fill_null("")
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            return None
    return None


#: Rows per block of the CSV writer: blocks are formatted on a thread pool while the blocks
#: before them are written, so formatting and writing overlap.
_CSV_BLOCK_ROWS = 1 << 17
#: Rows pyarrow's writer lays out at a time (its default, 1,024, costs ~15 % more).
_CSV_BATCH_ROWS = 1 << 13


def _csv_block(frame: pd.DataFrame, start: int, stop: int) -> pa.Table | None:
    """Rows ``start:stop`` of ``frame`` as a table of :func:`_csv_cells` (None: not writable)."""
    columns = []
    for j in range(frame.shape[1]):
        cells = _csv_cells(frame.iloc[start:stop, j])
        if cells is None:
            return None
        columns.append(cells)
    return pa.table({f"c{j}": c for j, c in enumerate(columns)})


def _write_csv_arrow(frame: pd.DataFrame, path: Path) -> bool:
    """Write ``frame`` as ``frame.to_csv(path, index=False)`` writes it, with pyarrow's C writer.

    Returns False when a column has another dtype, a cell would need quoting (a delimiter,
    quote or line break in it), the frame has one column (pandas quotes an empty cell there) or
    duplicate column names: :meth:`DataFrame.to_csv` then writes it (over whatever was written
    to ``path``, a temporary file of :func:`atomic_path`).
    """
    import pyarrow.csv as pv

    if frame.shape[1] < 2 or not frame.columns.is_unique:
        return False
    from concurrent.futures import ThreadPoolExecutor

    buffer = StringIO()
    csv.writer(buffer, lineterminator="\n").writerow([str(c) for c in frame.columns])
    options = pv.WriteOptions(include_header=False, quoting_style="none",
                              batch_size=_CSV_BATCH_ROWS)
    n = len(frame)
    # pyarrow and NumPy free the GIL: blocks are formatted on every core, written in order
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool, open(path, "wb") as f:
        blocks = [pool.submit(_csv_block, frame, start, min(start + _CSV_BLOCK_ROWS, n))
                  for start in range(0, n, _CSV_BLOCK_ROWS)]
        try:
            f.write(buffer.getvalue().encode("utf-8"))
            for block in blocks:
                table = block.result()
                if table is None:
                    return False
                pv.write_csv(table, f, options)
        except pa.ArrowInvalid:
            return False
        finally:
            for block in blocks:
                block.cancel()
    return True


# ----------------------------------------------------------------------------------------------
# Field-log schema v1 (docs/field-logs.md)
# ----------------------------------------------------------------------------------------------

#: Measurement kinds of the v1 format.
KINDS = ("toa", "tof", "tdoa", "aoa", "rss")
#: Kinds whose ``value`` is a range in metres (after unit conversion).
TIMING_KINDS = ("toa", "tof", "tdoa")
#: Columns of the normalised measurements table, in this order.
MEASUREMENT_COLUMNS = (
    "time_s",
    "kind",
    "station",
    "ref_station",
    "value",
    "ue",
    "snr_db",
    "true_x_m",
    "true_y_m",
    "los",
    "row",
)
#: Columns of the normalised stations table, in this order.
STATION_COLUMNS = ("station", "x_m", "y_m", "site", "azimuth_deg", "height_m")

_MEAS_REQUIRED = ("time_s", "kind", "station", "value")
_ST_REQUIRED = ("station", "x_m", "y_m")
#: Columns of the field-log tables that are only ever read as numbers (parsed by the CSV reader).
_MEAS_NUMBERS = frozenset({"time_s", "value", "snr_db", "true_x_m", "true_y_m"})
_ST_NUMBERS = frozenset({"x_m", "y_m", "azimuth_deg", "height_m"})
#: Accepted ``unit`` cells (lower-cased) per kind; empty = the kind's default (m, rad, dBm).
#: Times convert as ``s``: ``value * c`` and ``ns``: ``value * c / 1e9`` (whole nanoseconds then
#: convert with a single rounding).
_UNITS = {
    "toa": ("", "m", "s", "ns"),
    "tof": ("", "m", "s", "ns"),
    "tdoa": ("", "m", "s", "ns"),
    "aoa": ("", "rad"),
    "rss": ("", "dbm"),
}
_LOS_TRUE = frozenset({"true", "t", "yes", "y", "1", "1.0", "los"})
_LOS_FALSE = frozenset({"false", "f", "no", "n", "0", "0.0", "nlos"})


class FieldLog(NamedTuple):
    """A validated field log: both normalised tables and where they came from.

    Fields:
        measurements: DataFrame with :data:`MEASUREMENT_COLUMNS` (one row per measurement, in
            file order; ``value`` in metres for timing kinds, rad for aoa, dBm for rss).
        stations: DataFrame with :data:`STATION_COLUMNS` (one row per station, file order).
        measurements_path: the measurements file as given (used in error messages).
        stations_path: the stations file as given.
    """

    measurements: pd.DataFrame
    stations: pd.DataFrame
    measurements_path: str
    stations_path: str


@dataclass(frozen=True)
class _Table:
    """Raw cells of one input table before validation.

    ``cells[name]`` holds one column of cells (see :mod:`toapos._cells`: pyarrow text or boolean
    arrays, NumPy numbers, or NumPy objects for mixed in-memory cells).  ``rows`` are the 1-based
    spreadsheet rows of the data rows (header = ``header_row``); ``files``, when given, names the
    source file of every row (a table gathered from several files).
    """

    path: str
    header_row: int
    names: tuple[str, ...]
    cells: dict[str, Any]
    rows: np.ndarray
    files: np.ndarray | None = None
    #: For a table whose number columns were parsed by the CSV reader (typed): reads the file
    #: again with every cell as text, for the exact message of a problem (see :func:`_checked`).
    reopen: Any = None

    def position(self, column: str) -> int:
        return self.names.index(column) if column in self.names else len(self.names)

    def where(self, i: int) -> str:
        """The file of data row ``i``."""
        return self.path if self.files is None else str(self.files[i])


def _norm_name(name: Any, fold_case: bool = True) -> str:
    name = str(name).replace("\ufeff", "").strip()
    return name.lower() if fold_case else name


_TABLE_SUFFIXES = (".csv", ".parquet")


def table_files(path: str | os.PathLike) -> list[str] | None:
    """The files of a table given as a directory or a glob pattern; ``None`` for a single file.

    A directory means every ``.csv``/``.parquet`` file below it (recursively, sorted by path;
    names starting with ``.`` or ``_`` -- ``_SUCCESS``, ``.crc`` -- are skipped).  A pattern
    (``*``, ``?``, ``[``; ``**`` recursive) that is not itself an existing path means its matching
    files, sorted.

    Raises:
        InputError: a directory without table files, or a pattern matching no file.
    """
    shown = str(path)
    p = Path(path)
    if p.is_dir():
        files = sorted(
            str(f) for f in p.rglob("*")
            if f.suffix.lower() in _TABLE_SUFFIXES and f.is_file()
            and not any(part.startswith((".", "_")) for part in f.relative_to(p).parts))
        if not files:
            raise InputError("is a directory without .csv or .parquet files; expected a table "
                             "file or a directory of them", path=shown)
        return files
    if not p.exists() and any(c in shown for c in "*?["):
        files = sorted(f for f in glob.glob(shown, recursive=True) if Path(f).is_file())
        if not files:
            raise InputError("no file matches this pattern", path=shown)
        return files
    return None


def _open_table(path: str | os.PathLike, fold_case: bool = True,
                numeric: frozenset[str] = frozenset()) -> _Table:
    """Read a CSV or Parquet file into raw cells, or raise a one-line :class:`InputError`.

    Column names are trimmed and, with ``fold_case`` (field logs), lower-cased.  ``numeric``
    names columns that are only ever read as numbers: a well-formed CSV has them parsed by the
    C reader itself (see :func:`_parse_csv_arrow`).
    """
    shown = str(path)
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in _TABLE_SUFFIXES:
        found = _q(p.suffix) if p.suffix else "no extension"
        raise InputError(
            f"expected a file ending in .csv or .parquet, found {found} "
            "(export spreadsheets as 'CSV UTF-8')",
            path=shown,
        )
    if not p.exists():
        raise InputError("no such file", path=shown)
    try:
        data = p.read_bytes()
    except IsADirectoryError:
        raise InputError("is a directory; expected a .csv or .parquet file", path=shown) from None
    except OSError as err:
        raise InputError(f"cannot read the file ({err.strerror or err})", path=shown) from None
    if not data[:65536].removeprefix(codecs.BOM_UTF8).strip() and (
            len(data) <= 65536 or not data.removeprefix(codecs.BOM_UTF8).strip()):
        raise InputError("the file is empty; expected a header row naming the columns", path=shown,
                         row=1)
    if ext == ".csv":
        return _parse_csv(shown, data, fold_case, numeric)
    return _parse_parquet(shown, data, fold_case)


def _decode(shown: str, data: bytes) -> str:
    encoding = "utf-16" if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)) else None
    try:
        return data.decode(encoding or "utf-8-sig")
    except UnicodeDecodeError as err:
        if data.startswith(b"PK\x03\x04"):
            raise InputError("this is a zip/Excel file, not CSV text; export the sheet as "
                             "'CSV UTF-8'", path=shown) from None
        row = data[: err.start].count(b"\n") + 1
        raise InputError(
            f"expected UTF-8 text, found the byte 0x{data[err.start]:02x} "
            "(save the file as 'CSV UTF-8')",
            path=shown,
            row=row,
        ) from None


def _delimiter(first: str) -> str:
    """The one of ``,`` ``;`` tab that the header line holds most (``,`` when none)."""
    return max(",;\t", key=first.count) if any(d in first for d in ",;\t") else ","


def _parse_csv(shown: str, data: bytes, fold_case: bool = True,
               numeric: frozenset[str] = frozenset()) -> _Table:
    """Parse CSV bytes: pyarrow for well-formed files, the exact Python parser otherwise."""
    table = _parse_csv_arrow(shown, data, fold_case, numeric)
    return table if table is not None else _parse_csv_python(shown, data, fold_case)


_NOT_NEWLINE = re.compile(rb"[^\r\n]")
#: Python's csv module refuses longer fields ("field larger than field limit").
_CSV_FIELD_LIMIT = csv.field_size_limit()


def _short_lines(body: bytes, start: int, limit: int) -> bool:
    """Whether no line of ``body[start:]`` is longer than ``limit`` bytes (a sufficient test:
    every aligned window of ``(limit + 2) // 2`` bytes holds a line break, so no run of
    ``limit + 1`` bytes without one fits between two of them)."""
    width = (limit + 2) // 2
    end = len(body)
    return all(body.find(b"\n", at, at + width) >= 0 or body.find(b"\r", at, at + width) >= 0
               for at in range(start, end - width + 1, width))


def _parse_csv_arrow(shown: str, data: bytes, fold_case: bool = True,
                     numeric: frozenset[str] = frozenset()) -> _Table | None:
    """Parse a well-formed CSV in C (pyarrow); ``None`` when the file needs the Python parser.

    Well-formed: UTF-8 (or UTF-16 with BOM), the header alone on the first line, the same number
    of cells on every row, no NUL byte, no cell longer than Python's csv field limit.  Blank rows
    and all-empty rows are skipped but counted, as :func:`_parse_csv_python` counts them; anything
    else (ragged rows, bad bytes, a blank first line) goes to the Python parser, which produces
    the same table and every one-line message.

    The columns named in ``numeric`` are parsed as float64 by the reader (on its threads, no
    text kept; an empty cell is null) when every cell of them is a finite number in the syntax
    pyarrow and Python's ``float`` read alike (the same parser as ``pc.cast``, see
    :mod:`toapos._cells`): the values are those of the text route.  Any other cell there (text,
    ``nan``, spaces only, ...) and the file is read as text.  Such a table carries ``reopen``: a
    problem found later is reported from the text cells (:func:`_checked`).
    """
    import pyarrow.csv as pv

    if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        try:
            data = data.decode("utf-16").encode("utf-8")
        except UnicodeDecodeError:
            return None
    body = data.removeprefix(codecs.BOM_UTF8)
    if b"\x00" in body:
        return None
    end = body.find(b"\n")
    try:
        first_line = (body if end < 0 else body[:end]).decode("utf-8")
    except UnicodeDecodeError:
        return None
    pieces = first_line.splitlines()
    if len(pieces) != 1 or not pieces[0].strip():
        return None
    first = pieces[0]
    delimiter = _delimiter(first)
    records = list(csv.reader(StringIO(first + "\nend", newline=""), delimiter=delimiter))
    if len(records) != 2 or records[1] != ["end"]:
        return None  # the header row continues on the next line (a quoted line break)
    header = records[0]
    if not any(cell.strip() for cell in header) or max(map(len, header)) > _CSV_FIELD_LIMIT:
        return None
    width = len(header)
    internal = [f"c{j}" for j in range(width)]
    start = len(body) if end < 0 else end + 1
    names = [_norm_name(h, fold_case) for h in header]
    typed = {j for j, name in enumerate(names) if name and name in numeric}
    if typed and not _short_lines(body, start, _CSV_FIELD_LIMIT):
        typed = set()  # a line as long as the csv field limit: the text route checks its cells
    columns = None
    if _NOT_NEWLINE.search(body, start):
        source = pa.py_buffer(body).slice(start)

        def read(typed: set[int]) -> pa.Table:
            return pv.read_csv(
                pa.BufferReader(source),
                read_options=pv.ReadOptions(column_names=internal),
                parse_options=pv.ParseOptions(delimiter=delimiter, ignore_empty_lines=False,
                                              newlines_in_values=body.find(b'"', start) >= 0),
                convert_options=pv.ConvertOptions(
                    column_types={c: pa.float64() if j in typed else pa.string()
                                  for j, c in enumerate(internal)},
                    null_values=[""], strings_can_be_null=False,
                    quoted_strings_can_be_null=False),
            )

        if typed:
            with contextlib.suppress(pa.ArrowInvalid, pa.ArrowNotImplementedError,
                                     pa.ArrowKeyError):
                parsed = read(typed)
                columns = [parsed.column(j).combine_chunks() if j in typed
                           else _cells.text_cells(parsed.column(j)) for j in range(width)]
                if not all(_cells.all_finite(columns[j]) for j in typed):
                    columns = None  # nan, inf, 1e999: the text route names the cell as written
        if columns is None:
            typed = set()
            try:
                parsed = read(typed)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowKeyError):
                return None  # ragged rows, invalid UTF-8, ...: the Python parser says exactly what
            columns = [_cells.text_cells(parsed.column(j)) for j in range(width)]
    else:
        typed = set()
        columns = [pa.array([], type=pa.string()) for _ in range(width)]
    if any(_cells.longer_than(c, _CSV_FIELD_LIMIT) for j, c in enumerate(columns)
           if j not in typed):
        return None
    rows = np.arange(2, len(columns[0]) + 2, dtype=np.int64)
    blank = _cells.empty(columns[0])
    if blank.any():
        for c in columns[1:]:
            blank &= _cells.empty(c)
        if blank.any():
            keep = pa.array(~blank)
            columns = [c.filter(keep) for c in columns]
            rows = rows[~blank]
    table = _named_cells(shown, header, columns, rows, 1, fold_case)
    if not typed:
        return table
    return dataclasses.replace(table, reopen=lambda: _parse_csv(shown, data, fold_case))


def _named_cells(shown: str, header: list[str], columns: list, rows: np.ndarray,
                 header_row: int, fold_case: bool = True) -> _Table:
    names = [_norm_name(h, fold_case) for h in header]
    cells = {}
    for name, column in zip(names, columns, strict=True):
        if name == "":
            continue  # columns without a header name are ignored
        if name in cells:
            raise InputError("this column appears twice in the header; expected unique names",
                             path=shown, row=header_row, column=name)
        cells[name] = column
    return _Table(shown, header_row, tuple(cells), cells, rows)


def _parse_csv_python(shown: str, data: bytes, fold_case: bool = True) -> _Table:
    """Parse CSV text record by record with Python's csv module (any file; exact messages)."""
    text = _decode(shown, data)
    first = next((line for line in text.splitlines() if line.strip()), "")
    delimiter = _delimiter(first)
    reader = csv.reader(StringIO(text, newline=""), delimiter=delimiter)
    header: list[str] | None = None
    header_row = 1
    records: list[list[str]] = []
    rows: list[int] = []
    try:
        for number, record in enumerate(reader, start=1):
            if not any(cell.strip() for cell in record):
                continue  # a blank spreadsheet row: skipped, but it still counts as a row
            if header is None:
                header, header_row = record, number
            else:
                records.append(record)
                rows.append(number)
    except csv.Error as err:
        raise InputError(f"cannot parse the CSV ({err})", path=shown, row=reader.line_num) from None
    if header is None:  # only blank lines (e.g. a UTF-16 file holding just its BOM)
        raise InputError("the file is empty; expected a header row", path=shown, row=1)
    width = len(header)
    for record, number in zip(records, rows, strict=True):
        if len(record) > width and any(cell.strip() for cell in record[width:]):
            raise InputError(
                f"found {len(record)} cells but the header has {width} columns; expected one "
                f"cell per header column (a value containing an unquoted {_q(delimiter)}, such as "
                "a decimal comma?)",
                path=shown,
                row=number,
            )
    columns = [_cells.text_cells(pa.array([r[j] if j < len(r) else "" for r in records],
                                          type=pa.string())) for j in range(width)]
    return _named_cells(shown, header, columns, np.asarray(rows, dtype=np.int64), header_row,
                        fold_case)


def _parse_parquet(shown: str, data: bytes, fold_case: bool = True) -> _Table:
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(pa.BufferReader(pa.py_buffer(data)))
    except Exception as err:  # pyarrow raises several types for a corrupt or foreign file
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise InputError(f"cannot read it as Parquet ({reason})", path=shown) from None
    # a pandas index stored as columns (to_parquet(index=True)) is the frame's index, not data
    meta = table.schema.pandas_metadata or {}
    index = {c for c in meta.get("index_columns", []) if isinstance(c, str)}
    nullable = {c.get("name") for c in meta.get("columns", [])
                if str(c.get("numpy_type", "")).startswith(("Int", "UInt"))}
    cells = {}
    for j, field in enumerate(table.schema):
        if field.name in index:
            continue
        name = _norm_name(field.name, fold_case)
        if name == "":
            continue
        if name in cells:
            raise InputError("this column appears twice; expected unique names", path=shown,
                             row=1, column=name)
        cells[name] = _arrow_cells(table.column(j), nullable_int=field.name in nullable)
    rows = np.arange(2, table.num_rows + 2, dtype=np.int64)
    return _Table(shown, 1, tuple(cells), cells, rows)


def _arrow_cells(column: pa.ChunkedArray, nullable_int: bool = False):
    """A Parquet column as cells, typed as pandas reads it: integers with nulls become floats,
    unless pandas wrote them from a nullable integer column (``nullable_int``): then objects."""
    t = column.type
    if pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_string_view(t):
        return _cells.text_cells(column)
    if pa.types.is_boolean(t):
        return column.combine_chunks()
    if pa.types.is_floating(t):
        return column.cast(pa.float64()).to_numpy()
    if pa.types.is_integer(t):
        if column.null_count and nullable_int:
            return np.asarray(column.to_pylist(), dtype=object)
        if column.null_count:
            return pc.cast(column, pa.float64(), safe=False).to_numpy()
        return column.to_numpy()
    return _series_cells(column.to_pandas())  # dates, decimals, categories: through pandas


def _frame_table(frame: pd.DataFrame, shown: str, rows: np.ndarray | None = None,
                 files: np.ndarray | None = None, fold_case: bool = True) -> _Table:
    """Raw cells of a DataFrame (in memory): data row k is spreadsheet row k + 2."""
    cells = {}
    for column in frame.columns:
        name = _norm_name(column, fold_case)
        if name == "":
            continue
        if name in cells:
            raise InputError("this column appears twice; expected unique names", path=shown,
                             row=1, column=name)
        cells[name] = _series_cells(frame[column])
    if rows is None:
        rows = np.arange(2, len(frame) + 2, dtype=np.int64)
    return _Table(shown, 1, tuple(cells), cells, rows, files)


def _series_cells(series: pd.Series):
    dtype = series.dtype
    if pd.api.types.is_bool_dtype(dtype):
        return pa.array(series.to_numpy(dtype=object, na_value=None), type=pa.bool_())
    if pd.api.types.is_float_dtype(dtype):
        return series.to_numpy(dtype=np.float64, na_value=np.nan)
    if pd.api.types.is_integer_dtype(dtype):
        if series.isna().any():
            return series.to_numpy(dtype=object, na_value=None)
        return series.to_numpy()
    if isinstance(dtype, pd.StringDtype):
        return _cells.text_cells(pa.array(series.array))
    values = series.to_numpy(dtype=object, copy=True)
    values[pd.isna(series).to_numpy()] = None
    try:
        return _cells.text_cells(pa.array(values, type=pa.string()))
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return values  # mixed Python types: converted cell by cell


# --- cells -> typed columns (toapos._cells) ---------------------------------------------------

_q = _cells.q


class _Problems:
    """Collect the first violation of each check; raise the one on the earliest row."""

    def __init__(self, table: _Table):
        self.table = table
        self.first: tuple[tuple[int, int], str, str] | None = None

    def add(self, mask: np.ndarray, column: str, message) -> None:
        """Record the first row of ``mask``; ``message`` is a str or ``f(i) -> str``."""
        if not np.any(mask):
            return
        i = int(np.argmax(mask))
        key = (i, self.table.position(column))
        if self.first is None or key < self.first[0]:
            self.first = (key, column, message(i) if callable(message) else message)

    def raise_first(self) -> None:
        if self.first is not None:
            (i, _), column, message = self.first
            raise InputError(message, path=self.table.where(i), row=int(self.table.rows[i]),
                             column=column)


def _require(table: _Table, required: tuple[str, ...], what: str) -> None:
    for name in required:
        if name not in table.cells:
            have = ", ".join(table.names) if table.names else "none"
            raise InputError(
                f"missing required column; a {what} table needs {', '.join(required)} "
                f"(the header has: {have})",
                path=table.path,
                row=table.header_row,
                column=name,
            )
    if len(table.rows) == 0:
        raise InputError(f"no data rows below the header; expected at least one {what} row",
                         path=table.path, row=table.header_row + 1)


def _numbers(table: _Table, problems: _Problems, column: str, *, required: bool,
             parsed=None):
    """Finite floats of ``column`` (NaN where optional and empty); records violations.

    ``parsed``: ``_cells.as_numbers`` of the column, if already computed.
    """
    n = len(table.rows)
    if column not in table.cells:
        return np.full(n, np.nan), np.ones(n, dtype=bool)
    cells = table.cells[column]
    x, missing, bad = parsed if parsed is not None else _cells.as_numbers(cells)

    def message(i: int) -> str:
        found = _cells.found(cells, i)
        hint = ""
        t = _cells.cell_text(_cells.item(cells, i))
        if "," in t:
            with contextlib.suppress(ValueError):
                float(t.replace(",", "."))
                hint = " (write decimals with a point, not a comma)"
        empty = " or an empty cell" if not required else ""
        return f"expected a finite number{empty}, found {found}{hint}"

    problems.add(bad | (missing & required), column, message)
    return x, missing


def _texts(table: _Table, column: str, *, ids: bool = False) -> pa.Array:
    if column not in table.cells:
        return pa.array(np.full(len(table.rows), "", dtype=object), type=pa.string())
    return (_cells.as_ids if ids else _cells.as_text)(table.cells[column])


def _a(kind: str) -> str:
    return f"an {kind}" if kind in ("aoa", "rss") else f"a {kind}"


def _file_column(files: np.ndarray) -> pd.Categorical:
    return pd.Categorical(files)


def _codes(table: _Table, column: str, lookup=None,
           common: tuple[str, ...] = ()) -> tuple[np.ndarray, list[str]]:
    """``(code per row, lower-cased distinct texts)`` of a low-cardinality text column.

    The code is the index of the row's distinct text, or ``lookup(text)`` of it (Python semantics,
    once per distinct value).  An absent column reads as empty cells.  ``common``: the cells a
    column usually holds (exact texts); when every cell is one of them, they are looked up in
    that short list instead of hashing the column's distinct values (the same codes).
    """
    cells = table.cells.get(column)
    if common and _cells.is_text(cells):
        at = pc.index_in(cells, value_set=pa.array(common, type=pa.string()))
        if at.null_count == 0:
            codes = at.to_numpy(zero_copy_only=False).astype(np.int64)
            values = [v.lower() for v in common]
            if lookup is None:
                return codes, values
            return np.asarray([lookup(v) for v in values], dtype=np.int64)[codes], values
    if column not in table.cells:
        codes, values = np.zeros(len(table.rows), dtype=np.int64), [""]
    elif _cells.is_bool(table.cells[column]):  # as_text's "false", "true", "" without the text
        flags = table.cells[column]
        codes = np.where(_cells.to_numpy(pc.is_null(flags)), 2,
                         flags.fill_null(False).to_numpy(zero_copy_only=False).astype(np.int64))
        values = ["false", "true", ""]
    else:
        codes, values = _cells.encode(_cells.as_text(table.cells[column]))
        values = [v.lower() for v in values]
    if lookup is None or not values:
        return codes, values
    return np.asarray([lookup(v) for v in values], dtype=np.int64)[codes], values


#: Tables of at least this many rows have their columns converted on several threads.
_PARALLEL_ROWS = 50_000
_POOL: list = []


def _in_parallel(tasks: dict[str, Any], rows: int) -> dict[str, Any]:
    """``{name: fn()}`` of independent column conversions, on a thread pool for large tables.

    They are pyarrow and NumPy kernels that release the GIL, so the cores share them; the
    results are the same as one after the other.
    """
    if rows < _PARALLEL_ROWS or (os.cpu_count() or 1) < 2:
        return {name: fn() for name, fn in tasks.items()}
    if not _POOL or _POOL[0] != os.getpid():  # (a forked child has none of the pool's threads)
        from concurrent.futures import ThreadPoolExecutor

        _POOL[:] = [os.getpid(), ThreadPoolExecutor(max_workers=os.cpu_count() or 1,
                                                    thread_name_prefix="toapos-io")]
    futures = {name: _POOL[1].submit(fn) for name, fn in tasks.items()}
    return {name: f.result() for name, f in futures.items()}


#: ``los`` cells as files usually spell them (pandas writes True/False).
_LOS_COMMON = tuple(dict.fromkeys(
    ["", *sorted(_LOS_TRUE | _LOS_FALSE)]
    + [f(v) for f in (str.title, str.upper) for v in sorted(_LOS_TRUE | _LOS_FALSE)]))


def _los_code(t: str) -> int:
    """A lower-cased ``los`` cell: 1 true, 0 false, -1 empty (unknown), -2 not a flag."""
    return 1 if t in _LOS_TRUE else 0 if t in _LOS_FALSE else -1 if not t else -2


def _kind_code(t: str) -> int:
    return KINDS.index(t) if t in KINDS else -1


def _measurements(table: _Table) -> pd.DataFrame:
    _require(table, _MEAS_REQUIRED, "measurements")
    has_x, has_y = "true_x_m" in table.cells, "true_y_m" in table.cells
    if has_x != has_y:
        given, absent = ("true_x_m", "true_y_m") if has_x else ("true_y_m", "true_x_m")
        raise InputError(f"{given} is given but {absent} is missing; expected both truth columns "
                         "or neither", path=table.path, row=table.header_row, column=absent)
    item, equal = _cells.item, _cells.equal
    cells = table.cells
    tasks = {c: (lambda c=c: _cells.as_numbers(cells[c])) for c in _MEAS_NUMBERS if c in cells}
    tasks.update({
        "kind": lambda: _codes(table, "kind", _kind_code, KINDS),
        "station": lambda: _texts(table, "station", ids=True),
        "ref_station": lambda: _texts(table, "ref_station", ids=True),
        "unit": lambda: _codes(table, "unit"),
        "ue": lambda: _texts(table, "ue", ids=True),
        "los": lambda: _codes(table, "los", _los_code, _LOS_COMMON),
    })
    done = _in_parallel(tasks, len(table.rows))
    problems = _Problems(table)
    time_s, _ = _numbers(table, problems, "time_s", required=True, parsed=done.get("time_s"))

    raw_kind = table.cells["kind"]
    kind, _ = done["kind"]
    known = kind >= 0
    problems.add(~known, "kind", lambda i: "expected one of toa, tof, tdoa, aoa, rss, found "
                 + _cells.found(raw_kind, i))

    station = done["station"]
    problems.add(equal(station, ""), "station", "expected a station id, found an empty cell")

    ref = done["ref_station"]
    tdoa = kind == KINDS.index("tdoa")
    no_ref = equal(ref, "")
    if "ref_station" in table.cells:
        problems.add(tdoa & no_ref, "ref_station",
                     "a tdoa row needs the id of its reference station i, found an empty cell")
    else:
        problems.add(tdoa, "ref_station", "a tdoa row needs the id of its reference station i, "
                     "but the file has no ref_station column")
    if "ref_station" in table.cells:
        problems.add(tdoa & ~no_ref & _cells.to_numpy(pc.equal(ref, station)), "ref_station",
                     lambda i: f"the reference station equals the station ({_q(item(ref, i))}); "
                     "a tdoa needs two different stations")
        problems.add(known & ~tdoa & ~no_ref, "ref_station",
                     lambda i: f"ref_station is only for tdoa rows; expected an empty cell on "
                     f"{_a(KINDS[kind[i]])} row, found {_q(item(ref, i))}")

    value, _ = _numbers(table, problems, "value", required=True, parsed=done.get("value"))
    unit, units = done["unit"]
    unit_text = np.asarray(units, dtype=object)
    if "unit" in table.cells:
        # accepted[k, u]: unit u is allowed on kind k
        accepted = np.array([[u in _UNITS[k] for u in units] for k in KINDS], dtype=bool)
        ok = ~known | accepted[np.maximum(kind, 0), unit]

        def unit_message(i: int) -> str:
            k = KINDS[kind[i]]
            allowed = {"aoa": "'rad'", "rss": "'dBm'"}.get(k, "'m', 's' or 'ns'")
            return (f"expected an empty cell or {allowed} for {_a(k)} row, found "
                    + _cells.found(table.cells["unit"], i))

        problems.add(~ok, "unit", unit_message)
    timing = known & (kind <= KINDS.index("tdoa"))
    assert KINDS[:3] == TIMING_KINDS
    with np.errstate(over="ignore"):
        value = np.where(timing & (unit_text == "s")[unit], value * SPEED_OF_LIGHT, value)
        value = np.where(timing & (unit_text == "ns")[unit], value * SPEED_OF_LIGHT / 1e9, value)
    problems.add(np.isinf(value), "value", lambda i: "expected a time whose range in metres is "
                 f"finite, found {_cells.found(table.cells['value'], i)} {unit_text[unit[i]]}")

    ue = done["ue"]
    ue = pc.if_else(pc.equal(ue, ""), "0", ue)
    snr_db, _ = _numbers(table, problems, "snr_db", required=False, parsed=done.get("snr_db"))
    true_x, miss_x = _numbers(table, problems, "true_x_m", required=False,
                              parsed=done.get("true_x_m"))
    true_y, miss_y = _numbers(table, problems, "true_y_m", required=False,
                              parsed=done.get("true_y_m"))
    problems.add(miss_x & ~miss_y, "true_x_m", "true_x_m is empty but true_y_m is given; expected "
                 "both truth coordinates or neither")
    problems.add(miss_y & ~miss_x, "true_y_m", "true_y_m is empty but true_x_m is given; expected "
                 "both truth coordinates or neither")

    los, _ = done["los"]  # 1 true, 0 false, -1 empty (unknown), -2 not a flag
    if "los" in table.cells:
        raw_los = table.cells["los"]
        problems.add(los == -2, "los", lambda i: "expected true/false (or 1/0, yes/no, los/nlos) "
                     "or an empty cell, found " + _cells.found(raw_los, i))

    problems.raise_first()
    frame = pd.DataFrame({
        "time_s": time_s,
        "kind": _cells.str_series(pa.array(KINDS).take(pa.array(kind))),
        "station": _cells.str_series(station),
        "ref_station": _cells.str_series(ref),
        "value": value.astype(np.float64),
        "ue": _cells.str_series(ue),
        "snr_db": snr_db,
        "true_x_m": true_x,
        "true_y_m": true_y,
        "los": pd.arrays.BooleanArray(los == 1, los < 0),
        "row": table.rows.astype(np.int64),
    })
    if table.files is not None:
        frame["file"] = _file_column(table.files)
    return frame


def _stations(table: _Table) -> pd.DataFrame:
    _require(table, _ST_REQUIRED, "stations")
    problems = _Problems(table)
    station = _texts(table, "station", ids=True)
    problems.add(_cells.equal(station, ""), "station",
                 "expected a station id, found an empty cell")
    ids = station.to_numpy(zero_copy_only=False)
    duplicate, first = _repeats(ids)
    problems.add(duplicate, "station", lambda i: f"station id {_q(ids[i])} appears again "
                 f"(first on row {table.rows[first[i]]}); expected unique ids")
    x, _ = _numbers(table, problems, "x_m", required=True)
    y, _ = _numbers(table, problems, "y_m", required=True)
    azimuth, _ = _numbers(table, problems, "azimuth_deg", required=False)
    height, _ = _numbers(table, problems, "height_m", required=False)
    problems.raise_first()
    return pd.DataFrame({
        "station": _cells.str_series(station),
        "x_m": x,
        "y_m": y,
        "site": _cells.str_series(_texts(table, "site")),
        "azimuth_deg": azimuth,
        "height_m": height,
    })


def _repeats(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(repeated, first)``: rows whose non-empty id appeared on an earlier row, and the index of
    that id's first row (per row)."""
    if len(ids) == 0:
        return np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64)
    codes, _ = pd.factorize(ids)
    first_of_code = np.full(codes.max() + 1, len(ids), dtype=np.int64)
    np.minimum.at(first_of_code, codes, np.arange(len(ids)))
    first = first_of_code[codes]
    return (first != np.arange(len(ids))) & (ids != ""), first


def _checked(table: _Table, parse):
    """``parse(table)``; for a table with typed number columns, a problem is reported from the
    file read again as text, so every message shows the cells as they are written."""
    try:
        return parse(table)
    except InputError:
        if table.reopen is None:
            raise
        return parse(table.reopen())


def _gather(path: str | os.PathLike, files: list[str], parse,
            numeric: frozenset[str] = frozenset()) -> pd.DataFrame:
    """Validate every file of a directory/glob table with ``parse`` and stack them in order.

    Every file must have the same columns as the first (names after trimming and lower-casing).
    """
    frames, first = [], None
    for f in files:
        table = _open_table(f, numeric=numeric)
        if first is None:
            first = table
        elif set(table.names) != set(first.names):
            missing = [c for c in first.names if c not in table.names]
            extra = [c for c in table.names if c not in first.names]
            diff = "; ".join(part for part in (
                f"missing {', '.join(missing)}" if missing else "",
                f"extra {', '.join(extra)}" if extra else "") if part)
            raise InputError(f"the columns differ from those of {first.path} ({diff}); expected "
                             f"every file of {path} to have the same columns", path=f,
                             row=table.header_row)
        frame = _checked(table, parse)
        frame["file"] = f
        frames.append(frame)
    out = pd.concat(frames, ignore_index=True)
    out["file"] = _file_column(out["file"].to_numpy(dtype=object))
    return out


def read_measurements(path: str | os.PathLike) -> pd.DataFrame:
    """Read and validate a measurements table (CSV or Parquet by extension; or a directory/glob).

    Returns the normalised table with :data:`MEASUREMENT_COLUMNS`: ``time_s`` [s], ``kind``,
    ``station``, ``ref_station`` ("" unless tdoa), ``value`` (timing kinds in metres: toa = r,
    tof = 2r, tdoa = r_j - r_i, converted from ``unit`` s/ns with c = 299 792 458 m/s; aoa [rad];
    rss [dBm]), ``ue`` ("0" by default), ``snr_db``, ``true_x_m``, ``true_y_m`` [m] (NaN when
    absent), ``los`` (pandas "boolean", NA when absent) and ``row`` (the 1-based spreadsheet row
    in the file; header = row 1).  Unknown columns are dropped.  A directory or glob pattern
    (:func:`table_files`) is one table: its files are stacked in path order and a last column
    ``file`` (categorical) names each row's file.

    Raises:
        InputError: one line naming the file, row, column and what was expected, for the first
            offending row (see docs/field-logs.md for every rule); for several files, the first
            file with a problem, or a file whose columns differ from the first file's.
    """
    files = table_files(path)
    if files is None:
        return _checked(_open_table(path, numeric=_MEAS_NUMBERS), _measurements)
    return _gather(path, files, _measurements, _MEAS_NUMBERS)


def read_stations(path: str | os.PathLike) -> pd.DataFrame:
    """Read and validate a stations table (CSV or Parquet by extension; or a directory/glob).

    Returns :data:`STATION_COLUMNS`: ``station`` (text id), ``x_m``, ``y_m`` [m, local east/north
    frame], ``site`` ("" when absent), ``azimuth_deg``, ``height_m`` (NaN when absent).  The files
    of a directory or glob are stacked (station ids unique over all of them).

    Raises:
        InputError: bad file, missing column, empty or duplicate id, non-finite coordinate.
    """
    files = table_files(path)
    if files is None:
        return _checked(_open_table(path, numeric=_ST_NUMBERS), _stations)
    rows: list[np.ndarray] = []

    def parse(table: _Table) -> pd.DataFrame:
        frame = _stations(table)
        rows.append(table.rows)
        return frame

    stations = _gather(path, files, parse, _ST_NUMBERS)
    ids = stations["station"].to_numpy(dtype=object)
    duplicate, first = _repeats(ids)
    if duplicate.any():
        i = int(np.argmax(duplicate))
        row = np.concatenate(rows)
        where = stations["file"]
        raise InputError(f"station id {_q(ids[i])} appears again (first on row {row[first[i]]} "
                         f"of {where.iloc[first[i]]}); expected unique ids",
                         path=where.iloc[i], row=int(row[i]), column="station")
    return stations.drop(columns=["file"])


def _source(m: pd.DataFrame, i: int, path: str) -> str:
    """The file of row ``i`` of a normalised table (its ``file`` column, else ``path``)."""
    return str(m["file"].iloc[i]) if "file" in m.columns else path


def _check_station_ids(measurements: pd.DataFrame, stations: pd.DataFrame, measurements_path: str,
                       stations_path: str) -> None:
    known = stations["station"].to_numpy(dtype=object)
    station = measurements["station"]
    ref = measurements["ref_station"]
    bad_station = ~station.isin(known).to_numpy()
    bad_ref = ((ref != "") & ~ref.isin(known)).to_numpy()
    if not (bad_station.any() or bad_ref.any()):
        return
    n = len(station)
    i_s = int(np.argmax(bad_station)) if bad_station.any() else n
    i_r = int(np.argmax(bad_ref)) if bad_ref.any() else n
    i, column = (i_s, "station") if i_s <= i_r else (i_r, "ref_station")
    sid = (station if column == "station" else ref).iloc[i]
    listed = ", ".join(_q(k) for k in known[:10]) + (", ..." if len(known) > 10 else "")
    hint = next((f"; did you mean {_q(k)}? (ids are case-sensitive)" for k in known
                 if k.lower() == sid.lower()), "")
    raise InputError(f"station {_q(sid)} is not in the stations table {stations_path} (it has "
                     f"{listed}){hint}", path=_source(measurements, i, measurements_path),
                     row=int(measurements["row"].iloc[i]), column=column)


def read_log(measurements_path: str | os.PathLike, stations_path: str | os.PathLike) -> FieldLog:
    """Read both tables of a field log and check that every station id is in the stations table.

    Args:
        measurements_path: measurements table (.csv or .parquet, or a directory/glob of them).
        stations_path: stations table (.csv or .parquet, or a directory/glob of them).

    Returns:
        :class:`FieldLog` with the normalised tables (see :func:`read_measurements`).

    Raises:
        InputError: the first problem found, measurements file first.
    """
    measurements = read_measurements(measurements_path)
    stations = read_stations(stations_path)
    _check_station_ids(measurements, stations, str(measurements_path), str(stations_path))
    return FieldLog(measurements, stations, str(measurements_path), str(stations_path))


def log_from_frames(measurements: pd.DataFrame, stations: pd.DataFrame, *,
                    measurements_name: str = "<measurements>",
                    stations_name: str = "<stations>") -> FieldLog:
    """Validate in-memory tables exactly as :func:`read_log` validates files.

    The frames use the file columns (a ``unit`` column is honoured).  Rows are numbered as in a
    file (data row k -> row k + 2) unless ``measurements`` has an integer ``row`` column (as the
    normalised table does), which is kept so that a filtered log still points at its source rows
    (and with a ``file`` column, at its source files).
    """
    rows, files = None, None
    if "row" in measurements.columns and pd.api.types.is_integer_dtype(measurements["row"]):
        if not measurements["row"].isna().any():
            rows = measurements["row"].to_numpy(dtype=np.int64)
            if "file" in measurements.columns and not measurements["file"].isna().any():
                files = measurements["file"].astype(str).to_numpy(dtype=object)
    m = _measurements(_frame_table(measurements.drop(columns=["row", "file"], errors="ignore"),
                                   measurements_name, rows, files))
    s = _stations(_frame_table(stations, stations_name))
    _check_station_ids(m, s, measurements_name, stations_name)
    return FieldLog(m, s, measurements_name, stations_name)


# ----------------------------------------------------------------------------------------------
# Errors against the ground truth (docs/field-logs.md, "Errors table"; thesis Sec. 6.2.2 and 5.2)
# ----------------------------------------------------------------------------------------------


def _text_array(column: pd.Series) -> pa.Array | pa.ChunkedArray:
    """A text column of a normalised table as pyarrow text (no copy for a pyarrow-backed str)."""
    return pa.array(column, type=None if isinstance(column.dtype, pd.StringDtype) else pa.string())


def _to_numpy_codes(codes) -> np.ndarray:
    """``pc.index_in`` indices as int64 (a null, not found, becomes -1)."""
    return codes.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64, copy=False)


def _nearest_station(px: np.ndarray, py: np.ndarray, sx: np.ndarray, sy: np.ndarray) -> np.ndarray:
    """Index of the station nearest to each point (``np.hypot`` distances; ties: lowest index).

    For small problems every distance is compared (in blocks of rows).  Otherwise a k-d tree
    proposes the two nearest stations; where the second is (nearly) as close as the first, all
    stations are compared exactly, so ties always go to the lower index.
    """
    num = len(sx)

    def brute(i: np.ndarray) -> np.ndarray:
        out = np.empty(i.size, dtype=np.int64)
        block = max(1, 4_000_000 // num)
        for start in range(0, i.size, block):
            j = i[start:start + block]
            out[start:start + block] = np.argmin(
                np.hypot(px[j, None] - sx[None, :], py[j, None] - sy[None, :]), axis=1)
        return out

    if len(px) * num <= 20_000_000 or num <= 2:
        return brute(np.arange(len(px)))
    from scipy.spatial import cKDTree

    _, cand = cKDTree(np.column_stack([sx, sy])).query(np.column_stack([px, py]), k=2)
    d = np.hypot(px[:, None] - sx[cand], py[:, None] - sy[cand])
    out = cand[np.arange(len(px)), np.argmin(d, axis=1)]
    unsure = np.flatnonzero(d.max(axis=1) <= d.min(axis=1) * (1 + 1e-9))
    out[unsure] = brute(unsure)
    return out


def _epochs(m: pd.DataFrame) -> np.ndarray:
    """Epoch number of each row: ``(ue, time_s)`` groups numbered by first appearance.

    ``m.groupby(["ue", "time_s"], sort=False).ngroup()``.  A log lists an epoch's rows together,
    so the keys are hashed once per run of equal ``(ue, time_s)`` (the first row of each run),
    not once per row; the numbering is the same (the runs' first-appearance order is the rows').
    """
    n = len(m)
    t = m["time_s"].to_numpy(dtype=np.float64)
    if n == 0 or np.isnan(t).any() or m["ue"].isna().any():  # a missing key: groupby's rules
        return m.groupby(["ue", "time_s"], sort=False).ngroup().to_numpy()
    ue = _text_array(m["ue"])
    change = t[1:] != t[:-1]  # as factorize compares them (0.0 == -0.0)
    change |= _cells.to_numpy(pc.not_equal(ue.slice(1), ue.slice(0, n - 1)))
    starts = np.concatenate([[0], np.flatnonzero(change) + 1])
    ue_code, _ = pd.factorize(ue.take(pa.array(starts)).to_numpy(zero_copy_only=False))
    t_code, times = pd.factorize(t[starts])
    run_epoch = pd.factorize(ue_code.astype(np.int64) * max(len(times), 1) + t_code)[0]
    return np.repeat(run_epoch, np.diff(np.append(starts, n)))


def _serving_stations(m: pd.DataFrame, stations: pd.DataFrame, codes: dict[str, np.ndarray],
                      path: str, kind: np.ndarray | None = None) -> np.ndarray:
    """Index (into ``stations``) of the serving station of each row's epoch ``(ue, time_s)``.

    ``codes`` holds the station indices of the ``station`` and ``ref_station`` columns.

    The station of the epoch's tof; without a tof the reference station of its tdoa rows;
    without either the station nearest to the epoch's truth (first row of the epoch; ties go to
    the first station in the stations table; [A-26]).  Two different tof stations (or,
    without tof, two different tdoa references) in one epoch are an :class:`InputError`.
    """
    epoch = _epochs(m)
    if kind is None:
        kind = _to_numpy_codes(pc.index_in(_text_array(m["kind"]), value_set=pa.array(KINDS)))
    num_epochs = int(epoch.max()) + 1 if len(epoch) else 0
    rows = m["row"].to_numpy(dtype=np.int64)
    serving = np.full(num_epochs, -1, dtype=np.int64)
    for source, column, what in (("tof", "station", "tof station"),
                                 ("tdoa", "ref_station", "tdoa reference station")):
        sel = np.flatnonzero(kind == KINDS.index(source))
        sel = sel[serving[epoch[sel]] < 0]  # tdoa references count only in epochs without tof
        if sel.size == 0:
            continue
        e = epoch[sel]
        ids = codes[column][sel]
        epochs, first = np.unique(e, return_index=True)
        first_id = np.full(num_epochs, -1, dtype=np.int64)
        first_id[epochs] = ids[first]
        conflict = ids != first_id[e]
        if conflict.any():
            j = int(np.argmax(conflict))
            i, ej = int(sel[j]), e[j]
            k = int(sel[first[np.searchsorted(epochs, ej)]])
            other = f"row {rows[k]}"
            if _source(m, k, path) != _source(m, i, path):
                other += f" of {_source(m, k, path)}"
            raise InputError(
                f"{what} {_q(m[column].iloc[i])} differs from {_q(m[column].iloc[k])} on {other} "
                f"of the same epoch (ue {_q(m['ue'].iloc[i])}, time_s "
                f"{m['time_s'].iloc[i]:g}); expected one serving station per epoch",
                path=_source(m, i, path), row=int(rows[i]), column=column)
        serving[epochs] = first_id[epochs]
    missing = np.flatnonzero(serving < 0)
    if missing.size:
        _, first_row = np.unique(epoch, return_index=True)  # first row of each epoch
        at = first_row[missing]
        serving[missing] = _nearest_station(
            m["true_x_m"].to_numpy()[at], m["true_y_m"].to_numpy()[at],
            stations["x_m"].to_numpy(dtype=np.float64), stations["y_m"].to_numpy(dtype=np.float64))
    return serving[epoch]


def errors_from_log(log: FieldLog) -> pd.DataFrame:
    """Per-measurement errors against the ground truth: measured minus geometric value.

    As the thesis prepares its Chapter 6 data (Sec. 6.2.2: measured TOA range minus the
    GPS-based true distance; Sec. 5.2), with r_i = ||theta - l_i|| the horizontal (2-D) distance
    from the truth theta = (true_x_m, true_y_m) to station i (``height_m`` is not used):

    - toa: ``true_value = r_i``; tof: ``2 r_i`` (round-trip metres);
    - tdoa (station j, ref_station i): ``r_j - r_i``;
    - aoa: ``atan2(dy, dx)`` from the station, ``error_m`` in **radians**, wrapped to [-pi, pi);
    - rss rows are left out: their geometric value needs a path-loss model the log lacks.

    ``role`` is ``serving`` for the station of the epoch's serving station (see
    :func:`_serving_stations`; epoch = same ``ue`` and ``time_s``) and ``neighbour`` otherwise;
    for tdoa rows it describes ``station`` (the neighbour j).

    Args:
        log: a validated :class:`FieldLog` (``read_log`` or ``log_from_frames``).

    Returns:
        DataFrame with the measurement columns (``row`` renamed ``source_row``, and for a log of
        several files ``file`` renamed ``source_file``) followed by ``role``, ``true_value`` and
        ``error_m = value - true_value``; one row per toa, tof, tdoa and aoa measurement, in file
        order.

    Raises:
        InputError: a row without ground truth (named), no rows other than rss, or an epoch with
            two serving stations.
    """
    path = log.measurements_path
    m = log.measurements
    kinds = pa.array(list(KINDS))
    kind = _to_numpy_codes(pc.index_in(_text_array(m["kind"]), value_set=kinds))
    rss = kind == KINDS.index("rss")
    if rss.any():
        keep = np.flatnonzero(~rss)
        m = m.take(keep).reset_index(drop=True)
        kind = kind[keep]
    if len(m) == 0:
        raise InputError("no toa, tof, tdoa or aoa rows; errors are not defined for rss alone",
                         path=path)
    tx = m["true_x_m"].to_numpy(dtype=np.float64)
    ty = m["true_y_m"].to_numpy(dtype=np.float64)
    no_truth = np.isnan(tx) | np.isnan(ty)
    if no_truth.all():
        raise InputError("the log has no ground truth; errors need true_x_m and true_y_m on "
                         "every row", path=path, column="true_x_m")
    if no_truth.any():
        i = int(np.argmax(no_truth))
        raise InputError("this row has no ground truth; errors need true_x_m and true_y_m on "
                         "every row (drop rows without truth first)", path=_source(m, i, path),
                         row=int(m["row"].iloc[i]), column="true_x_m")
    st = log.stations
    known = pa.array(st["station"].to_numpy(dtype=object), type=pa.string())
    codes = {}
    for column in ("station", "ref_station"):
        text = _text_array(m[column])
        code = pc.index_in(text, value_set=known)
        unknown = _cells.to_numpy(pc.and_(pc.is_null(code), pc.not_equal(text, "")))
        if unknown.any():
            at = int(np.argmax(unknown))
            raise InputError(f"station {_q(m[column].iloc[at])} is not in the stations table "
                             f"{log.stations_path}", path=_source(m, at, path),
                             row=int(m["row"].iloc[at]), column=column)
        codes[column] = _to_numpy_codes(code)

    sx, sy = st["x_m"].to_numpy(dtype=np.float64), st["y_m"].to_numpy(dtype=np.float64)
    sid = codes["station"]
    tdoa = kind == KINDS.index("tdoa")
    aoa = kind == KINDS.index("aoa")
    ref_code = np.where(tdoa, codes["ref_station"], -1)
    # each kind's geometric value, computed on its own rows only
    dx, dy = tx - sx[sid], ty - sy[sid]
    true_value = np.hypot(dx, dy)  # toa: r_i
    tof = np.flatnonzero(kind == KINDS.index("tof"))
    true_value[tof] *= 2.0
    at = np.flatnonzero(tdoa)
    ref = ref_code[at]
    true_value[at] -= np.hypot(tx[at] - sx[ref], ty[at] - sy[ref])  # r_j - r_i
    at = np.flatnonzero(aoa)
    true_value[at] = np.arctan2(dy[at], dx[at])
    value = m["value"].to_numpy(dtype=np.float64)
    error = value - true_value
    error[at] = (error[at] + np.pi) % (2.0 * np.pi) - np.pi

    serving = _serving_stations(m, log.stations, {"station": sid, "ref_station": ref_code}, path,
                                kind=kind)
    role = pc.if_else(pa.array(sid == serving), "serving", "neighbour")
    out = m.rename(columns={"row": "source_row", "file": "source_file"})
    out["role"] = _cells.str_series(role)
    out["true_value"] = true_value
    out["error_m"] = error
    return out


def summarize_errors(errors: pd.DataFrame) -> pd.DataFrame:
    """Per ``role`` and ``kind``: ``count``, ``mean``, ``std``, ``median``, ``min``, ``max`` of
    ``error_m`` (metres; radians for aoa), for a table from :func:`errors_from_log`."""
    grouped = errors.groupby(["role", "kind"], sort=True)["error_m"]
    return grouped.agg(["count", "mean", "std", "median", "min", "max"]).reset_index()


_WHERE = re.compile(
    r"^\s*(?:abs\(\s*(?P<abs>[^()]+?)\s*\)|(?P<col>[^<>=!()]+?))\s*"
    r"(?P<op><=|>=|!=|<|>|=)\s*(?P<value>.*?)\s*$")
_NUMERIC_OPS = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal}
WHERE_HELP = ("keep only matching rows; repeat to combine (all must hold): COL=V1[,V2] (text "
              "is one of), COL!=V1[,V2] (is none of), COL<X, COL<=X, COL>X, COL>=X and "
              "abs(COL)<X ... (numbers; an empty cell fails), e.g. --where kind=toa --where "
              "'abs(error_m)<1000'")
"""The help text of ``--where`` (one filter syntax for every verb that reads tables)."""


class WhereCondition(NamedTuple):
    """One parsed ``--where`` condition (see :func:`parse_where`)."""

    text: str
    column: str
    op: str
    absolute: bool
    values: frozenset | float


def parse_where(text: str) -> WhereCondition:
    """Parse one ``--where`` condition: ``COL=V1[,V2]``, ``COL!=V``, ``[abs(]COL[)] OP NUMBER``.

    Raises:
        InputError: a condition that matches none of the forms.
    """
    m = _WHERE.match(text or "")
    if m is None or not (m["abs"] or m["col"]) or not m["value"]:
        raise InputError(f"--where: expected COL=V1[,V2], COL!=V, COL<X, COL>=X or abs(COL)<X "
                         f"..., found {text!r}")
    column, op = (m["abs"] or m["col"]).strip(), m["op"]
    if op in ("=", "!="):
        if m["abs"]:
            raise InputError(f"--where: abs() needs a comparison < <= > >=, found {text!r}")
        values = frozenset(v.strip() for v in m["value"].split(",") if v.strip())
        if not values:
            raise InputError(f"--where: expected COL=VALUE[,VALUE], found {text!r}")
        return WhereCondition(text, column, op, False, values)
    try:
        bound = float(m["value"])
    except ValueError:
        raise InputError(f"--where: expected a number after {op!r}, found {text!r}") from None
    if not math.isfinite(bound):
        raise InputError(f"--where: expected a finite number after {op!r}, found {text!r}")
    return WhereCondition(text, column, op, bool(m["abs"]), bound)


def where_mask(frame: pd.DataFrame, where, *, path=None, rows=None) -> np.ndarray:
    """Rows of ``frame`` that satisfy every ``--where`` condition (``str``, list or None).

    The rules of the table reader (:func:`_table_keep`) on an in-memory table: text conditions
    compare the trimmed cell read as an id, numeric ones parse the cell (an empty cell fails the
    condition, text that is not a number is an :class:`InputError` naming the row).  ``rows``
    are the spreadsheet row numbers of ``frame`` for messages (default 2, 3, ...).

    Raises:
        InputError: a malformed condition, a missing column, or a non-number in a numeric one.
    """
    conditions = _conditions(where)
    if not conditions:
        return np.ones(len(frame), dtype=bool)
    table = _frame_table(frame, "" if path is None else str(path),
                         None if rows is None else np.asarray(rows), fold_case=False)
    return _table_keep(table, conditions)


class GroupedValues(NamedTuple):
    """Numeric columns of a table split by a group column, as one array sorted by group.

    Fields:
        names: ``(num_groups,)`` group names, sorted (``["all"]`` without a group column).
        values: ``(num_rows, dim)`` float64, the rows of group g at ``offsets[g]:offsets[g + 1]``
            (file order within a group); rows with an empty value (or weight 0) are left out.
        offsets: ``(num_groups + 1,)`` int64 start of each group in ``values``.
        skipped: rows left out because a value was empty (or ``nan``/``na``/``none``).
        columns: the value columns.
        group_by: the group column (None without one).
        weights: ``(num_rows,)`` frequency weights aligned with ``values`` (None without a
            weight column).
        kept: rows kept by ``where`` (all rows without it), empty values included.
        total: rows in the table (every file).
    """

    names: list[str]
    values: np.ndarray
    offsets: np.ndarray
    skipped: int
    columns: list[str]
    group_by: str | None
    weights: np.ndarray | None = None
    kept: int = 0
    total: int = 0

    @property
    def sizes(self) -> np.ndarray:
        """``(num_groups,)`` rows per group."""
        return np.diff(self.offsets)

    def group(self, g: int) -> np.ndarray:
        """``(n_g, dim)`` values of group ``g`` (a view)."""
        return self.values[self.offsets[g]:self.offsets[g + 1]]

    def group_weights(self, g: int) -> np.ndarray | None:
        """``(n_g,)`` weights of group ``g`` (None without a weight column)."""
        return None if self.weights is None else self.weights[self.offsets[g]:self.offsets[g + 1]]

    def as_dict(self) -> dict[str, np.ndarray]:
        """``{name: (n_g, dim) array}`` in name order."""
        return {name: self.group(g) for g, name in enumerate(self.names)}


def _conditions(where) -> list[WhereCondition]:
    """The parsed ``--where`` conditions of ``where`` (one string, a list, or None)."""
    if not where:
        return []
    return [parse_where(text) for text in ([where] if isinstance(where, str) else list(where))]


def _table_keep(table: _Table, conditions: list[WhereCondition]) -> np.ndarray | None:
    """Rows of one table that satisfy every condition (None without conditions).

    The same rules as :func:`where_mask` on the table's stored cells: text conditions compare
    the trimmed cell read as an id, numeric ones parse the cell (an empty cell fails).
    """
    if not conditions:
        return None
    keep = np.ones(len(table.rows), dtype=bool)
    for cond in conditions:
        if cond.column not in table.cells:
            raise InputError(f"--where: no such column; the table has: {', '.join(table.names)}",
                             path=table.path or None, column=cond.column)
        cells = table.cells[cond.column]
        if cond.op in ("=", "!="):
            hit = _cells.isin(_cells.as_ids(cells), cond.values)
            keep &= hit if cond.op == "=" else ~hit
            continue
        x, empty, bad = _cells.as_numbers(cells)
        if _cells.is_text(cells):
            word = _cells.isin(_cells.lower(cells), _SKIPPED_WORDS)
            empty, bad = empty | word, bad & ~word
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"--where {cond.text}: expected a number, found "
                             f"{str(_cells.item(cells, i))[:40]!r}", path=table.where(i) or None,
                             row=int(table.rows[i]), column=cond.column)
        value = np.abs(x) if cond.absolute else x
        with np.errstate(invalid="ignore"):
            keep &= ~empty & _NUMERIC_OPS[cond.op](value, cond.values)
    return keep


_SKIPPED_WORDS = ("nan", "na", "none")


def _value_cells(table: _Table, col: str, keep) -> tuple[np.ndarray, np.ndarray]:
    """``(values, empty)`` of a numeric column; text or an infinite value is an InputError."""
    cells = table.cells[col]
    x, empty, bad = _cells.as_numbers(cells)
    if _cells.is_text(cells):  # an exported spreadsheet's nan / NA / None: an empty value
        word = _cells.isin(_cells.lower(cells), _SKIPPED_WORDS)
        empty, bad = empty | word, bad & ~word
    if keep is not None:
        bad &= keep
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"expected a finite number, found {str(_cells.item(cells, i))[:40]!r}",
                         path=table.where(i), row=int(table.rows[i]), column=col)
    return x, empty


def _table_values(table: _Table, columns: list[str], group_by: str | None,
                  conditions: list[WhereCondition], weight_column: str | None = None):
    """``(keys, values, missing, weights)`` of the rows of one table kept by ``where``; ``keys``
    a text array (None without a group column), ``weights`` None without a weight column."""
    extra = [c for c in (group_by, weight_column) if c]
    for col in [*columns, *extra]:
        if col not in table.cells:
            raise InputError(f"no such column; the table has: {', '.join(table.names)}",
                             path=table.path, column=col)
    keep = _table_keep(table, conditions)
    values = np.empty((len(table.rows), len(columns)))
    missing = np.zeros(len(table.rows), dtype=bool)
    for j, col in enumerate(columns):
        values[:, j], empty = _value_cells(table, col, keep)
        missing |= empty
    weights = None
    if weight_column:
        weights, empty = _value_cells(table, weight_column, keep)
        bad = (empty | (weights < 0)) & (keep if keep is not None else True)
        if bad.any():
            i = int(np.argmax(bad))
            found = "an empty cell" if empty[i] else f"{weights[i]:g}"
            raise InputError(f"expected a non-negative weight, found {found}",
                             path=table.where(i), row=int(table.rows[i]), column=weight_column)
    keys = _cells.as_ids(table.cells[group_by]) if group_by else None
    if keys is not None:
        blank = _cells.equal(keys, "") & ~missing & (keep if keep is not None else True)
        if blank.any():
            i = int(np.argmax(blank))
            raise InputError("expected a group name, found an empty cell", path=table.where(i),
                             row=int(table.rows[i]), column=group_by)
    if keep is not None:
        values, missing = values[keep], missing[keep]
        weights = weights[keep] if weights is not None else None
        keys = keys.filter(pa.array(keep)) if keys is not None else None
    return keys, values, missing, weights


class ValuesPart(NamedTuple):
    """The values of one file of a table (a partition), before grouping.

    Fields:
        path: the file.
        names: the file's column names (to check that the files of a table agree).
        keys: ``(n,)`` object array of group names (None without a group column).
        values: ``(n, dim)`` float64, rows with an empty value left out, file order.
        skipped: rows left out because a value was empty.
        matched: rows kept by ``where`` (all rows without it), empty values included.
        header_row: the header's row (for messages).
        weights: ``(n,)`` weights of the rows (None without a weight column; zeros kept).
        total: rows in the file.
    """

    path: str
    names: tuple[str, ...]
    keys: np.ndarray | None
    values: np.ndarray
    skipped: int
    matched: int
    header_row: int
    weights: np.ndarray | None = None
    total: int = 0


def _value_columns(columns_text: str) -> list[str]:
    columns = [c.strip() for c in columns_text.split(",") if c.strip()]
    if not columns:
        raise InputError("--columns: expected one or more column names, e.g. error_m")
    return columns


def _part(path: str, table: _Table, columns_text, group_by, where, weight_column) -> ValuesPart:
    columns = _value_columns(columns_text)
    keys, values, missing, weights = _table_values(table, columns, group_by, _conditions(where),
                                                   weight_column)
    if keys is not None:
        keys = keys.filter(pa.array(~missing)).to_numpy(zero_copy_only=False)
    return ValuesPart(path, table.names, keys, values[~missing], int(missing.sum()),
                      len(values), table.header_row,
                      None if weights is None else weights[~missing], len(table.rows))


def read_values_part(path: str | os.PathLike, columns_text: str, group_by: str | None = None,
                     where: str | None = None, weight_column: str | None = None, *,
                     like: ValuesPart | None = None, table_path=None) -> ValuesPart:
    """Read the numeric ``columns`` (and group names) of one file; see :func:`read_grouped_values`.

    What the Dask engine runs on a worker per partition; a file without matching rows is not an
    error here (the whole table is checked by :func:`combine_value_parts`).  ``like`` (the first
    file's part, values not needed) makes a file whose columns differ an error before its cells
    are read; ``table_path`` is the directory/glob named in that message.
    """
    _value_columns(columns_text)
    _conditions(where)
    table = _open_table(path, fold_case=False)
    if like is not None:
        _same_columns(table_path or path, like, ValuesPart(str(path), table.names, None,
                                                           np.zeros((0, 0)), 0, 0,
                                                           table.header_row))
    return _part(str(path), table, columns_text, group_by, where, weight_column)


def frame_values_part(frame: pd.DataFrame, columns_text: str, group_by: str | None = None,
                      where: str | None = None, weight_column: str | None = None,
                      name: str = "<table>") -> ValuesPart:
    """:func:`read_values_part` of an in-memory table (data row k is row k + 2 in messages)."""
    table = _frame_table(frame, name, fold_case=False)
    return _part(name, table, columns_text, group_by, where, weight_column)


def combine_value_parts(path, parts: list[ValuesPart], columns_text: str,
                        group_by: str | None = None, where: str | None = None,
                        weight_column: str | None = None) -> GroupedValues:
    """Group the values of a table's files (in file order) into :class:`GroupedValues`.

    Raises:
        InputError: a file whose columns differ from the first file's, no row matching
            ``where``, no value at all, or a group (or table) whose weights are all zero.
    """
    columns = _value_columns(columns_text)
    conditions = _conditions(where)
    for part in parts[1:]:
        _same_columns(path, parts[0], part)
    if conditions and not any(p.matched for p in parts):
        raise InputError(f"--where: no row satisfies {_where_text(where)}", path=path)
    values = np.concatenate([p.values for p in parts])
    skipped = sum(p.skipped for p in parts)
    weights = np.concatenate([p.weights for p in parts]) if weight_column else None
    if group_by:
        names, group = group_codes(np.concatenate([p.keys for p in parts]))
    else:
        names, group = ["all"], np.zeros(len(values), dtype=np.int64)
    if weights is not None:
        positive = np.bincount(group, weights=(weights > 0), minlength=len(names)) > 0
        if len(values) and not positive.all():
            g = int(np.argmin(positive))
            what = f" of group {group_by}={names[g]}" if group_by else ""
            raise InputError(f"the weights{what} are all zero", path=path, column=weight_column)
        use = weights > 0
        values, weights, group = values[use], weights[use], group[use]
    if len(values) == 0:
        raise InputError("no rows with values to fit", path=path, column=columns[0])
    order = np.argsort(group, kind="stable")
    offsets = np.concatenate([[0], np.cumsum(np.bincount(group, minlength=len(names)))])
    return GroupedValues(names, values[order], offsets.astype(np.int64), skipped, columns,
                         group_by, None if weights is None else weights[order],
                         sum(p.matched for p in parts), sum(p.total for p in parts))


def group_codes(keys: np.ndarray) -> tuple[list[str], np.ndarray]:
    """``(names, code)``: the distinct group names sorted as ``sorted()`` sorts them, and the
    index of each row's name."""
    codes, distinct = pd.factorize(keys)
    by_name = np.argsort(np.asarray(distinct, dtype=object), kind="stable")
    rank = np.empty(len(distinct), dtype=np.int64)
    rank[by_name] = np.arange(len(distinct))
    return [str(distinct[i]) for i in by_name], rank[codes]


def read_grouped_values(path: str | os.PathLike, columns_text: str, group_by: str | None = None,
                        where: str | None = None,
                        weight_column: str | None = None) -> GroupedValues:
    """Read the numeric ``columns`` of a table (a file, a directory or a glob), split by a column.

    Any table works, not only field logs; column names are matched exactly (after trimming).
    ``where`` (one condition or a list, all must hold; :func:`parse_where`, e.g. ``kind=toa`` or
    ``abs(error_m)<1000``) keeps the matching rows.  Rows with an
    empty value (or the text ``nan``, ``na``, ``none``) are skipped and counted; text that is not
    a number, or an infinite value, is an :class:`InputError` naming the file, the row and the
    column, as is an empty group name.  Group names read like ids (``1.0`` is ``1``).  The files
    of a directory/glob are read in path order and must have the same columns.
    ``weight_column`` names a column of non-negative frequency weights (a row of weight 2 counts
    twice): an empty, non-numeric, negative or infinite weight is an InputError, rows of weight 0
    are left out, and a group (or table) whose weights are all zero is an InputError.

    Returns:
        :class:`GroupedValues` (one group ``"all"`` without ``group_by``).
    """
    _value_columns(columns_text)
    _conditions(where)
    files = table_files(path) or [str(path)]
    parts: list[ValuesPart] = []
    for f in files:  # the first problem in file order is reported
        parts.append(read_values_part(f, columns_text, group_by, where, weight_column,
                                      like=parts[0] if parts else None, table_path=path))
    return combine_value_parts(path, parts, columns_text, group_by, where, weight_column)


def _same_columns(path, first: ValuesPart, part: ValuesPart) -> None:
    if set(part.names) != set(first.names):
        missing = [c for c in first.names if c not in part.names]
        extra = [c for c in part.names if c not in first.names]
        diff = "; ".join(x for x in (f"missing {', '.join(missing)}" if missing else "",
                                     f"extra {', '.join(extra)}" if extra else "") if x)
        raise InputError(f"the columns differ from those of {first.path} ({diff}); expected "
                         f"every file of {path} to have the same columns", path=part.path,
                         row=part.header_row)


class ValueTable(NamedTuple):
    """What :func:`read_value_table` returns.

    Attributes:
        groups: ``{group_name: (N, D) float array}`` (one group ``"all"`` without group_by).
        skipped: rows skipped because a value cell is empty.
        columns: the value columns, in order.
        weights: ``{group_name: (N,) float array}`` of the weight column (rows of weight 0
            dropped), or None without one.
        kept: rows kept by ``where`` (all rows without it).
        total: rows in the table.
    """

    groups: dict
    skipped: int
    columns: list
    weights: dict | None = None
    kept: int = 0
    total: int = 0


def _where_text(where) -> str:
    return " and ".join([where] if isinstance(where, str) else list(where))


def read_value_table(path: str | os.PathLike, columns_text: str, group_by: str | None = None,
                     where=None, weight_column: str | None = None) -> ValueTable:
    """Read the numeric ``columns`` of a CSV/Parquet table, optionally split by ``group_by``.

    The table reader of the mixture verbs (``fit``, ``select``, ``compare``); see
    :func:`read_grouped_values` for the rules (directories and globs included).
    """
    grouped = read_grouped_values(path, columns_text, group_by, where, weight_column)
    weights = None
    if grouped.weights is not None:
        weights = {name: grouped.group_weights(g) for g, name in enumerate(grouped.names)}
    return ValueTable(grouped.as_dict(), grouped.skipped, grouped.columns, weights, grouped.kept,
                      grouped.total)
