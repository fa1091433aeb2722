"""The vectorised field-log reader against the cell-by-cell Python reader it replaced (issue 9).

``tests/reference/python_field_log.py`` is the reader as it was (csv module, one Python call per
cell).  Whatever the file holds, both must give the same normalised tables, or the same one-line
message naming the same file, row and column.  Also: the C kernels used for trimming and number
parsing agree with ``str.strip`` and ``float``; directories and globs are one table.
"""

from __future__ import annotations

import csv
import io
import math
import os
import sys

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference import python_field_log as ref
from test_io import BAD_MEASUREMENTS, BAD_STATIONS, GOOD_ROWS, HEADER, NASTY, PLAUSIBLE, STATIONS

from toapos import _cells
from toapos import io as tio
from toapos.io import InputError


def _outcome(fn, *args):
    """The table(s) ``fn`` returns, or the message, path, row and column of its InputError."""
    try:
        return "ok", fn(*args)
    except InputError as err:
        return "error", (str(err), err.path, err.row, err.column)


def _same(new, old):
    assert new[0] == old[0], (new, old)
    if new[0] == "error":
        assert new[1] == old[1]
        return
    a, b = new[1], old[1]
    if isinstance(a, tio.FieldLog):
        pd.testing.assert_frame_equal(a.measurements, b.measurements)
        pd.testing.assert_frame_equal(a.stations, b.stations)
    else:
        pd.testing.assert_frame_equal(a, b)


def _both(path, stations=None):
    if stations is None:
        _same(_outcome(tio.read_measurements, path), _outcome(ref.read_measurements, path))
    else:
        new, old = _outcome(tio.read_log, path, stations), _outcome(ref.read_log, path, stations)
        _same(new, old)
        if new[0] == "ok":
            _same(_outcome(tio.errors_from_log, new[1]), _outcome(ref.errors_from_log, old[1]))


# --- every malformed case of test_io, read by both -----------------------------------------------


@pytest.mark.parametrize("case", BAD_MEASUREMENTS, ids=[c[0] for c in BAD_MEASUREMENTS])
def test_bad_measurements_same_message(tmp_path, case):
    _, rows, header, *_ = case
    meas, stations = tmp_path / "m.csv", tmp_path / "s.csv"
    meas.write_text(header + "".join(r + "\n" for r in rows))
    stations.write_text(STATIONS)
    _both(meas, stations)


@pytest.mark.parametrize("case", BAD_STATIONS, ids=[c[0] for c in BAD_STATIONS])
def test_bad_stations_same_message(tmp_path, case):
    path = tmp_path / "s.csv"
    path.write_text(case[1])
    _same(_outcome(tio.read_stations, path), _outcome(ref.read_stations, path))


@pytest.mark.parametrize("content", [
    b"", b"\xef\xbb\xbf \r\n\r\n", b"\xff\xfe", b"PK\x03\x04\x14\x00",
    b"time_s,kind,station,value\n0,toa,K\xf6ln,1\n",          # not UTF-8
    b"time_s,kind,station,value\n0,toa,A,1\x00\n",            # NUL byte
    b"\n\ntime_s,kind,station,value\n\n0,toa,A,1\n",          # blank lines before the header
    b",,,\ntime_s,kind,station,value\n0,toa,A,1\n",           # an all-empty first row
    b"time_s,kind,station,value\n0,toa,A\n1,toa,B,2,,\n",     # fewer cells; empty extra cells
    b"time_s,kind,station,value\n0,toa,A,1,7\n",              # a non-empty extra cell
    b'time_s,kind,"sta\ntion",value\n0,toa,A,1\n',            # a line break in the header
    b'time_s,kind,station,value\n0,"to\na",A,1\n',            # a line break in a cell
    b'time_s,kind,station,value\n0,toa,"A""B",1\n0,toa,"x",y\n',
    b'time_s,kind,station,value\n0,toa,A,"1\n',               # an unterminated quote
    b"time_s;kind;station;value\n0;toa;A;1,5\n",               # decimal comma
    b"time_s\tkind\tstation\tvalue\r\n0\ttoa\tA\t1\r\n\r\n \t \t \t \r\n1\ttoa\tA\t2\r\n",
    b"time_s,kind,station,value\r0,toa,A,1\r1,toa,A,2\r",    # old Mac line ends
    "time_s,kind,station,value\n0,toa,A,\u0661\n1,toa,A,1_0\n\u20070,toa,A,3\x1c\n".encode(),
    b"time_s,kind,station,value,unit\n0,toa,A,1e400,\n0,toa,A,1,NS\n0,toa,A,-inf,\n",
    b"time_s,kind,station,value\n0,toa,A," + b"9" * 140_000 + b"\n",  # longer than csv allows
])
def test_odd_files_same_outcome(tmp_path, content):
    path = tmp_path / "m.csv"
    path.write_bytes(content)
    _both(path)


_TYPED_HEAD = "time_s,kind,station,ref_station,value,unit,snr_db,true_x_m,true_y_m\n"


@pytest.mark.parametrize("body", [
    # number cells in every spelling the CSV reader parses (spaces, quotes, signs, exponents)
    '0,tof,A,,1000,,10,300,400\n 1 ,toa,B,,"400.5",,+5, 3e2 ,4E+02\n,,,,,,,,\n'
    '2,toa,C,,.5,,,5.,-0\n',
    '0,tof,A,,1000,,10,300,400\n1,toaX,B,,400,,5,300,400\n',          # a problem elsewhere
    '0,tof,A,,1000,,10,300,400\n1,toa,B,,1e300,s,5,300,400\n',        # finite, then not in m
    '0,tof,A,,1000,,10,300,400\n1,toa,B,,,,5,300,400\n',              # an empty required cell
    '0,tof,A,,1000,,10,300,\n',                                        # one truth coordinate
    '0,tof,A,,1000,,10,300,400\n1,toa,D,,400,,5,300,400\n',           # unknown station
    '0,tof,A,,1000,,10,300,400\n1,toa,B,,nan,,5,300,400\n',           # nan: read as text
])
def test_typed_number_columns_same_outcome(tmp_path, body):
    """Number columns parsed by the CSV reader: the same tables, and every message from the
    cells as written (the file read again as text)."""
    meas, stations = tmp_path / "m.csv", tmp_path / "s.csv"
    meas.write_text(_TYPED_HEAD + body)
    stations.write_text("station,x_m,y_m,height_m\nA,0,0,\nB, 300 ,0,30\nC,0,4e2,\n")
    _both(meas, stations)
    table = tio._open_table(meas, numeric=tio._MEAS_NUMBERS)
    assert (table.reopen is not None) == ("nan" not in body)  # the typed route was taken
    if table.reopen is not None:
        assert _cells.is_float(table.cells["value"])
        assert _cells.is_text(table.reopen().cells["value"])
    assert tio._open_table(stations, numeric=tio._ST_NUMBERS).reopen is not None


def test_typed_stations_duplicate_message(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("station,x_m,y_m\nA,0,0\nB,1.5,2\nA, 3 ,1e1\n")
    _same(_outcome(tio.read_stations, path), _outcome(ref.read_stations, path))
    with pytest.raises(InputError, match="s.csv, row 4, column 'station'"):
        tio.read_stations(path)


# --- fuzz: random messy tables as CSV and as Parquet ---------------------------------------------


@st.composite
def _tables(draw):
    groups = ["ref_station", "unit", "ue", "snr_db", "true_x_m,true_y_m", "los", "extra"]
    optional = [c for c in ",".join(draw(st.lists(st.sampled_from(groups), unique=True))).split(",")
                if c]
    header = list(draw(st.permutations(["time_s", "kind", "station", "value", *optional])))
    if draw(st.integers(0, 9)) == 0:
        header[draw(st.integers(0, len(header) - 1))] = draw(st.sampled_from(["", "Kind", " x"]))
    cells = NASTY + ["1.0", "007", " B ", "NS", "RAD", "+.5e1", "1e-400", "Yes", "nlos", "٣",
                     "1_5", "\x1fC", "\u3000A\u3000"]
    rows = []
    for _ in range(draw(st.integers(0, 8))):
        if draw(st.integers(0, 11)) == 0:
            rows.append([""] * len(header))  # a blank row
            continue
        rows.append([draw(st.sampled_from(PLAUSIBLE.get(c, ["1"]) * 10 + cells)) for c in header])
    return header, rows


def _write_csv(path, header, rows, delimiter=",", encoding="utf-8", newline="\n"):
    buffer = io.StringIO()
    writer = csv.writer(buffer, delimiter=delimiter, lineterminator=newline)
    writer.writerow(header)
    writer.writerows(rows)
    path.write_bytes(buffer.getvalue().encode(encoding))


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(table=_tables(), style=st.sampled_from([(",", "utf-8", "\n"), (";", "utf-8-sig", "\r\n"),
                                               ("\t", "utf-16", "\n"), (",", "utf-8", "\r")]))
def test_fuzz_csv_same_as_python_reader(tmp_path, table, style):
    header, rows = table
    meas, stations = tmp_path / "fuzz.csv", tmp_path / "st.csv"
    _write_csv(meas, header, rows, *style)
    stations.write_text(STATIONS)
    _both(meas, stations)


def _typed(values: list[str], kind: int):
    """A column of cells as a typed Parquet column: text, float, int or bool (where they fit)."""
    if kind == 1:
        out = []
        for v in values:
            try:
                out.append(float(v) if v.strip() else None)
            except ValueError:
                return values
        return pd.array(out, dtype="Float64") if None in out else out
    if kind == 2 and all(v.strip().lstrip("+-").isdigit() for v in values if v.strip()):
        return pd.array([int(v) if v.strip() else None for v in values], dtype="Int64")
    if kind == 3 and all(v in ("true", "0", "") for v in values):
        return pd.array([None if v == "" else v == "true" for v in values], dtype="boolean")
    return [None if v == "" and kind == 4 else v for v in values]


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(table=_tables(), kinds=st.lists(st.integers(0, 4), min_size=12, max_size=12))
def test_fuzz_parquet_same_as_python_reader(tmp_path, table, kinds):
    header, rows = table
    names = [h if h else f"unnamed{j}" for j, h in enumerate(header)]
    if len({n.strip().lower() for n in names}) < len(names):
        return
    frame = pd.DataFrame({n: _typed([r[j] for r in rows], kinds[j]) for j, n in enumerate(names)})
    meas, stations = tmp_path / "fuzz.parquet", tmp_path / "st.csv"
    frame.to_parquet(meas)
    stations.write_text(STATIONS)
    _both(meas, stations)


# --- the C kernels against Python -----------------------------------------------------------------


def test_trim_is_str_strip_for_every_code_point():
    import pyarrow as pa

    chars = [chr(c) for c in range(sys.maxunicode + 1) if not 0xD800 <= c <= 0xDFFF]
    cells = [f"{c}x{c}" for c in chars] + [f"{c}{c}" for c in chars]
    got = _cells.trimmed(pa.array(cells)).to_pylist()
    assert got == [c.strip() for c in cells]


@settings(max_examples=400, deadline=None)
@given(st.text(alphabet="0123456789+-.eE_ naifnty\u0661\u00a0x", max_size=12))
def test_number_cells_parse_as_python_float(text):
    import pyarrow as pa

    x, missing, bad = _cells.as_numbers(_cells.text_cells(pa.array([text, "1"])))
    t = text.strip()
    try:
        expected = float(t)
    except ValueError:
        expected = None
    assert missing[0] == (t == "")
    if t == "":
        return
    if expected is None or not math.isfinite(expected):
        assert bad[0] and np.isnan(x[0])
    else:
        assert not bad[0] and x[0] == expected


@pytest.mark.parametrize("large", [False, True])
def test_byte_scans_of_sliced_text(large):
    """The byte scans behind ``as_ids`` and ``encode`` read a sliced array's own cells only."""
    import pyarrow as pa

    cells = ["1.0", "A", "", "B", "2.50", "", "", "C"]
    text = pa.array(cells, type=pa.large_string() if large else pa.string())
    for start in range(len(cells)):
        for stop in range(start, len(cells) + 1):
            part = text[start:stop]
            want = cells[start:stop]
            assert _cells.text_bytes(part) == sum(len(c) for c in want)
            assert _cells._has_byte(part, ord(".")) == any("." in c for c in want)
            assert _cells.as_ids(part).to_pylist() == [_cells.id_text(c) for c in want]
            if want:
                codes, values = _cells.encode(part)
                assert [values[c] for c in codes] == want


def _read_rows(path, queue):
    queue.put(len(tio.read_measurements(path)))


@pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called")  # the fork is the test
def test_parallel_conversions_same_table_and_safe_after_fork(tmp_path, monkeypatch):
    """The column conversions on the thread pool give the serial table; a forked child (which
    has none of the parent's pool threads) makes its own pool instead of waiting forever."""
    import multiprocessing

    path = tmp_path / "m.csv"
    path.write_text(HEADER + "".join(r + "\n" for r in GOOD_ROWS) * 50)
    monkeypatch.setattr(tio, "_PARALLEL_ROWS", 10**9)
    serial = tio.read_measurements(path)
    monkeypatch.setattr(tio, "_PARALLEL_ROWS", 1)
    pd.testing.assert_frame_equal(tio.read_measurements(path), serial)
    assert tio._POOL and tio._POOL[0] == os.getpid()
    if "fork" not in multiprocessing.get_all_start_methods():
        return
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_read_rows, args=(path, queue))
    child.start()
    child.join(60)
    if child.is_alive():  # stuck on the parent's pool: do not leave it behind
        child.kill()
        child.join()
    assert child.exitcode == 0 and queue.get(timeout=10) == len(serial)


def test_nearest_station_exact_with_ties():
    """k-d tree path = brute force, ties to the first station, also with many equidistant ones."""
    rng = np.random.default_rng(3)
    ring = [(a * u, b * v) for a, b in ((60, 80), (80, 60), (100, 0), (0, 100))
            for u in (1, -1) for v in (1, -1)]  # 16 stations (4 repeated) 100 m from the origin
    far = rng.uniform(200, 1e3, 300) * np.exp(1j * rng.uniform(0, 2 * np.pi, 300))
    sx = np.concatenate([[3e3], [p[0] for p in ring], far.real])
    sy = np.concatenate([[3e3], [p[1] for p in ring], far.imag])
    px = np.concatenate([[0.0, 60.0], rng.uniform(-1e3, 1e3, 70_000)])
    py = np.concatenate([[0.0, 80.0], rng.uniform(-1e3, 1e3, 70_000)])
    got = tio._nearest_station(px, py, sx, sy)  # 70,002 x 317 > the brute-force budget: tree
    brute = np.argmin(np.hypot(px[:, None] - sx, py[:, None] - sy), axis=1)
    np.testing.assert_array_equal(got, brute)
    assert got[0] == 1 and got[1] == 1  # the first of the 16 equidistant; the station itself


# --- directories and globs ------------------------------------------------------------------------


def _split(tmp_path, rows_a, rows_b, header=HEADER, name="log", ext=("csv", "csv")):
    d = tmp_path / name
    d.mkdir()
    for part, (rows, e) in enumerate(zip((rows_a, rows_b), ext, strict=True)):
        text = header + "".join(r + "\n" for r in rows)
        path = d / f"part-{part}.{e}"
        if e == "csv":
            path.write_text(text)
        else:
            pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False).to_parquet(path)
    (tmp_path / "st.csv").write_text(STATIONS)
    return d, tmp_path / "st.csv"


def test_directory_is_one_table(tmp_path):
    d, stations = _split(tmp_path, GOOD_ROWS[:2], GOOD_ROWS[2:], ext=("csv", "parquet"))
    (d / "_SUCCESS").write_text("")
    (d / ".part-0.csv.crc").write_text("x")
    log = tio.read_log(d, stations)
    m = log.measurements
    assert list(m.columns) == [*tio.MEASUREMENT_COLUMNS, "file"]
    assert m["row"].tolist() == [2, 3, 2, 3]
    assert m["file"].astype(str).tolist() == [str(d / "part-0.csv")] * 2 + [
        str(d / "part-1.parquet")] * 2
    whole = tmp_path / "whole.csv"
    whole.write_text(HEADER + "".join(r + "\n" for r in GOOD_ROWS))
    single = tio.read_log(whole, stations).measurements
    pd.testing.assert_frame_equal(m.drop(columns=["file", "row"]),
                                  single.drop(columns=["row"]))
    # a glob names the same files
    globbed = tio.read_log(str(d / "part-*"), stations).measurements
    pd.testing.assert_frame_equal(globbed, m)
    errors = tio.errors_from_log(log)
    assert "source_file" in errors.columns and errors["source_row"].tolist() == [2, 3, 2, 3]


@pytest.mark.parametrize("case", BAD_MEASUREMENTS, ids=[c[0] for c in BAD_MEASUREMENTS])
def test_directory_messages_name_the_file(tmp_path, case):
    """Each malformed case as the second file of a directory: the message names that file."""
    _, rows, header, row, column, expected = case
    if header != HEADER:
        return  # header cases: the columns differ from the first file's (tested below)
    d = tmp_path / "log"
    d.mkdir()
    (d / "a.csv").write_text(HEADER + "".join(r + "\n" for r in GOOD_ROWS))
    (d / "b.csv").write_text(header + "".join(r + "\n" for r in rows))
    (tmp_path / "st.csv").write_text(STATIONS)
    with pytest.raises(InputError) as info:
        tio.read_log(d, tmp_path / "st.csv")
    assert (info.value.path, info.value.row, info.value.column) == (str(d / "b.csv"), row, column)
    assert expected in str(info.value)


def test_directory_bad_input(tmp_path):
    d, stations = _split(tmp_path, GOOD_ROWS, GOOD_ROWS)
    (d / "part-1.csv").write_text(HEADER.replace(",los", "") + "0,toa,A,,1,,,1,1\n")
    with pytest.raises(InputError) as info:
        tio.read_measurements(d)
    assert info.value.path == str(d / "part-1.csv") and info.value.row == 1
    assert "the columns differ from those of" in str(info.value)
    assert "missing los" in str(info.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="is a directory without .csv or .parquet files"):
        tio.read_measurements(empty)
    with pytest.raises(InputError, match="no file matches this pattern"):
        tio.read_measurements(str(tmp_path / "nothing-*.csv"))
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="notes.txt: expected a file ending in .csv or .parquet"):
        tio.read_measurements(str(tmp_path / "[nq]*"))
    # a station listed in two files of a stations directory
    sd = tmp_path / "stations"
    sd.mkdir()
    (sd / "a.csv").write_text("station,x_m,y_m\nA,0,0\nB,1,1\n")
    (sd / "b.csv").write_text("station,x_m,y_m\nC,0,0\n B ,2,2\n")
    with pytest.raises(InputError) as info:
        tio.read_stations(sd)
    assert (info.value.path, info.value.row, info.value.column) == (str(sd / "b.csv"), 3,
                                                                    "station")
    assert f"first on row 3 of {sd / 'a.csv'}" in str(info.value)


def test_log_from_frames_keeps_files(tmp_path):
    d, stations = _split(tmp_path, GOOD_ROWS, GOOD_ROWS)
    log = tio.read_log(d, stations)
    bad = log.measurements.copy()
    bad.loc[5, "station"] = "Z"
    with pytest.raises(InputError) as info:
        tio.log_from_frames(bad, log.stations)
    assert (info.value.path, info.value.row) == (str(d / "part-1.csv"), 3)


# --- the value tables of fit / select / compare ---------------------------------------------------


def _value_frame(rng, n=400):
    cells = np.array(["cell-7", "cell-10", "cell-2", " cell-3 "])
    x = rng.normal(size=n)
    text = np.array([repr(float(v)) for v in x], dtype=object)
    text[rng.random(n) < 0.05] = ""
    text[rng.random(n) < 0.03] = "NaN"
    return pd.DataFrame({"cell": cells[rng.integers(0, 4, n)],
                         "Kind": rng.choice(["toa", "tof"], n), "error_m": text,
                         "y": rng.normal(size=n)})


@pytest.mark.parametrize("ext", ["csv", "parquet"])
@pytest.mark.parametrize("group_by,where", [(None, None), ("cell", None), ("cell", "Kind=toa"),
                                            (None, "Kind=tof,toa")])
def test_value_table_same_as_before(tmp_path, rng, ext, group_by, where):
    frame = _value_frame(rng)
    path = tmp_path / f"t.{ext}"
    frame.to_csv(path, index=False) if ext == "csv" else frame.to_parquet(path)
    new = tio.read_value_table(path, "error_m,y", group_by, where)
    old = ref.read_value_table(path, "error_m,y", group_by, where)
    assert (new.skipped, new.columns, new.weights) == (old[1], old[2], None)
    assert list(new.groups) == list(old[0])
    for name in old[0]:
        np.testing.assert_array_equal(new.groups[name], old[0][name])


def test_value_table_directory_and_messages(tmp_path, rng):
    frame = _value_frame(rng, 300)
    d = tmp_path / "cells"
    d.mkdir()
    frame.iloc[:100].to_csv(d / "a.csv", index=False)
    frame.iloc[100:].to_parquet(d / "b.parquet")
    grouped = tio.read_grouped_values(d, "error_m", "cell")
    whole = tio.read_grouped_values(_write(tmp_path / "all.csv", frame), "error_m", "cell")
    assert grouped.names == whole.names == sorted(grouped.names)
    np.testing.assert_array_equal(grouped.offsets, whole.offsets)
    np.testing.assert_array_equal(grouped.values, whole.values)
    assert grouped.skipped == whole.skipped > 0
    bad = frame.iloc[100:].copy()
    bad.iloc[7, 2] = "12,5"
    bad.to_parquet(d / "b.parquet")
    with pytest.raises(InputError) as info:
        tio.read_grouped_values(d, "error_m", "cell")
    assert (info.value.path, info.value.row, info.value.column) == (str(d / "b.parquet"), 9,
                                                                    "error_m")
    assert "expected a finite number, found '12,5'" in str(info.value)
    frame.assign(cell=np.where(np.arange(300) == 4, "", frame["cell"])).to_csv(d / "a.csv",
                                                                             index=False)
    with pytest.raises(InputError, match="expected a group name, found an empty cell") as info:
        tio.read_grouped_values(d, "error_m", "cell")
    assert (info.value.path, info.value.row) == (str(d / "a.csv"), 6)
    with pytest.raises(InputError, match="no such column; the table has: cell, Kind") as info:
        tio.read_grouped_values(d, "error_m", "kind")  # names are case-sensitive here
    frame.drop(columns=["y"]).to_csv(d / "a.csv", index=False)
    with pytest.raises(InputError, match="the columns differ from those of"):
        tio.read_grouped_values(d, "error_m", "cell")


def _write(path, frame):
    frame.to_csv(path, index=False)
    return path
