"""The fast table writers and the vectorised errors table (toapos.io; docs/field-logs.md).

Oracles: ``DataFrame.to_csv`` (the text the CSV writer promises), Python's ``repr`` for every
float cell, ``DataFrame.to_parquet``, ``groupby(...).ngroup()`` for the epochs, and a row-by-row
Python computation of the errors table.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import toapos.io as tio
from toapos.io import errors_from_log, log_from_frames, read_log, write_table

DATA = Path(__file__).parent / "data"


def _nasty_floats(rng: np.random.Generator, n: int) -> np.ndarray:
    """Floats of every magnitude and digit count, with the boundaries of each formatting rule."""
    x = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-9, 19, n)
    short = np.array([round(v, int(d)) for v, d in zip(x, rng.integers(-3, 8, n), strict=True)])
    special = [0.0, -0.0, np.nan, np.inf, -np.inf, 1e-4, -1e-4, 9.999999999999999e-05, 1e-5,
               1e-6, 1e-7, 1e10, -1e10, 9999999999.999998, 1e10 + 0.5, 1e16, 1e16 - 2, 2.0**53,
               2.0**53 - 1, -(2.0**53) + 1, 2.0**53 + 2, 1e15, 123456789012.0, 0.1, 0.5, 3.0,
               -7.0, 5e-324, 1.7976931348623157e308, 1700000000.0, 1.7e12 + 0.25]
    return np.concatenate([x, short, np.round(x), special])


def _expected(x: np.ndarray) -> list[str]:
    return ["" if math.isnan(v) else repr(float(v)) for v in x]


def test_float_text_is_repr():
    x = _nasty_floats(np.random.default_rng(0), 20_000)
    assert tio._float_text(x).to_pylist() == _expected(x)


@pytest.mark.parametrize("kind", ["plain", "whole", "nan", "odd", "empty"])
def test_float_text_of_one_kind_of_cell(kind):
    x = {"plain": np.array([0.25, -3.5, 893.895]), "whole": np.array([0.0, 18.0, -2.0**52]),
         "nan": np.full(3, np.nan), "odd": np.array([1e-9, -0.0, np.inf]),
         "empty": np.zeros(0)}[kind]
    assert tio._float_text(x).to_pylist() == _expected(x)


def _repeating(rng: np.random.Generator, how: str) -> np.ndarray:
    values = np.concatenate([_nasty_floats(rng, 300), [0.0, -0.0, 0.0, np.nan, np.nan, -0.0]])
    if how == "long runs":  # a truth position on every row of its epoch
        return np.repeat(values, rng.integers(1, 30, values.size))
    if how == "short runs":
        return np.repeat(values, rng.integers(1, 3, values.size))
    return rng.choice(values[:40], 5_000)  # few distinct values, in no order (SNRs)


@pytest.mark.parametrize(("how", "formatted"), [("long runs", "runs"), ("short runs", "runs"),
                                                 ("few distinct", "distinct")])
def test_float_text_formats_each_repeated_value_once(monkeypatch, how, formatted):
    x = _repeating(np.random.default_rng(5), how)
    sizes = []
    cells = tio._float_cells
    monkeypatch.setattr(tio, "_float_cells", lambda v: sizes.append(len(v)) or cells(v))
    assert tio._float_text(x).to_pylist() == _expected(x)
    bits = x.view(np.int64)
    expected = (int((bits[1:] != bits[:-1]).sum()) + 1 if formatted == "runs"
                else len(np.unique(bits)))
    assert sizes == [expected] and expected < 0.8 * len(x)


def _mixed_frame(rng: np.random.Generator, n: int) -> pd.DataFrame:
    x = _nasty_floats(rng, n)
    x = x[rng.permutation(x.size)[:n]]
    flags = pd.array(rng.integers(0, 3, n), dtype="Int64").map({0: False, 1: True, 2: pd.NA})
    counts = pd.array(rng.integers(-5, 10**12, n), dtype="Int64")
    counts[rng.random(n) < 0.1] = pd.NA
    words = np.array(["toa", "tdoa", "", "ué-7", "C00014-2"], dtype=object)
    return pd.DataFrame({
        "x": x,
        "whole_mostly": np.where(rng.random(n) < 0.9, rng.integers(-100, 100, n).astype(float),
                                 rng.normal(size=n)),
        "with_nan": np.where(rng.random(n) < 0.3, np.nan, rng.normal(size=n) * 1e3),
        "flag": pd.array(flags, dtype="boolean"),
        "plain_bool": rng.random(n) < 0.5,
        "row": np.arange(n, dtype=np.int64) + 2,
        "count": counts,
        "text": pd.array(words[rng.integers(0, 5, n)], dtype="str"),
        "objects": words[rng.integers(0, 5, n)],
        "category": pd.Categorical(words[rng.integers(0, 5, n)]),
    })


def test_csv_writer_equals_to_csv(tmp_path, monkeypatch):
    """The pyarrow path writes byte for byte what ``DataFrame.to_csv`` writes, across blocks."""
    monkeypatch.setattr(tio, "_CSV_BLOCK_ROWS", 97)  # many blocks, the last one partial
    frame = _mixed_frame(np.random.default_rng(1), 1_000)
    target = tmp_path / "t.csv"
    assert tio._write_csv_arrow(frame, target)  # the fast path, not the pandas fallback
    assert target.read_text(encoding="utf-8") == frame.to_csv(index=False)
    write_table(tmp_path / "w.csv", frame)
    assert (tmp_path / "w.csv").read_bytes() == target.read_bytes()
    back = pd.read_csv(target, keep_default_na=False, na_values=[""])
    for column in ("x", "whole_mostly", "with_nan"):  # floats round-trip exactly
        np.testing.assert_array_equal(back[column].to_numpy(dtype=float),
                                      frame[column].to_numpy())


def test_csv_writer_falls_back_to_pandas_after_blocks_were_written(tmp_path, monkeypatch):
    """A cell that needs quoting in a late block: pandas rewrites the whole (temporary) file."""
    monkeypatch.setattr(tio, "_CSV_BLOCK_ROWS", 10)
    frame = _mixed_frame(np.random.default_rng(2), 100)
    frame["objects"] = frame["objects"].astype(object)
    frame.loc[95, "objects"] = 'a, "quoted" cell'
    assert not tio._write_csv_arrow(frame, tmp_path / "t.csv")
    write_table(tmp_path / "w.csv", frame)
    assert (tmp_path / "w.csv").read_text(encoding="utf-8") == frame.to_csv(index=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "w.csv"]


def test_errors_csv_equals_to_csv_and_parquet_equals_to_parquet(tmp_path):
    log = read_log(DATA / "example_measurements.csv", DATA / "example_stations.csv")
    errors = errors_from_log(log)
    write_table(tmp_path / "e.csv", errors)
    assert (tmp_path / "e.csv").read_text(encoding="utf-8") == errors.to_csv(index=False)
    write_table(tmp_path / "e.parquet", errors)
    errors.to_parquet(tmp_path / "pandas.parquet", index=False)
    import pyarrow.parquet as pq

    ours, theirs = pq.read_table(tmp_path / "e.parquet"), pq.read_table(tmp_path / "pandas.parquet")
    assert ours.equals(theirs) and ours.schema.metadata == theirs.schema.metadata
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "e.parquet"), errors,
                                  check_exact=True)


def test_epochs_equal_groupby_ngroup():
    rng = np.random.default_rng(3)
    n = 2_000
    m = pd.DataFrame({"ue": pd.array(rng.choice(["a", "b", "c", "ue-10"], n), dtype="str"),
                      "time_s": rng.choice([0.0, -0.0, 1.0, 2.5, 1e9, 3.0], n)})
    np.testing.assert_array_equal(tio._epochs(m),
                                  m.groupby(["ue", "time_s"], sort=False).ngroup().to_numpy())


def _random_log(rng: np.random.Generator, num_epochs: int):
    stations = pd.DataFrame({"station": [f"S{i}" for i in range(6)],
                             "x_m": rng.uniform(-1e3, 1e3, 6), "y_m": rng.uniform(-1e3, 1e3, 6)})
    rows = []
    for e in range(num_epochs):
        ue, t = f"ue{e % 3}", float(e // 3)
        x, y = rng.uniform(-1.5e3, 1.5e3, 2)
        serving = f"S{rng.integers(6)}"
        has_tof, has_tdoa = rng.random() < 0.5, rng.random() < 0.5
        ref = serving if has_tof or rng.random() < 0.7 else f"S{rng.integers(6)}"
        if has_tof:
            rows.append((t, "tof", serving, "", rng.uniform(0, 3e3), ue, x, y))
        for _ in range(rng.integers(0, 3)):
            rows.append((t, "toa", f"S{rng.integers(6)}", "", rng.uniform(0, 3e3), ue, x, y))
        if has_tdoa:
            for j in rng.choice([s for s in stations["station"] if s != ref], 2, replace=False):
                rows.append((t, "tdoa", j, ref, rng.uniform(-1e3, 1e3), ue, x, y))
        rows.append((t, "aoa", f"S{rng.integers(6)}", "", rng.uniform(-4, 4), ue, x, y))
        rows.append((t, "rss", f"S{rng.integers(6)}", "", -80.0, ue, x, y))
    m = pd.DataFrame(rows, columns=["time_s", "kind", "station", "ref_station", "value", "ue",
                                    "true_x_m", "true_y_m"])
    return m, stations


def _errors_row_by_row(m: pd.DataFrame, stations: pd.DataFrame) -> pd.DataFrame:
    """docs/field-logs.md "Errors table", one row at a time."""
    pos = {s: (x, y) for s, x, y in stations[["station", "x_m", "y_m"]].itertuples(index=False)}
    serving = {}
    for r in m.itertuples():
        key = (r.ue, r.time_s)
        if r.kind == "tof":
            serving[key] = ("tof", r.station)
        elif r.kind == "tdoa" and serving.get(key, ("",))[0] != "tof":
            serving.setdefault(key, ("tdoa", r.ref_station))
    out = []
    for i, r in enumerate(m.itertuples()):
        if r.kind == "rss":
            continue
        key = (r.ue, r.time_s)
        if key not in serving:
            first = m[(m["ue"] == r.ue) & (m["time_s"] == r.time_s)].iloc[0]
            d = [math.hypot(first.true_x_m - x, first.true_y_m - y) for x, y in pos.values()]
            serving[key] = ("nearest", list(pos)[int(np.argmin(d))])
        sx, sy = pos[r.station]
        dist = math.hypot(r.true_x_m - sx, r.true_y_m - sy)
        if r.kind == "toa":
            true = dist
        elif r.kind == "tof":
            true = 2.0 * dist
        elif r.kind == "tdoa":
            rx, ry = pos[r.ref_station]
            true = dist - math.hypot(r.true_x_m - rx, r.true_y_m - ry)
        else:
            true = math.atan2(r.true_y_m - sy, r.true_x_m - sx)
        err = r.value - true
        if r.kind == "aoa":
            err = (err + math.pi) % (2 * math.pi) - math.pi
        role = "serving" if r.station == serving[key][1] else "neighbour"
        out.append((i + 2, role, true, err))
    return pd.DataFrame(out, columns=["source_row", "role", "true_value", "error_m"])


def test_errors_equal_a_row_by_row_computation():
    m, stations = _random_log(np.random.default_rng(4), 120)
    got = errors_from_log(log_from_frames(m, stations))
    want = _errors_row_by_row(m, stations)
    np.testing.assert_array_equal(got["source_row"].to_numpy(), want["source_row"].to_numpy())
    assert got["role"].tolist() == want["role"].tolist()
    np.testing.assert_allclose(got["true_value"], want["true_value"], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(got["error_m"], want["error_m"], rtol=1e-12, atol=1e-9)
    assert (got["role"] == "serving").any() and (got["role"] == "neighbour").any()
