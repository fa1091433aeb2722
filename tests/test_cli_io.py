"""``toapos errors`` through the real entry point: outputs, summary, bad input -> one line + 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from toapos.cli import main
from toapos.io import read_log

DATA = Path(__file__).parent / "data"
MEAS = DATA / "example_measurements.csv"
STATIONS = DATA / "example_stations.csv"
TOAPOS = Path(sys.executable).parent / "toapos"


def _run(capsys, *argv):
    status = main(["errors", *map(str, argv)])
    out, err = capsys.readouterr()
    return status, out, err


def test_errors_writes_csv_and_summary(tmp_path, capsys):
    out = tmp_path / "sub" / "errors.csv"
    status, stdout, stderr = _run(capsys, MEAS, "--stations", STATIONS, "--out", out)
    assert status == 0 and stdout == ""
    table = pd.read_csv(out, keep_default_na=False)
    assert len(table) == 8
    assert list(table.columns[-3:]) == ["role", "true_value", "error_m"]
    assert "wrote 8 errors" in stderr and "1 rss row skipped" in stderr
    assert "serving" in stderr and "neighbour" in stderr
    assert sorted(p.name for p in out.parent.iterdir()) == ["errors.csv"]


def test_errors_parquet_and_quiet(tmp_path, capsys):
    out = tmp_path / "errors.parquet"
    status, _, stderr = _run(capsys, MEAS, "--stations", STATIONS, "--out", out, "--quiet")
    assert status == 0 and stderr == ""
    table = pd.read_parquet(out)
    assert table["error_m"].iloc[0] == 3.0
    assert table["role"].tolist()[:2] == ["serving", "serving"]


def _bad_pair(tmp_path, meas_text=None, stations_text=None):
    meas = tmp_path / "meas.csv"
    st = tmp_path / "st.csv"
    meas.write_text(meas_text if meas_text is not None else MEAS.read_text())
    st.write_text(stations_text if stations_text is not None else STATIONS.read_text())
    return meas, st


GOOD = MEAS.read_text()

CASES = [
    # (id, measurements text, stations text, file, row, column, expectation)
    ("unknown kind", GOOD.replace("0,toa,S2,", "0,TOAx,S2,"), None, "meas.csv", 4, "kind",
     "expected one of toa, tof, tdoa, aoa, rss"),
    ("value text", GOOD.replace("412.0", "4l2"), None, "meas.csv", 4, "value",
     "expected a finite number, found '4l2'"),
    ("tdoa no ref", GOOD.replace("0,tdoa,S2,S1,", "0,tdoa,S2,,"), None, "meas.csv", 5,
     "ref_station", "needs the id of its reference station"),
    ("unknown station", GOOD.replace("1,toa,S3,", "1,toa,S4,"), None, "meas.csv", 10, "station",
     "station 'S4' is not in the stations table"),
    ("missing column", GOOD.replace("time_s,", "time,", 1), None, "meas.csv", 1, "time_s",
     "missing required column"),
    ("duplicate station", None, STATIONS.read_text() + "S2,1,1,x\n", "st.csv", 5, "station",
     "appears again (first on row 3)"),
    ("half truth", GOOD.replace("1,toa,S3,,309.0,,,310,400,", "1,toa,S3,,309.0,,,310,,"), None,
     "meas.csv", 10, "true_y_m", "expected both truth coordinates or neither"),
    ("no truth for errors", GOOD.replace("1,toa,S1,,507.0,,,310,400,", "1,toa,S1,,507.0,,,,,"),
     None, "meas.csv", 9, "true_x_m", "this row has no ground truth"),
    ("bad unit", GOOD.replace("-660,ns", "-660,us"), None, "meas.csv", 6, "unit",
     "expected an empty cell or 'm', 's' or 'ns'"),
    ("header only", GOOD.splitlines(keepends=True)[0], None, "meas.csv", 2, None,
     "no data rows"),
    ("empty stations", None, "", "st.csv", 1, None, "the file is empty"),
]


@pytest.mark.parametrize(
    "meas_text,stations_text,name,row,column,expected",
    [c[1:] for c in CASES],
    ids=[c[0] for c in CASES],
)
def test_bad_input_exits_2_and_keeps_old_output(
    tmp_path, capsys, meas_text, stations_text, name, row, column, expected
):
    meas, st = _bad_pair(tmp_path, meas_text, stations_text)
    out = tmp_path / "out" / "errors.csv"
    out.parent.mkdir()
    out.write_bytes(b"earlier,result\n1,2\n")
    status, stdout, stderr = _run(capsys, meas, "--stations", st, "--out", out)
    assert status == 2 and stdout == ""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    where = f"{tmp_path / name}, row {row}" + (f", column '{column}'" if column else "")
    assert lines[0].startswith(f"toapos errors: error: {where}: ")
    assert expected in lines[0]
    assert "Traceback" not in stderr
    assert out.read_bytes() == b"earlier,result\n1,2\n"
    assert [p.name for p in out.parent.iterdir()] == ["errors.csv"]


@pytest.mark.parametrize(
    "meas,expected",
    [("missing.csv", "missing.csv: no such file"),
     (DATA / "nope.xlsx", "expected a file ending in .csv or .parquet, found '.xlsx'")],
)
def test_bad_files(tmp_path, capsys, meas, expected):
    status, _, err = _run(capsys, meas, "--stations", STATIONS, "--out", tmp_path / "e.csv")
    assert status == 2 and expected in err and len(err.splitlines()) == 1
    assert not (tmp_path / "e.csv").exists()


def test_unknown_option_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["errors", str(MEAS), "--stations", str(STATIONS), "--out", str(tmp_path / "e.csv"),
              "--bogus"])
    _, err = capsys.readouterr()
    assert info.value.code == 2 and "unrecognized arguments: --bogus" in err
    assert "Traceback" not in err


def test_out_extension_and_out_equal_input(tmp_path, capsys):
    status, _, err = _run(capsys, MEAS, "--stations", STATIONS, "--out", tmp_path / "e.xlsx")
    assert status == 2 and "expected an --out file ending in .csv or .parquet" in err
    meas, st = _bad_pair(tmp_path)
    before = meas.read_bytes()
    status, _, err = _run(capsys, meas, "--stations", st, "--out", meas)
    assert status == 2 and "--out is an input file" in err
    assert meas.read_bytes() == before


def test_errors_output_reads_back_as_a_log(tmp_path, capsys):
    """errors.csv keeps the measurement columns: read_log accepts it (extra columns dropped)."""
    out = tmp_path / "errors.csv"
    assert _run(capsys, MEAS, "--stations", STATIONS, "--out", out)[0] == 0
    log = read_log(out, STATIONS)
    assert len(log.measurements) == 8


def test_subprocess_bad_input_no_traceback(tmp_path):
    """The installed console script: one line on stderr, exit status 2, output untouched."""
    meas, st = _bad_pair(tmp_path, GOOD.replace("0,tdoa,S3,S1,-660", "0,tdoa,S3,S1,inf"))
    out = tmp_path / "errors.csv"
    out.write_text("keep me\n")
    proc = subprocess.run(
        [str(TOAPOS), "errors", str(meas), "--stations", str(st), "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"toapos errors: error: {meas}, row 6, column 'value': expected a finite number, "
        "found 'inf'"
    ]
    assert out.read_text() == "keep me\n"
    missing = subprocess.run(
        [str(TOAPOS), "errors", str(tmp_path / "gone.parquet"), "--stations", str(st), "--out",
         str(out)], capture_output=True, text=True, timeout=120,
    )
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert missing.stderr.strip() == (
        f"toapos errors: error: {tmp_path / 'gone.parquet'}: no such file")


@pytest.mark.parametrize("where", ["under_a_file", "a_directory"])
def test_unwritable_out_is_one_line(tmp_path, capsys, where):
    blocker = tmp_path / "blocker.csv"
    if where == "under_a_file":
        blocker.write_text("x\n")
        out = blocker / "errors.csv"
    else:
        blocker.mkdir()
        out = blocker
    status, _, err = _run(capsys, MEAS, "--stations", STATIONS, "--out", out)
    assert status == 2 and "cannot write the output here" in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker.csv"]
    if where == "a_directory":
        assert list(blocker.iterdir()) == []


def _log_dir(tmp_path):
    """The example log split over a CSV and a Parquet file of one directory."""
    frame = pd.read_csv(MEAS, dtype=str, keep_default_na=False)
    d = tmp_path / "log"
    d.mkdir()
    frame.iloc[:4].to_csv(d / "a.csv", index=False)
    frame.iloc[4:].to_parquet(d / "b.parquet")
    return d


def test_errors_on_a_directory(tmp_path, capsys):
    d = _log_dir(tmp_path)
    out = tmp_path / "errors.csv"
    status, _, stderr = _run(capsys, d, "--stations", STATIONS, "--out", out)
    assert status == 0, stderr
    table = pd.read_csv(out, keep_default_na=False)
    assert table["source_row"].tolist() == [2, 3, 4, 5, 2, 3, 5, 6]  # b's row 4 is the rss
    assert table["source_file"].tolist() == [str(d / "a.csv")] * 4 + [str(d / "b.parquet")] * 4
    # the same errors as from the single file
    single = tmp_path / "single.csv"
    assert _run(capsys, MEAS, "--stations", STATIONS, "--out", single)[0] == 0
    pd.testing.assert_series_equal(table["error_m"], pd.read_csv(single)["error_m"])


def test_directory_bad_input_is_one_line(tmp_path, capsys):
    d = _log_dir(tmp_path)
    out = tmp_path / "errors.csv"
    out.write_text("earlier\n")
    inside = d / "errors.csv"
    status, _, err = _run(capsys, d, "--stations", STATIONS, "--out", inside)
    assert status == 2 and "--out is inside an input directory" in err and not inside.exists()
    status, _, err = _run(capsys, str(d / "*"), "--stations", STATIONS, "--out", d / "e.csv")
    assert status == 2 and "--out matches an input pattern" in err
    frame = pd.read_parquet(d / "b.parquet").reset_index(drop=True)
    frame.loc[2, "value"] = "4l2"  # spreadsheet row 4 of b.parquet
    frame.to_parquet(d / "b.parquet")
    status, _, err = _run(capsys, d, "--stations", STATIONS, "--out", out)
    assert status == 2 and len(err.splitlines()) == 1
    assert err.startswith(f"toapos errors: error: {d / 'b.parquet'}, row 4, column 'value': "
                          "expected a finite number, found '4l2'")
    frame.drop(columns=["snr_db"]).to_parquet(d / "b.parquet")
    status, _, err = _run(capsys, d, "--stations", STATIONS, "--out", out)
    assert status == 2 and "the columns differ from those of" in err and "missing snr_db" in err
    assert out.read_text() == "earlier\n"


def test_fit_and_locate_read_directories(tmp_path, capsys):
    d = _log_dir(tmp_path)
    errors = tmp_path / "errors_dir"
    errors.mkdir()
    assert _run(capsys, d, "--stations", STATIONS, "--out", errors / "e.parquet")[0] == 0
    fit = tmp_path / "fit.json"
    assert main(["fit", str(errors), "--columns", "error_m", "--components", "1", "--out",
                 str(fit), "--quiet"]) == 0
    positions = tmp_path / "positions.csv"
    assert main(["locate", str(d), "--stations", str(STATIONS), "--out", str(positions),
                 "--quiet"]) == 0
    assert len(pd.read_csv(positions)) == 2


def test_errors_where_filters_by_value_and_kind(tmp_path, capsys):
    out = tmp_path / "errors.csv"
    status, _, stderr = _run(capsys, MEAS, "--stations", STATIONS, "--out", out)
    every = pd.read_csv(out, keep_default_na=False)
    bound = float(every["error_m"].abs().median())
    status, _, stderr = _run(capsys, MEAS, "--stations", STATIONS, "--where", "kind=toa",
                             "--where", f"abs(error_m)<{bound}", "--out", out)
    kept = pd.read_csv(out, keep_default_na=False)
    want = every[(every["kind"] == "toa") & (every["error_m"].abs() < bound)]
    assert status == 0 and len(kept) == len(want) > 0
    assert f"--where kept {len(want)} of {len(every)} errors" in stderr
    for bad, needle in (("abs(kind)=toa", "abs() needs"), ("error_m<x", "expected a number"),
                        ("error_m~3", "expected COL=V1"), ("nope>1", "no such column"),
                        ("error_m>1e99", "no error satisfies")):
        status, _, stderr = _run(capsys, MEAS, "--stations", STATIONS, "--where", bad,
                                 "--out", out)
        assert status == 2 and needle in stderr and len(stderr.strip().splitlines()) == 1
    assert len(pd.read_csv(out, keep_default_na=False)) == len(want)  # kept the earlier output
