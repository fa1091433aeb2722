"""The field-log reader as it was before vectorisation: cell by cell in Python (test oracle).

A frozen copy of ``toapos.io``'s reader, validation and ``errors_from_log`` from before issue 9
(pyarrow parsing and vectorised checks).  The tests read the same files with both and require the
same tables and the same one-line messages (file, row, column, text).  Never imported by the
package.  One fix is carried over: a Parquet column holding only nulls crashed ("assignment
destination is read-only").
"""

from __future__ import annotations

import codecs
import contextlib
import csv
import math
import os
import re
from dataclasses import dataclass
from io import BytesIO, StringIO
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from toapos.constants import SPEED_OF_LIGHT
from toapos.io import InputError, atomic_path, write_json, write_table, write_text

__all__ = [
    "KINDS",
    "MEASUREMENT_COLUMNS",
    "STATION_COLUMNS",
    "TIMING_KINDS",
    "FieldLog",
    "InputError",
    "atomic_path",
    "errors_from_log",
    "log_from_frames",
    "read_log",
    "read_measurements",
    "read_stations",
    "read_value_table",
    "summarize_errors",
    "write_json",
    "write_table",
    "write_text",
]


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
_INT_DECIMAL = re.compile(r"([+-]?\d+)\.0*")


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

    ``cells[name]`` holds one entry per data row: ``str`` for CSV, typed NumPy arrays (or objects
    with ``None`` for nulls) for Parquet and in-memory frames.  ``rows`` are the 1-based
    spreadsheet rows of the data rows (header = ``header_row``).
    """

    path: str
    header_row: int
    names: tuple[str, ...]
    cells: dict[str, np.ndarray]
    rows: np.ndarray

    def position(self, column: str) -> int:
        return self.names.index(column) if column in self.names else len(self.names)


def _norm_name(name: Any) -> str:
    return str(name).replace("\ufeff", "").strip().lower()


def _open_table(path: str | os.PathLike) -> _Table:
    """Read a CSV or Parquet file into raw cells, or raise a one-line :class:`InputError`."""
    shown = str(path)
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in (".csv", ".parquet"):
        found = _q(p.suffix) if p.suffix else "no extension"
        raise InputError(
            f"expected a file ending in .csv or .parquet, found {found} "
            "(export spreadsheets as 'CSV UTF-8')",
            path=shown,
        )
    if not p.exists():
        raise InputError("no such file", path=shown)
    if p.is_dir():
        raise InputError("is a directory; expected a .csv or .parquet file", path=shown)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read the file ({err.strerror or err})", path=shown) from None
    if not data.removeprefix(codecs.BOM_UTF8).strip():
        raise InputError("the file is empty; expected a header row naming the columns", path=shown,
                         row=1)
    return _parse_csv(shown, data) if ext == ".csv" else _parse_parquet(shown, data)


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


def _parse_csv(shown: str, data: bytes) -> _Table:
    text = _decode(shown, data)
    first = next((line for line in text.splitlines() if line.strip()), "")
    delimiter = max(",;\t", key=first.count) if any(d in first for d in ",;\t") else ","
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
    names = [_norm_name(h) for h in header]
    width = len(names)
    for record, number in zip(records, rows, strict=True):
        if len(record) > width and any(cell.strip() for cell in record[width:]):
            raise InputError(
                f"found {len(record)} cells but the header has {width} columns; expected one "
                f"cell per header column (a value containing an unquoted {_q(delimiter)}, such as "
                "a decimal comma?)",
                path=shown,
                row=number,
            )
    cells = {}
    for j, name in enumerate(names):
        if name == "":
            continue  # columns without a header name are ignored
        if name in cells:
            raise InputError("this column appears twice in the header; expected unique names",
                             path=shown, row=header_row, column=name)
        cells[name] = np.array([r[j] if j < len(r) else "" for r in records], dtype=object)
    return _Table(shown, header_row, tuple(cells), cells, np.asarray(rows, dtype=np.int64))


def _parse_parquet(shown: str, data: bytes) -> _Table:
    import pyarrow.parquet as pq

    try:
        frame = pq.read_table(BytesIO(data)).to_pandas()
    except Exception as err:  # pyarrow raises several types for a corrupt or foreign file
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise InputError(f"cannot read it as Parquet ({reason})", path=shown) from None
    return _frame_table(frame, shown)


def _frame_table(frame: pd.DataFrame, shown: str, rows: np.ndarray | None = None) -> _Table:
    """Raw cells of a DataFrame (Parquet, in memory): data row k is spreadsheet row k + 2."""
    cells = {}
    for column in frame.columns:
        name = _norm_name(column)
        if name == "":
            continue
        if name in cells:
            raise InputError("this column appears twice; expected unique names", path=shown,
                             row=1, column=name)
        cells[name] = _series_cells(frame[column])
    if rows is None:
        rows = np.arange(2, len(frame) + 2, dtype=np.int64)
    return _Table(shown, 1, tuple(cells), cells, rows)


def _series_cells(series: pd.Series) -> np.ndarray:
    dtype = series.dtype
    if pd.api.types.is_bool_dtype(dtype):
        return series.to_numpy(dtype=object, na_value=None)
    if pd.api.types.is_float_dtype(dtype):
        return series.to_numpy(dtype=np.float64, na_value=np.nan)
    if pd.api.types.is_integer_dtype(dtype):
        if series.isna().any():
            return series.to_numpy(dtype=object, na_value=None)
        return series.to_numpy()
    values = series.to_numpy(dtype=object, copy=True)  # (fixed: an all-null column was read-only)
    values[pd.isna(series).to_numpy()] = None
    return values


# --- cells -> typed columns -------------------------------------------------------------------


def _float_text(v: float) -> str:
    if math.isnan(v):
        return ""
    if v.is_integer() and abs(v) < 1e16:
        return str(int(v))
    return repr(v)


def _cell_text(v: Any) -> str:
    if v is None or v is pd.NA:
        return ""
    if isinstance(v, str):
        return v.strip()
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return _float_text(float(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return str(v).strip()


def _as_text(cells: np.ndarray) -> np.ndarray:
    """Cells as trimmed strings, ``""`` for empty/null (object array)."""
    if cells.dtype.kind in "iu":
        return cells.astype(str).astype(object)
    return np.array([_cell_text(v) for v in cells], dtype=object).reshape(len(cells))


def _as_ids(cells: np.ndarray) -> np.ndarray:
    """Cells as ids: trimmed text; an integer-valued decimal like ``1.0`` reads as ``1``."""
    text = _as_text(cells)
    for i, t in enumerate(text):
        m = _INT_DECIMAL.fullmatch(t)
        if m:
            text[i] = m.group(1)
    return text


def _q(text: str, limit: int = 40) -> str:
    """Quote a user's cell for a one-line message: escaped line breaks, long cells shortened."""
    text = str(text)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return "'" + text.replace("\r", "\\r").replace("\n", "\\n").replace("\t", "\\t") + "'"


def _found(cells: np.ndarray, i: int) -> str:
    v = cells[i]
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "an empty cell" if cells.dtype == object else "NaN/null"
    if isinstance(v, str) and not v.strip():
        return "an empty cell"
    return _q(_cell_text(v))


def _as_numbers(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse cells as floats: ``(values, missing, bad)``; bad = unparsable or non-finite."""
    n = len(cells)
    if cells.dtype.kind in "fiu":
        x = cells.astype(np.float64)
        missing = np.isnan(x)
        return x, missing, np.isinf(x)
    if all(type(v) is str for v in cells):  # CSV: try one float() per cell in C first
        text = np.array([v.strip() for v in cells], dtype=object).reshape(n)
        missing = text == ""
        try:
            x = np.where(missing, "nan", text).astype(np.float64)
        except ValueError:
            pass  # some cell is not a number: find it below
        else:
            bad = ~missing & ~np.isfinite(x)
            x[bad] = np.nan
            return x, missing, bad
    x = np.full(n, np.nan)
    missing = np.zeros(n, dtype=bool)
    bad = np.zeros(n, dtype=bool)
    for i, v in enumerate(cells):
        if isinstance(v, (bool, np.bool_)):
            bad[i] = True
            continue
        t = _cell_text(v)
        if not t:
            missing[i] = True
            continue
        try:
            f = float(t)
        except ValueError:
            bad[i] = True
            continue
        if math.isfinite(f):
            x[i] = f
        else:
            bad[i] = True
    return x, missing, bad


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
            raise InputError(message, path=self.table.path, row=int(self.table.rows[i]),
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


def _numbers(table: _Table, problems: _Problems, column: str, *, required: bool):
    """Finite floats of ``column`` (NaN where optional and empty); records violations."""
    n = len(table.rows)
    if column not in table.cells:
        return np.full(n, np.nan), np.ones(n, dtype=bool)
    cells = table.cells[column]
    x, missing, bad = _as_numbers(cells)

    def message(i: int) -> str:
        found = _found(cells, i)
        hint = ""
        t = _cell_text(cells[i])
        if "," in t:
            with contextlib.suppress(ValueError):
                float(t.replace(",", "."))
                hint = " (write decimals with a point, not a comma)"
        empty = " or an empty cell" if not required else ""
        return f"expected a finite number{empty}, found {found}{hint}"

    problems.add(bad | (missing & required), column, message)
    return x, missing


def _texts(table: _Table, column: str, *, ids: bool = False) -> np.ndarray:
    if column not in table.cells:
        return np.full(len(table.rows), "", dtype=object)
    return (_as_ids if ids else _as_text)(table.cells[column])


def _a(kind: str) -> str:
    return f"an {kind}" if kind in ("aoa", "rss") else f"a {kind}"


def _str_column(values: np.ndarray) -> pd.Series:
    return pd.Series(values.astype(str), dtype=str)


def _measurements(table: _Table) -> pd.DataFrame:
    _require(table, _MEAS_REQUIRED, "measurements")
    has_x, has_y = "true_x_m" in table.cells, "true_y_m" in table.cells
    if has_x != has_y:
        given, absent = ("true_x_m", "true_y_m") if has_x else ("true_y_m", "true_x_m")
        raise InputError(f"{given} is given but {absent} is missing; expected both truth columns "
                         "or neither", path=table.path, row=table.header_row, column=absent)
    problems = _Problems(table)
    time_s, _ = _numbers(table, problems, "time_s", required=True)

    raw_kind = table.cells["kind"]
    kind = np.array([t.lower() for t in _as_text(raw_kind)], dtype=object)
    known = np.isin(kind, KINDS)
    problems.add(~known, "kind", lambda i: "expected one of toa, tof, tdoa, aoa, rss, found "
                 + _found(raw_kind, i))

    station = _texts(table, "station", ids=True)
    problems.add(station == "", "station", "expected a station id, found an empty cell")

    ref = _texts(table, "ref_station", ids=True)
    tdoa = kind == "tdoa"
    if "ref_station" in table.cells:
        problems.add(tdoa & (ref == ""), "ref_station",
                     "a tdoa row needs the id of its reference station i, found an empty cell")
    else:
        problems.add(tdoa, "ref_station", "a tdoa row needs the id of its reference station i, "
                     "but the file has no ref_station column")
    problems.add(tdoa & (ref != "") & (ref == station), "ref_station",
                 lambda i: f"the reference station equals the station ({_q(ref[i])}); a tdoa needs "
                 "two different stations")
    problems.add(known & ~tdoa & (ref != ""), "ref_station",
                 lambda i: f"ref_station is only for tdoa rows; expected an empty cell on "
                 f"{_a(kind[i])} row, found {_q(ref[i])}")

    value, _ = _numbers(table, problems, "value", required=True)
    unit = np.array([t.lower() for t in _texts(table, "unit")], dtype=object)
    if "unit" in table.cells:
        ok = np.array([k not in _UNITS or u in _UNITS[k] for k, u in zip(kind, unit,
                                                                          strict=True)])

        def unit_message(i: int) -> str:
            accepted = {"aoa": "'rad'", "rss": "'dBm'"}.get(kind[i], "'m', 's' or 'ns'")
            return (f"expected an empty cell or {accepted} for {_a(kind[i])} row, found "
                    + _found(table.cells["unit"], i))

        problems.add(~ok, "unit", unit_message)
    timing = np.isin(kind, TIMING_KINDS)
    with np.errstate(over="ignore"):
        value = np.where(timing & (unit == "s"), value * SPEED_OF_LIGHT, value)
        value = np.where(timing & (unit == "ns"), value * SPEED_OF_LIGHT / 1e9, value)
    problems.add(np.isinf(value), "value", lambda i: "expected a time whose range in metres is "
                 f"finite, found {_found(table.cells['value'], i)} {unit[i]}")

    ue = _texts(table, "ue", ids=True)
    ue[ue == ""] = "0"
    snr_db, _ = _numbers(table, problems, "snr_db", required=False)
    true_x, miss_x = _numbers(table, problems, "true_x_m", required=False)
    true_y, miss_y = _numbers(table, problems, "true_y_m", required=False)
    problems.add(miss_x & ~miss_y, "true_x_m", "true_x_m is empty but true_y_m is given; expected "
                 "both truth coordinates or neither")
    problems.add(miss_y & ~miss_x, "true_y_m", "true_y_m is empty but true_x_m is given; expected "
                 "both truth coordinates or neither")

    los = np.full(len(table.rows), None, dtype=object)
    if "los" in table.cells:
        raw_los = table.cells["los"]
        text = [t.lower() for t in _as_text(raw_los)]
        bad = np.zeros(len(text), dtype=bool)
        for i, t in enumerate(text):
            if t in _LOS_TRUE:
                los[i] = True
            elif t in _LOS_FALSE:
                los[i] = False
            elif t:
                bad[i] = True
        problems.add(bad, "los", lambda i: "expected true/false (or 1/0, yes/no, los/nlos) or an "
                     "empty cell, found " + _found(raw_los, i))

    problems.raise_first()
    return pd.DataFrame({
        "time_s": time_s,
        "kind": _str_column(kind),
        "station": _str_column(station),
        "ref_station": _str_column(ref),
        "value": value.astype(np.float64),
        "ue": _str_column(ue),
        "snr_db": snr_db,
        "true_x_m": true_x,
        "true_y_m": true_y,
        "los": pd.array(list(los), dtype="boolean"),
        "row": table.rows.astype(np.int64),
    })


def _stations(table: _Table) -> pd.DataFrame:
    _require(table, _ST_REQUIRED, "stations")
    problems = _Problems(table)
    station = _texts(table, "station", ids=True)
    problems.add(station == "", "station", "expected a station id, found an empty cell")
    first_row: dict[str, int] = {}
    duplicate = np.zeros(len(station), dtype=bool)
    for i, s in enumerate(station):
        if s and s in first_row:
            duplicate[i] = True
        elif s:
            first_row[s] = int(table.rows[i])
    problems.add(duplicate, "station", lambda i: f"station id {_q(station[i])} appears again "
                 f"(first on row {first_row[station[i]]}); expected unique ids")
    x, _ = _numbers(table, problems, "x_m", required=True)
    y, _ = _numbers(table, problems, "y_m", required=True)
    azimuth, _ = _numbers(table, problems, "azimuth_deg", required=False)
    height, _ = _numbers(table, problems, "height_m", required=False)
    problems.raise_first()
    return pd.DataFrame({
        "station": _str_column(station),
        "x_m": x,
        "y_m": y,
        "site": _str_column(_texts(table, "site")),
        "azimuth_deg": azimuth,
        "height_m": height,
    })


def read_measurements(path: str | os.PathLike) -> pd.DataFrame:
    """Read and validate a measurements table (CSV or Parquet by extension).

    Returns the normalised table with :data:`MEASUREMENT_COLUMNS`: ``time_s`` [s], ``kind``,
    ``station``, ``ref_station`` ("" unless tdoa), ``value`` (timing kinds in metres: toa = r,
    tof = 2r, tdoa = r_j - r_i, converted from ``unit`` s/ns with c = 299 792 458 m/s; aoa [rad];
    rss [dBm]), ``ue`` ("0" by default), ``snr_db``, ``true_x_m``, ``true_y_m`` [m] (NaN when
    absent), ``los`` (pandas "boolean", NA when absent) and ``row`` (the 1-based spreadsheet row
    in the file; header = row 1).  Unknown columns are dropped.

    Raises:
        InputError: one line naming the file, row, column and what was expected, for the first
            offending row (see docs/field-logs.md for every rule).
    """
    return _measurements(_open_table(path))


def read_stations(path: str | os.PathLike) -> pd.DataFrame:
    """Read and validate a stations table (CSV or Parquet by extension).

    Returns :data:`STATION_COLUMNS`: ``station`` (text id), ``x_m``, ``y_m`` [m, local east/north
    frame], ``site`` ("" when absent), ``azimuth_deg``, ``height_m`` (NaN when absent).

    Raises:
        InputError: bad file, missing column, empty or duplicate id, non-finite coordinate.
    """
    return _stations(_open_table(path))


def _check_station_ids(measurements: pd.DataFrame, stations: pd.DataFrame, measurements_path: str,
                       stations_path: str) -> None:
    known = stations["station"].to_numpy(dtype=object)
    known_set = set(known)
    station = measurements["station"].to_numpy(dtype=object)
    ref = measurements["ref_station"].to_numpy(dtype=object)
    bad_station = np.array([s not in known_set for s in station], dtype=bool)
    bad_ref = np.array([r != "" and r not in known_set for r in ref], dtype=bool)
    if not (bad_station.any() or bad_ref.any()):
        return
    i_s = int(np.argmax(bad_station)) if bad_station.any() else len(station)
    i_r = int(np.argmax(bad_ref)) if bad_ref.any() else len(station)
    i, column = (i_s, "station") if i_s <= i_r else (i_r, "ref_station")
    sid = (station if column == "station" else ref)[i]
    listed = ", ".join(_q(k) for k in known[:10]) + (", ..." if len(known) > 10 else "")
    hint = next((f"; did you mean {_q(k)}? (ids are case-sensitive)" for k in known
                 if k.lower() == sid.lower()), "")
    raise InputError(f"station {_q(sid)} is not in the stations table {stations_path} (it has "
                     f"{listed}){hint}", path=measurements_path,
                     row=int(measurements["row"].iloc[i]), column=column)


def read_log(measurements_path: str | os.PathLike, stations_path: str | os.PathLike) -> FieldLog:
    """Read both tables of a field log and check that every station id is in the stations table.

    Args:
        measurements_path: measurements table (.csv or .parquet).
        stations_path: stations table (.csv or .parquet).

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
    normalised table does), which is kept so that a filtered log still points at its source rows.
    """
    rows = None
    if "row" in measurements.columns and pd.api.types.is_integer_dtype(measurements["row"]):
        if not measurements["row"].isna().any():
            rows = measurements["row"].to_numpy(dtype=np.int64)
    m = _measurements(_frame_table(measurements.drop(columns=["row"], errors="ignore"),
                                   measurements_name, rows))
    s = _stations(_frame_table(stations, stations_name))
    _check_station_ids(m, s, measurements_name, stations_name)
    return FieldLog(m, s, measurements_name, stations_name)


# ----------------------------------------------------------------------------------------------
# Errors against the ground truth (docs/field-logs.md, "Errors table"; thesis Sec. 6.2.2 and 5.2)
# ----------------------------------------------------------------------------------------------


def _serving_stations(m: pd.DataFrame, stations: pd.DataFrame, path: str) -> np.ndarray:
    """Serving station of each row's epoch ``(ue, time_s)``.

    The station of the epoch's tof; without a tof the reference station of its tdoa rows;
    without either the station nearest to the epoch's truth (first row of the epoch; ties go to
    the first station in the stations table; [A-26]).  Two different tof stations (or,
    without tof, two different tdoa references) in one epoch are an :class:`InputError`.
    """
    epoch = m.groupby(["ue", "time_s"], sort=False).ngroup().to_numpy()
    num_epochs = int(epoch.max()) + 1 if len(epoch) else 0
    kind = m["kind"].to_numpy(dtype=object)
    serving = np.full(num_epochs, None, dtype=object)
    for source, column, what in (("tof", "station", "tof station"),
                                 ("tdoa", "ref_station", "tdoa reference station")):
        ids = m[column].to_numpy(dtype=object)
        first_row: dict[int, int] = {}
        for i in np.flatnonzero(kind == source):
            e = epoch[i]
            if e in first_row:
                if ids[i] != serving[e]:
                    raise InputError(
                        f"{what} {_q(ids[i])} differs from {_q(serving[e])} on row {first_row[e]} "
                        f"of the same epoch (ue {_q(m['ue'].iloc[i])}, time_s "
                        f"{m['time_s'].iloc[i]:g}); expected one serving station per epoch",
                        path=path, row=int(m["row"].iloc[i]), column=column)
            elif serving[e] is None:
                serving[e] = ids[i]
                first_row[e] = int(m["row"].iloc[i])
    missing = np.flatnonzero(np.array([s is None for s in serving], dtype=bool))
    if missing.size:
        _, first = np.unique(epoch, return_index=True)  # first row of each epoch
        rows = first[missing]
        dx = m["true_x_m"].to_numpy()[rows, None] - stations["x_m"].to_numpy()[None, :]
        dy = m["true_y_m"].to_numpy()[rows, None] - stations["y_m"].to_numpy()[None, :]
        nearest = np.argmin(np.hypot(dx, dy), axis=1)
        serving[missing] = stations["station"].to_numpy(dtype=object)[nearest]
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
        DataFrame with the measurement columns (``row`` renamed ``source_row``) followed by
        ``role``, ``true_value`` and ``error_m = value - true_value``; one row per toa, tof, tdoa
        and aoa measurement, in file order.

    Raises:
        InputError: a row without ground truth (named), no rows other than rss, or an epoch with
            two serving stations.
    """
    path = log.measurements_path
    m = log.measurements
    m = m[m["kind"] != "rss"].reset_index(drop=True)
    if len(m) == 0:
        raise InputError("no toa, tof, tdoa or aoa rows; errors are not defined for rss alone",
                         path=path)
    no_truth = (m["true_x_m"].isna() | m["true_y_m"].isna()).to_numpy()
    if no_truth.all():
        raise InputError("the log has no ground truth; errors need true_x_m and true_y_m on "
                         "every row", path=path, column="true_x_m")
    if no_truth.any():
        i = int(np.argmax(no_truth))
        raise InputError("this row has no ground truth; errors need true_x_m and true_y_m on "
                         "every row (drop rows without truth first)", path=path,
                         row=int(m["row"].iloc[i]), column="true_x_m")
    st = log.stations.set_index("station")
    for column in ("station", "ref_station"):
        ids = m[column][m[column] != ""]
        unknown = ~ids.isin(st.index)
        if unknown.any():
            i = int(unknown.to_numpy().argmax())
            raise InputError(f"station {_q(ids.iloc[i])} is not in the stations table "
                             f"{log.stations_path}", path=path,
                             row=int(m["row"].loc[ids.index[i]]), column=column)

    tx = m["true_x_m"].to_numpy(dtype=np.float64)
    ty = m["true_y_m"].to_numpy(dtype=np.float64)
    sx = st["x_m"].reindex(m["station"]).to_numpy(dtype=np.float64)
    sy = st["y_m"].reindex(m["station"]).to_numpy(dtype=np.float64)
    kind = m["kind"].to_numpy(dtype=object)
    tdoa = kind == "tdoa"
    ref = m["ref_station"].where(tdoa, m["station"])  # any valid id where not tdoa
    rx = st["x_m"].reindex(ref).to_numpy(dtype=np.float64)
    ry = st["y_m"].reindex(ref).to_numpy(dtype=np.float64)
    r = np.hypot(tx - sx, ty - sy)
    r_ref = np.hypot(tx - rx, ty - ry)
    angle = np.arctan2(ty - sy, tx - sx)
    true_value = np.select([kind == "toa", kind == "tof", tdoa, kind == "aoa"],
                           [r, 2.0 * r, r - r_ref, angle])
    value = m["value"].to_numpy(dtype=np.float64)
    error = value - true_value
    aoa = kind == "aoa"
    error[aoa] = (error[aoa] + np.pi) % (2.0 * np.pi) - np.pi

    serving = _serving_stations(m, log.stations, path)
    role = np.where(m["station"].to_numpy(dtype=object) == serving, "serving", "neighbour")
    out = m.rename(columns={"row": "source_row"})
    out["role"] = pd.Series(role.astype(str), dtype=str)
    out["true_value"] = true_value
    out["error_m"] = error
    return out


def summarize_errors(errors: pd.DataFrame) -> pd.DataFrame:
    """Per ``role`` and ``kind``: ``count``, ``mean``, ``std``, ``median``, ``min``, ``max`` of
    ``error_m`` (metres; radians for aoa), for a table from :func:`errors_from_log`."""
    grouped = errors.groupby(["role", "kind"], sort=True)["error_m"]
    return grouped.agg(["count", "mean", "std", "median", "min", "max"]).reset_index()


def read_value_table(path: str | os.PathLike, columns_text: str, group_by: str | None = None,
                     where: str | None = None):
    """Read the numeric ``columns`` of a CSV/Parquet table, optionally split by ``group_by``.

    The table reader of the mixture verbs (``fit``, ``select``, ``compare``); any table works,
    not only field logs.

    ``where`` (``COL=V1[,V2]``) keeps only the rows whose COL is one of the values.
    Returns ``{group_name: (N, D) float array}`` (one group ``"all"`` without ``group_by``).
    Rows whose value is missing (empty cell) are skipped and counted; text that is not a number
    or an infinite value is an :class:`InputError` naming the file, the row and the column.
    """
    columns = [c.strip() for c in columns_text.split(",") if c.strip()]
    if not columns:
        raise InputError("--columns: expected one or more column names, e.g. error_m")
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in (".csv", ".parquet"):
        raise InputError("expected a file ending in .csv or .parquet", path=path)
    if not p.is_file():
        raise InputError("no such file", path=path)
    try:
        frame = pd.read_csv(p, dtype=str, keep_default_na=False) if ext == ".csv" \
            else pd.read_parquet(p)
    except Exception as err:  # noqa: BLE001 - any reader failure is a bad input file
        raise InputError(f"cannot read the table ({str(err).splitlines()[0]})", path=path) \
            from None
    frame.columns = [str(c).strip() for c in frame.columns]
    where_col, where_values = None, None
    if where is not None:
        where_col, sep, vals = where.partition("=")
        where_col = where_col.strip()
        where_values = {v.strip() for v in vals.split(",") if v.strip()}
        if not sep or not where_col or not where_values:
            raise InputError(f"--where: expected COL=VALUE[,VALUE], found {where!r}")
    for col in [*columns, *([group_by] if group_by else []), *([where_col] if where else [])]:
        if col not in frame.columns:
            raise InputError(f"no such column; the table has: {', '.join(frame.columns)}",
                             path=path, column=col)
    if where is not None:
        keep = frame[where_col].astype(str).str.strip().isin(where_values).to_numpy()
        if not keep.any():
            raise InputError(f"--where: no row has {where_col} in {sorted(where_values)}",
                             path=path, column=where_col)
        # keep the original spreadsheet row numbers for messages about values
        frame = frame.assign(_row=np.arange(len(frame)) + 2)[keep].reset_index(drop=True)
    rows = frame["_row"].to_numpy() if where is not None else np.arange(len(frame)) + 2
    values = np.empty((len(frame), len(columns)))
    missing = np.zeros(len(frame), dtype=bool)
    for j, col in enumerate(columns):
        raw = frame[col]
        text = raw.astype(str).str.strip()
        empty = raw.isna().to_numpy() | text.str.lower().isin(["", "nan", "na", "none"]).to_numpy()
        num = pd.to_numeric(raw.where(~empty, None), errors="coerce").to_numpy(dtype=float)
        bad = ~empty & ~np.isfinite(num)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"expected a finite number, found {str(raw.iloc[i])[:40]!r}",
                             path=path, row=int(rows[i]), column=col)
        values[:, j] = num
        missing |= empty
    if group_by:
        keys = frame[group_by].astype(str).str.strip().to_numpy()
        groups = {g: values[(keys == g) & ~missing] for g in sorted(set(keys[~missing]))}
    else:
        groups = {"all": values[~missing]}
    if not groups:
        raise InputError("no rows with values to fit", path=path, column=columns[0])
    return groups, int(missing.sum()), columns
