"""Field-log v1 reader, validation and errors (toapos.io; docs/field-logs.md)."""

from __future__ import annotations

import csv
import io
import math
import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from toapos.constants import SPEED_OF_LIGHT
from toapos.io import (
    KINDS,
    MEASUREMENT_COLUMNS,
    STATION_COLUMNS,
    FieldLog,
    InputError,
    errors_from_log,
    log_from_frames,
    read_log,
    read_measurements,
    read_stations,
    write_table,
    write_text,
)

DATA = Path(__file__).parent / "data"

STATIONS = "station,x_m,y_m,site\nA,0,0,s1\nB,300,0,s1\nC,0,400,s2\n"
HEADER = "time_s,kind,station,ref_station,value,unit,snr_db,true_x_m,true_y_m,los\n"
GOOD_ROWS = [
    "0,tof,A,,1000,,10,300,400,1",
    "0,toa,B,,400,,5,300,400,0",
    "0,tdoa,B,A,-100,,5,300,400,0",
    "1,toa,C,,300,m,,300,400,",
]


def _files(tmp_path: Path, rows=GOOD_ROWS, header=HEADER, stations=STATIONS):
    meas = tmp_path / "meas.csv"
    st = tmp_path / "st.csv"
    meas.write_text(header + "".join(r + "\n" for r in rows), encoding="utf-8")
    st.write_text(stations, encoding="utf-8")
    return meas, st


def _replace(row: int, text: str) -> list[str]:
    """GOOD_ROWS with spreadsheet row ``row`` (2 = first data row) replaced by ``text``."""
    rows = list(GOOD_ROWS)
    rows[row - 2] = text
    return rows


# --- the good path ------------------------------------------------------------------------------


def test_reads_normalised_schema(tmp_path):
    log = read_log(*_files(tmp_path))
    assert isinstance(log, FieldLog)
    m, s = log.measurements, log.stations
    assert tuple(m.columns) == MEASUREMENT_COLUMNS
    assert tuple(s.columns) == STATION_COLUMNS
    assert m["row"].tolist() == [2, 3, 4, 5]
    assert m["kind"].tolist() == ["tof", "toa", "tdoa", "toa"]
    assert m["ref_station"].tolist() == ["", "", "A", ""]
    assert m["ue"].tolist() == ["0"] * 4
    assert m["los"].dtype == "boolean"
    assert m["los"].iloc[:3].tolist() == [True, False, False]
    assert m["los"].isna().tolist() == [False, False, False, True]
    assert np.isnan(m["snr_db"].iloc[3])
    for col in ("time_s", "value", "snr_db", "true_x_m", "true_y_m"):
        assert m[col].dtype == np.float64
    assert s["site"].tolist() == ["s1", "s1", "s2"]
    assert s["azimuth_deg"].isna().all() and s["height_m"].isna().all()
    assert log.measurements_path.endswith("meas.csv")


def test_messy_spreadsheet_is_accepted(tmp_path):
    """BOM, header case and spaces, ids with spaces or written as 1.0, blank rows, CRLF."""
    meas = tmp_path / "m.csv"
    st = tmp_path / "s.csv"
    meas.write_bytes(
        b"\xef\xbb\xbf Time_S , KIND,Station,ref_station,Value,UE\r\n"
        b"0, TOF , 1 ,,1000,7.0\r\n"
        b"\r\n"
        b",,,,,\r\n"
        b"0,tdoa,2.0,1,-100,7\r\n"
    )
    st.write_bytes(b"station,x_m,y_m,extra\r\n1,0,0,x\r\n2 ,300,0,y\r\n")
    log = read_log(meas, st)
    m = log.measurements
    assert m["kind"].tolist() == ["tof", "tdoa"]
    assert m["station"].tolist() == ["1", "2"]
    assert m["ref_station"].tolist() == ["", "1"]
    assert m["ue"].tolist() == ["7", "7"]
    assert m["row"].tolist() == [2, 5]  # blank spreadsheet rows still count
    assert log.stations["station"].tolist() == ["1", "2"]
    assert "extra" not in log.stations.columns


def test_semicolon_and_utf16(tmp_path):
    meas, st = _files(tmp_path)
    semi = tmp_path / "semi.csv"
    semi.write_text(meas.read_text().replace(",", ";"), encoding="utf-8")
    utf16 = tmp_path / "u16.csv"
    utf16.write_text(meas.read_text(), encoding="utf-16")
    ref = read_measurements(meas)
    pd.testing.assert_frame_equal(read_measurements(semi), ref)
    pd.testing.assert_frame_equal(read_measurements(utf16), ref)


def test_parquet_integer_ids_match_csv_ids(tmp_path):
    """An integer id column in Parquet matches the same ids in CSV."""
    st = tmp_path / "st.csv"
    st.write_text("station,x_m,y_m\n1,0,0\n2,300,0\n")
    meas = tmp_path / "m.parquet"
    pd.DataFrame({
        "time_s": [0.0, 0.0],
        "kind": ["tof", "tdoa"],
        "station": [1, 2],
        "ref_station": [None, 1.0],
        "value": [1000.0, -100.0],
    }).to_parquet(meas)
    log = read_log(meas, st)
    assert log.measurements["station"].tolist() == ["1", "2"]
    assert log.measurements["ref_station"].tolist() == ["", "1"]


@pytest.mark.parametrize("ext", ["csv", "parquet"])
def test_round_trip(tmp_path, rng, ext):
    """write -> read preserves every value exactly (CSV and Parquet)."""
    n = 25
    kinds = rng.choice(["toa", "tof", "tdoa", "aoa", "rss"], size=n)
    ids = np.array(["A", "B", "C"])
    station = ids[rng.integers(0, 3, n)]
    ref = np.where(kinds == "tdoa", np.where(station == "A", "B", "A"), "")
    truth = rng.random(n) < 0.8
    frame = pd.DataFrame({
        "time_s": np.round(rng.random(n) * 100, 3),
        "kind": kinds,
        "station": station,
        "ref_station": ref,
        "value": rng.normal(size=n) * 1e3,
        "ue": rng.choice(["0", "ue-7"], size=n),
        "snr_db": np.where(rng.random(n) < 0.5, rng.normal(size=n), np.nan),
        "true_x_m": np.where(truth, rng.normal(size=n) * 500, np.nan),
        "true_y_m": np.where(truth, rng.normal(size=n) * 500, np.nan),
        "los": pd.array(rng.choice([True, False, None], size=n), dtype="boolean"),
    })
    stations = pd.DataFrame({
        "station": ids,
        "x_m": rng.normal(size=3) * 1e3,
        "y_m": rng.normal(size=3) * 1e3,
        "site": ["a", "", "c"],
        "azimuth_deg": [0.0, 120.0, np.nan],
        "height_m": [30.5, np.nan, 12.0],
    })
    mp, sp = tmp_path / f"m.{ext}", tmp_path / f"s.{ext}"
    write_table(mp, frame)
    write_table(sp, stations)
    log = read_log(mp, sp)
    expected = frame.assign(row=np.arange(2, n + 2))
    pd.testing.assert_frame_equal(log.measurements, expected, check_dtype=False)
    pd.testing.assert_frame_equal(log.stations, stations, check_dtype=False)
    # and the normalised table itself round-trips through the writer
    write_table(tmp_path / f"again.{ext}", log.measurements)
    again = read_measurements(tmp_path / f"again.{ext}")
    pd.testing.assert_frame_equal(again, log.measurements)


def test_unit_conversion_exact(tmp_path):
    rows = [
        "0,toa,A,,1e-6,s,,,,",
        "0,toa,A,,1000,ns,,,,",
        "0,tof,A,,2000,NS,,,,",
        "0,tdoa,B,A,-3e-7,s,,,,",
        "0,toa,A,,123.25,M,,,,",
        "0,aoa,A,,0.5,rad,,,,",
        "0,rss,A,,-80,dBm,,,,",
        "0,toa,A,,0.125,ns,,,,",
    ]
    meas, st = _files(tmp_path, rows)
    v = read_log(meas, st).measurements["value"].to_numpy()
    c = SPEED_OF_LIGHT
    assert c == 299_792_458.0
    assert v[0] == 1e-6 * c
    assert v[1] == 299.792458  # whole nanoseconds: one rounding
    assert v[2] == 599.584916
    assert v[3] == -3e-7 * c
    assert v[4] == 123.25
    assert v[5] == 0.5 and v[6] == -80.0
    assert v[7] == pytest.approx(0.125 * 0.299792458, rel=1e-15)


def test_log_from_frames_keeps_rows_and_validates(tmp_path):
    log = read_log(*_files(tmp_path))
    subset = log.measurements[log.measurements["kind"] == "toa"]
    again = log_from_frames(subset, log.stations)
    assert again.measurements["row"].tolist() == [3, 5]
    bad = subset.assign(station=["B", "Z"])
    with pytest.raises(InputError) as info:
        log_from_frames(bad, log.stations, measurements_name="mem")
    assert (info.value.path, info.value.row, info.value.column) == ("mem", 5, "station")


# --- bad input: one line naming file, row, column and the expectation ---------------------------

BAD_MEASUREMENTS = [
    # (id, rows, header, row, column, expected text)
    ("missing column", GOOD_ROWS, HEADER.replace("value,", "val,"), 1, "value",
     "missing required column"),
    ("unknown kind", _replace(3, "0,toaa,B,,400,,5,300,400,0"), HEADER, 3, "kind",
     "expected one of toa, tof, tdoa, aoa, rss, found 'toaa'"),
    ("non-numeric value", _replace(4, "0,tdoa,B,A,abc,,5,300,400,0"), HEADER, 4, "value",
     "expected a finite number, found 'abc'"),
    ("empty value", _replace(2, "0,tof,A,,,,10,300,400,1"), HEADER, 2, "value",
     "expected a finite number, found an empty cell"),
    ("nan value", _replace(3, "0,toa,B,,nan,,5,300,400,0"), HEADER, 3, "value",
     "expected a finite number"),
    ("inf value", _replace(3, "0,toa,B,,inf,,5,300,400,0"), HEADER, 3, "value",
     "expected a finite number"),
    ("decimal comma", _replace(3, '0,toa,B,,"400,5",,5,300,400,0'), HEADER, 3, "value",
     "decimal"),
    ("bad time", _replace(5, "one,toa,C,,300,m,,300,400,"), HEADER, 5, "time_s",
     "expected a finite number"),
    ("bad snr", _replace(3, "0,toa,B,,400,,loud,300,400,0"), HEADER, 3, "snr_db",
     "expected a finite number or an empty cell, found 'loud'"),
    ("bad truth", _replace(3, "0,toa,B,,400,,5,3OO,400,0"), HEADER, 3, "true_x_m",
     "found '3OO'"),
    ("tdoa without ref", _replace(4, "0,tdoa,B,,-100,,5,300,400,0"), HEADER, 4, "ref_station",
     "a tdoa row needs the id of its reference station"),
    ("ref equals station", _replace(4, "0,tdoa,B,B,-100,,5,300,400,0"), HEADER, 4, "ref_station",
     "equals the station"),
    ("ref on toa row", _replace(3, "0,toa,B,A,400,,5,300,400,0"), HEADER, 3, "ref_station",
     "only for tdoa rows"),
    ("empty station", _replace(3, "0,toa, ,,400,,5,300,400,0"), HEADER, 3, "station",
     "expected a station id"),
    ("truth x only", _replace(3, "0,toa,B,,400,,5,300,,0"), HEADER, 3, "true_y_m",
     "expected both truth coordinates or neither"),
    ("truth y only", _replace(5, "1,toa,C,,300,m,,,400,"), HEADER, 5, "true_x_m",
     "expected both truth coordinates or neither"),
    ("bad unit", _replace(3, "0,toa,B,,400,km,5,300,400,0"), HEADER, 3, "unit",
     "expected an empty cell or 'm', 's' or 'ns' for a toa row, found 'km'"),
    ("unit on aoa", _replace(3, "0,aoa,B,,0.3,deg,5,300,400,0"), HEADER, 3, "unit", "'rad'"),
    ("unit on rss", _replace(3, "0,rss,B,,-80,m,5,300,400,0"), HEADER, 3, "unit", "'dBm'"),
    ("bad los", _replace(3, "0,toa,B,,400,,5,300,400,maybe"), HEADER, 3, "los",
     "expected true/false"),
    ("station unknown", _replace(3, "0,toa,D,,400,,5,300,400,0"), HEADER, 3, "station",
     "station 'D' is not in the stations table"),
    ("ref unknown", _replace(4, "0,tdoa,B,Q,-100,,5,300,400,0"), HEADER, 4, "ref_station",
     "station 'Q' is not in the stations table"),
    ("case mismatch hint", _replace(3, "0,toa,b,,400,,5,300,400,0"), HEADER, 3, "station",
     "did you mean 'B'?"),
    ("too many cells", _replace(3, "0,toa,B,,400,5,,5,300,400,0"), HEADER, 3, None,
     "the header has 10 columns"),
    ("header only", [], HEADER, 2, None, "no data rows"),
    ("duplicate column", GOOD_ROWS, HEADER.replace("snr_db", "kind"), 1, "kind", "twice"),
]


@pytest.mark.parametrize(
    "rows,header,row,column,expected",
    [case[1:] for case in BAD_MEASUREMENTS],
    ids=[case[0] for case in BAD_MEASUREMENTS],
)
def test_bad_measurements(tmp_path, rows, header, row, column, expected):
    meas, st = _files(tmp_path, rows, header)
    with pytest.raises(InputError) as info:
        read_log(meas, st)
    err = info.value
    assert err.path == str(meas)
    assert err.row == row
    assert err.column == column
    text = str(err)
    assert "\n" not in text
    assert text.startswith(f"{meas}, row {row}")
    if column is not None:
        assert f"column '{column}'" in text
    assert expected in text


BAD_STATIONS = [
    ("missing y", "station,x_m\nA,0\n", 1, "y_m", "missing required column"),
    ("duplicate id", "station,x_m,y_m\nA,0,0\nB,1,1\n A ,2,2\n", 4, "station",
     "station id 'A' appears again (first on row 2)"),
    ("duplicate 1 vs 1.0", "station,x_m,y_m\n1,0,0\n1.0,2,2\n", 3, "station", "appears again"),
    ("bad x", "station,x_m,y_m\nA,0,0\nB,east,1\n", 3, "x_m", "found 'east'"),
    ("inf y", "station,x_m,y_m\nA,0,-inf\n", 2, "y_m", "expected a finite number"),
    ("bad height", "station,x_m,y_m,height_m\nA,0,0,tall\n", 2, "height_m", "found 'tall'"),
    ("empty id", "station,x_m,y_m\n,0,0\n", 2, "station", "expected a station id"),
    ("no rows", "station,x_m,y_m\n", 2, None, "no data rows"),
]


@pytest.mark.parametrize(
    "text,row,column,expected", [c[1:] for c in BAD_STATIONS], ids=[c[0] for c in BAD_STATIONS]
)
def test_bad_stations(tmp_path, text, row, column, expected):
    path = tmp_path / "st.csv"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_stations(path)
    assert (info.value.path, info.value.row, info.value.column) == (str(path), row, column)
    assert expected in str(info.value)


def test_first_offending_row_wins(tmp_path):
    """A later column on an earlier row beats an earlier column on a later row."""
    rows = _replace(3, "0,toa,B,,400,,5,300,400,maybe")  # row 3: bad los (last column)
    rows[2] = "0,bad,B,A,-100,,5,300,400,0"  # row 4: unknown kind (column 2)
    meas, st = _files(tmp_path, rows)
    with pytest.raises(InputError) as info:
        read_log(meas, st)
    assert (info.value.row, info.value.column) == (3, "los")


def test_truth_column_missing(tmp_path):
    header = HEADER.replace(",true_y_m", "")
    rows = [",".join(r.split(",")[:8] + r.split(",")[9:]) for r in GOOD_ROWS]
    meas, st = _files(tmp_path, rows, header)
    with pytest.raises(InputError) as info:
        read_log(meas, st)
    assert (info.value.row, info.value.column) == (1, "true_y_m")
    assert "true_x_m is given but true_y_m is missing" in str(info.value)


@pytest.mark.parametrize(
    "name,content,expected,row",
    [
        ("m.xlsx", b"x", "expected a file ending in .csv or .parquet, found '.xlsx'", None),
        ("m", b"x", "found no extension", None),
        ("m.csv", b"", "the file is empty", 1),
        ("m.csv", b"\xef\xbb\xbf \r\n\r\n", "the file is empty", 1),
        ("m.parquet", b"", "the file is empty", 1),
        ("m.parquet", b"time_s,kind\n1,toa\n", "cannot read it as Parquet", None),
        ("m.csv", b"time_s,kind,station,value\n0,toa,K\xf6ln,1\n", "expected UTF-8 text", 2),
    ],
)
def test_bad_files(tmp_path, name, content, expected, row):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(InputError) as info:
        read_measurements(path)
    assert info.value.path == str(path) and info.value.row == row
    assert expected in str(info.value)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_measurements(tmp_path / "nope.csv")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(InputError, match="is a directory"):
        read_stations(tmp_path / "dir.csv")


def test_unreadable_file(tmp_path, monkeypatch):
    path = tmp_path / "m.csv"
    path.write_text(HEADER)

    def denied(self):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "read_bytes", denied)  # chmod 0 does not stop root
    with pytest.raises(InputError) as info:
        read_measurements(path)
    assert str(info.value) == f"{path}: cannot read the file (Permission denied)"


def test_parquet_rows_are_counted_like_csv(tmp_path):
    path = tmp_path / "m.parquet"
    pd.DataFrame({
        "time_s": [0.0, 1.0, 2.0],
        "kind": ["toa", "toa", "toa"],
        "station": ["A", "A", "A"],
        "value": [1.0, np.inf, 3.0],
    }).to_parquet(path)
    with pytest.raises(InputError) as info:
        read_measurements(path)
    assert (info.value.row, info.value.column) == (3, "value")
    assert "expected a finite number, found 'inf'" in str(info.value)


# --- errors against the truth -------------------------------------------------------------------


def _noise_free_log(rng, num_epochs=40):
    """Random geometry, every kind, values computed independently with math.dist/atan2."""
    stations = pd.DataFrame({
        "station": ["10", "20", "30", "40"],
        "x_m": rng.uniform(-600, 600, 4),
        "y_m": rng.uniform(-600, 600, 4),
    })
    pos = {s: (x, y) for s, x, y in stations[["station", "x_m", "y_m"]].itertuples(index=False)}
    rows = []
    for t in range(num_epochs):
        truth = tuple(rng.uniform(-800, 800, 2))
        serving = str(rng.choice(stations["station"]))
        for s in pos:
            rows.append((t, "toa", s, "", math.dist(truth, pos[s]), *truth))
            angle = math.atan2(truth[1] - pos[s][1], truth[0] - pos[s][0])
            rows.append((t, "aoa", s, "", angle + 2 * math.pi * (t % 3 - 1), *truth))
            if s != serving:
                rows.append((t, "tdoa", s, serving,
                             math.dist(truth, pos[s]) - math.dist(truth, pos[serving]), *truth))
        rows.append((t, "tof", serving, "", 2 * math.dist(truth, pos[serving]), *truth))
        rows.append((t, "rss", serving, "", -70.0, *truth))
    frame = pd.DataFrame(rows, columns=["time_s", "kind", "station", "ref_station", "value",
                                        "true_x_m", "true_y_m"])
    return log_from_frames(frame, stations)


def test_errors_zero_on_noise_free_log(rng):
    log = _noise_free_log(rng)
    errors = errors_from_log(log)
    assert (errors["kind"] != "rss").all()
    assert len(errors) == (log.measurements["kind"] != "rss").sum()
    np.testing.assert_allclose(errors["error_m"], 0.0, atol=1e-9)
    expected = (log.measurements["kind"] != "rss").to_numpy()
    assert errors["source_row"].tolist() == log.measurements["row"][expected].tolist()
    assert list(errors.columns[-3:]) == ["role", "true_value", "error_m"]
    # serving = the station of the epoch's tof, for every kind
    tof = errors[errors["kind"] == "tof"].set_index("time_s")["station"]
    serving = errors["time_s"].map(tof)
    np.testing.assert_array_equal(errors["role"] == "serving", errors["station"] == serving)


def test_errors_hand_computed(tmp_path):
    """The docs' worked example, checked by hand (3-4-5 triangles)."""
    log = read_log(DATA / "example_measurements.csv", DATA / "example_stations.csv")
    e = errors_from_log(log)
    assert e["source_row"].tolist() == [2, 3, 4, 5, 6, 7, 9, 10]  # rss row 8 left out
    assert e["true_value"].iloc[:5].tolist() == [1000.0, 500.0, 400.0, -100.0, -200.0]
    assert e["error_m"].iloc[:4].tolist() == [3.0, 0.5, 12.0, 4.0]
    assert e["error_m"].iloc[4] == pytest.approx(-660e-9 * SPEED_OF_LIGHT + 200.0, abs=1e-9)
    assert e["error_m"].iloc[5] == pytest.approx(0.95 - math.atan2(400, 300), abs=1e-12)
    assert e["role"].tolist() == ["serving", "serving", "neighbour", "neighbour", "neighbour",
                                  "serving", "neighbour", "serving"]  # epoch 1: nearest is S3
    assert e["error_m"].iloc[7] == -1.0


def _mini_log(rows, stations=None):
    stations = stations if stations is not None else pd.DataFrame(
        {"station": ["A", "B", "C"], "x_m": [0.0, 300.0, 0.0], "y_m": [0.0, 0.0, 400.0]})
    frame = pd.DataFrame(rows, columns=["time_s", "kind", "station", "ref_station", "value",
                                        "true_x_m", "true_y_m"])
    return log_from_frames(frame, stations, measurements_name="m.csv")


def test_role_from_tdoa_reference_then_nearest():
    e = errors_from_log(_mini_log([
        (0, "tdoa", "B", "C", 0.0, 290, 10),  # no tof: reference C is serving
        (0, "toa", "C", "", 0.0, 290, 10),
        (0, "toa", "B", "", 0.0, 290, 10),
        (1, "toa", "A", "", 0.0, 290, 10),  # neither: nearest (B) serves
        (1, "toa", "B", "", 0.0, 290, 10),
    ]))
    assert e["role"].tolist() == ["neighbour", "serving", "neighbour", "neighbour", "serving"]


def test_epochs_are_per_device():
    stations = pd.DataFrame({"station": ["A", "B"], "x_m": [0.0, 300.0], "y_m": [0.0, 0.0]})
    frame = pd.DataFrame({
        "time_s": [0.0, 0.0, 0.0, 0.0],
        "kind": ["tof", "toa", "tof", "toa"],
        "station": ["A", "B", "B", "A"],
        "value": [0.0] * 4,
        "ue": ["u1", "u1", "u2", "u2"],
        "true_x_m": [1.0] * 4,
        "true_y_m": [1.0] * 4,
    })
    e = errors_from_log(log_from_frames(frame, stations))
    assert e["role"].tolist() == ["serving", "neighbour", "serving", "neighbour"]


def test_aoa_error_is_wrapped():
    true = math.atan2(400, 300)
    e = errors_from_log(_mini_log([
        (0, "aoa", "A", "", true + 2 * math.pi - 0.1, 300, 400),
        (0, "aoa", "A", "", true - 4 * math.pi + 0.2, 300, 400),
    ]))
    np.testing.assert_allclose(e["error_m"], [-0.1, 0.2], atol=1e-12)
    assert ((e["error_m"] >= -math.pi) & (e["error_m"] < math.pi)).all()


def test_errors_need_truth():
    with pytest.raises(InputError) as info:
        errors_from_log(_mini_log([
            (0, "toa", "A", "", 1.0, 1.0, 1.0),
            (0, "toa", "B", "", 1.0, np.nan, np.nan),
        ]))
    assert (info.value.path, info.value.row, info.value.column) == ("m.csv", 3, "true_x_m")
    assert "no ground truth" in str(info.value)
    with pytest.raises(InputError, match="the log has no ground truth"):
        errors_from_log(_mini_log([(0, "toa", "A", "", 1.0, np.nan, np.nan)]))
    with pytest.raises(InputError, match="rss alone"):
        errors_from_log(_mini_log([(0, "rss", "A", "", -70.0, 1.0, 1.0)]))


def test_two_serving_stations_in_one_epoch():
    with pytest.raises(InputError) as info:
        errors_from_log(_mini_log([
            (0, "tof", "A", "", 1.0, 1.0, 1.0),
            (0, "toa", "B", "", 1.0, 1.0, 1.0),
            (0, "tof", "B", "", 1.0, 1.0, 1.0),
        ]))
    assert (info.value.row, info.value.column) == (4, "station")
    assert "expected one serving station per epoch" in str(info.value)


# --- atomic writing -----------------------------------------------------------------------------


def test_failed_write_keeps_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "out.csv"
    target.write_bytes(b"precious,bytes\n1,2\n")

    class Boom:
        def to_csv(self, path, index):
            Path(path).write_text("half")
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_table(target, Boom())
    assert target.read_bytes() == b"precious,bytes\n1,2\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]
    write_text(target, "new\n")
    assert target.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]


def test_replacing_an_output_closes_the_old_file(tmp_path, monkeypatch):
    """The replaced output is held open across ``os.replace`` and closed on a thread: the new
    content is in place at once and no descriptor is left open."""
    import toapos.io as tio

    target = tmp_path / "out.txt"
    write_text(target, "old\n" * 1000)
    threads, release = [], tio._release
    monkeypatch.setattr(tio, "_release", lambda fd: threads.append(release(fd)))
    fds = (lambda: len(os.listdir("/proc/self/fd"))) if os.path.isdir("/proc/self/fd") else None
    before = fds() if fds else None
    write_text(target, "new\n")
    assert target.read_text() == "new\n" and len(threads) == 1
    assert (threads[0] is not None) == (os.name == "posix")
    if threads[0] is not None:
        threads[0].join(timeout=10)
        assert not threads[0].is_alive()
    assert fds is None or fds() <= before  # the old file's descriptor is closed
    write_text(tmp_path / "fresh.txt", "x")  # nothing to hold for a new output
    assert threads[1] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fresh.txt", "out.txt"]


def test_new_outputs_are_not_private(tmp_path):
    umask = os.umask(0o022)
    try:
        path = write_text(tmp_path / "r.txt", "x")
    finally:
        os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o644


def test_docs_match_the_example_files():
    """docs/field-logs.md shows the example files and their errors.csv verbatim."""
    doc = (Path(__file__).parents[1] / "docs" / "field-logs.md").read_text()
    blocks = re.findall(r"```csv\n(.*?)```", doc, flags=re.S)
    assert (DATA / "example_measurements.csv").read_text() in blocks
    assert (DATA / "example_stations.csv").read_text() in blocks
    log = read_log(DATA / "example_measurements.csv", DATA / "example_stations.csv")
    produced = errors_from_log(log).to_csv(index=False)
    assert produced in blocks


# --- whatever the cells hold: a FieldLog or one InputError line, never another exception ---------

NASTY = ["", " ", "0", "1.0", "nan", "inf", "abc", "TDOA", " C ", "km", "maybe", "a\nb", '"',
         ",", ";", "é", "1,5", "\t", "D"]
PLAUSIBLE = {
    "time_s": ["0", "1", "2.5"],
    "kind": list(KINDS),
    "station": ["A", "B", "C"],
    "ref_station": ["", "A", "B"],
    "value": ["100", "-50.5", "0.3"],
    "unit": ["", "m", "s", "ns", "rad", "dBm"],
    "ue": ["", "0", "u1"],
    "snr_db": ["", "3"],
    "true_x_m": ["", "10", "300"],
    "true_y_m": ["", "10", "400"],
    "los": ["", "true", "0"],
}


@st.composite
def _messy_tables(draw):
    """Mostly plausible tables (so the checks deep inside are reached) with nasty cells."""
    groups = ["ref_station", "unit", "ue", "snr_db", "true_x_m,true_y_m", "los", "extra"]
    optional = ",".join(draw(st.lists(st.sampled_from(groups), unique=True))).split(",")
    optional = [c for c in optional if c]
    header = list(draw(st.permutations(["time_s", "kind", "station", "value", *optional])))
    if draw(st.integers(0, 9)) == 0:
        header[draw(st.integers(0, len(header) - 1))] = draw(st.sampled_from(["", "Kind", "x"]))
    rows = []
    for _ in range(draw(st.integers(0, 6))):
        rows.append([draw(st.sampled_from(PLAUSIBLE.get(c, ["1"]) * 12 + NASTY)) for c in header])
    return header, rows


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(table=_messy_tables())
def test_fuzz_never_crashes(tmp_path, table):
    header, cells = table
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    writer.writerows(cells)
    meas = tmp_path / "fuzz.csv"
    meas.write_text(buffer.getvalue(), encoding="utf-8")
    st_path = tmp_path / "st.csv"
    st_path.write_text(STATIONS)
    try:
        log = read_log(meas, st_path)
    except InputError as err:
        assert "\n" not in str(err) and str(err).startswith(str(meas))
        return
    assert tuple(log.measurements.columns) == MEASUREMENT_COLUMNS
    assert np.isfinite(log.measurements[["time_s", "value"]].to_numpy()).all()
    try:
        errors = errors_from_log(log)
    except InputError as err:
        assert "\n" not in str(err)
        return
    assert np.isfinite(errors["error_m"]).all()


def test_messages_stay_on_one_line(tmp_path):
    meas, st = _files(tmp_path, _replace(3, '0,"to\na",B,,400,,5,300,400,0'))
    with pytest.raises(InputError) as info:
        read_log(meas, st)
    assert str(info.value).endswith("found 'to\\na'") and info.value.row == 3


def test_excel_file_and_overflowing_seconds(tmp_path):
    xlsx = tmp_path / "m.csv"
    xlsx.write_bytes(b"PK\x03\x04\x14\x00\x06\x00\x08\x00\x00\x00!\x00\xb5U")
    with pytest.raises(InputError, match="zip/Excel file"):
        read_measurements(xlsx)
    meas, st = _files(tmp_path, _replace(3, "0,toa,B,,1e305,s,5,300,400,0"))
    with pytest.raises(InputError) as info:
        read_log(meas, st)
    assert (info.value.row, info.value.column) == (3, "value")


def test_tdoa_without_ref_station_column(tmp_path):
    meas, st = _files(tmp_path, ["0,toa,A,400", "0,tdoa,B,-100"], "time_s,kind,station,value\n")
    with pytest.raises(InputError) as info:
        read_log(meas, st)
    assert (info.value.row, info.value.column) == (3, "ref_station")
    assert "the file has no ref_station column" in str(info.value)


def test_utf16_bom_only_is_empty(tmp_path):
    path = tmp_path / "m.csv"
    path.write_bytes(b"\xff\xfe")
    with pytest.raises(InputError, match="the file is empty") as info:
        read_measurements(path)
    assert info.value.row == 1
