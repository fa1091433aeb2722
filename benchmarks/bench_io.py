"""Reading + validating field logs and the ``errors`` pipeline, against plain pandas reads.

On a synthetic drive-test/MDT log of 1,000,000 measurement rows (``benchmarks/_synthetic.py``:
57 cells, tof/toa/tdoa/aoa/rss per report, 11 columns; realistic) and on the same log written the
way spreadsheets export it (semicolons, a byte-order mark, CRLF, upper-case kinds, padded cells,
TDOAs in nanoseconds: the messy case), in CSV and Parquet:

* ``read_measurements`` / ``read_log`` (every rule of docs/field-logs.md checked) against
  ``pandas.read_csv`` / ``pandas.read_parquet`` of the same file (no checks): target <= 5x;
* the ``errors`` pipeline (``read_log`` + ``errors_from_log`` + ``write_table``) against the
  pandas CSV read: target <= 5x, with a Parquet and a CSV output, from the CSV and the Parquet
  log; and the whole verb, ``toapos errors MEAS --stations ST --out OUT --quiet`` in this
  process (``toapos.cli.main``), once per input and output;
* peak memory is not measured here (it needs a fresh process per case; docs/field-logs.md gives
  the figures).

Times are wall-clock best-of-N in one process, both sides alike and **interleaved**: every round
runs the pandas reference and then each measured step once, so a burst of load on the shared
machine hits both sides (measured one after the other, a reference read at a busy moment made a
ratio look 1.7x better).  N = 7 for the reads (the pandas Parquet reference takes 0.05-0.1 s on
two threads: best-of-3 windows of the same 15 pairs of reads gave 3.5x-4.9x), 5 for the
``errors`` steps and 3 for the whole verb.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from benchmarks._common import write_result


def _best(fns: dict, repeats: int) -> dict[str, float]:
    """Best wall time of each of ``fns`` over ``repeats`` rounds, each round running every one
    once in order (the reference first)."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def _messy(frame):
    """The log as a spreadsheet exports it: upper-case kinds, padded ids, TDOAs in ns."""
    from toapos.constants import SPEED_OF_LIGHT

    out = frame.copy()
    tdoa = (out["kind"] == "tdoa").to_numpy()
    out["value"] = out["value"].astype(object)
    out.loc[tdoa, "value"] = (out.loc[tdoa, "value"].astype(float) / SPEED_OF_LIGHT * 1e9)
    out["unit"] = out["unit"].astype(object)
    out.loc[tdoa, "unit"] = "ns"
    out["kind"] = out["kind"].str.upper()
    out["station"] = " " + out["station"] + " "
    out["los"] = out["los"].map({True: "yes", False: "no"})
    return out


def main(quick: bool = False) -> dict:
    import pandas as pd

    from benchmarks._synthetic import field_log
    from toapos.cli import main as main_cli
    from toapos.io import errors_from_log, read_log, read_measurements, write_table

    n = 20_000 if quick else 1_000_000
    repeats = 2 if quick else 5
    read_repeats = 2 if quick else 7
    cli_repeats = 2 if quick else 3
    frame, stations = field_log(n, seed=0)
    results: dict = {"num_rows": len(frame), "num_columns": frame.shape[1], "cases": {}}
    with tempfile.TemporaryDirectory(prefix="toapos-bench-io-") as tmp:
        tmp = Path(tmp)
        st = tmp / "stations.csv"
        stations.to_csv(st, index=False)
        files = {
            "clean_csv": tmp / "clean.csv",
            "clean_parquet": tmp / "clean.parquet",
            "messy_csv": tmp / "messy.csv",
        }
        frame.to_csv(files["clean_csv"], index=False)
        frame.to_parquet(files["clean_parquet"], index=False)
        messy = _messy(frame)
        text = messy.to_csv(index=False, sep=";", lineterminator="\r\n")
        files["messy_csv"].write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
        for name, path in files.items():
            csv = path.suffix == ".csv"
            sep = ";" if name.startswith("messy") else ","

            def plain(path=path, csv=csv, sep=sep):
                return pd.read_csv(path, sep=sep) if csv else pd.read_parquet(path)

            t = _best({"pandas": plain,
                       "read": lambda path=path: read_measurements(path),
                       "log": lambda path=path: read_log(path, st)}, read_repeats)
            case = {"file_mb": path.stat().st_size / 2**20, "pandas_read_s": t["pandas"],
                    "read_measurements_s": t["read"], "read_log_s": t["log"],
                    "read_over_pandas": t["read"] / t["pandas"],
                    "read_log_over_pandas": t["log"] / t["pandas"]}
            if name != "messy_csv":
                log = read_log(path, st)
                errors = errors_from_log(log)
                # each errors step beside the reference of the target: a pandas CSV read
                steps = {"pandas_csv": lambda: pd.read_csv(files["clean_csv"]),
                         "log": lambda path=path: read_log(path, st),
                         "errors": lambda log=log: errors_from_log(log)}
                for ext in ("parquet", "csv"):
                    steps[ext] = lambda ext=ext, errors=errors: write_table(
                        tmp / f"errors.{ext}", errors)
                t = _best(steps, repeats)
                case["pandas_csv_read_s"] = t["pandas_csv"]
                case["errors_from_log_s"] = t["errors"]
                for ext in ("parquet", "csv"):
                    total = t["log"] + t["errors"] + t[ext]
                    case[f"write_{ext}_s"] = t[ext]
                    case[f"errors_to_{ext}_s"] = total
                    case[f"errors_to_{ext}_over_pandas_csv"] = total / t["pandas_csv"]
                verbs = {"pandas_csv": lambda: pd.read_csv(files["clean_csv"])}
                for ext in ("parquet", "csv"):
                    argv = ["errors", str(path), "--stations", str(st), "--out",
                            str(tmp / f"cli_errors.{ext}"), "--quiet"]
                    verbs[ext] = lambda argv=argv: main_cli(argv)
                t = _best(verbs, cli_repeats)
                case["cli_pandas_csv_read_s"] = t["pandas_csv"]
                for ext in ("parquet", "csv"):
                    case[f"cli_errors_to_{ext}_s"] = t[ext]
                    case[f"cli_errors_to_{ext}_over_pandas_csv"] = t[ext] / t["pandas_csv"]
            results["cases"][name] = case
    summary = {
        "read_csv_over_pandas": results["cases"]["clean_csv"]["read_log_over_pandas"],
        "read_parquet_over_pandas": results["cases"]["clean_parquet"]["read_log_over_pandas"],
        "read_messy_csv_over_pandas": results["cases"]["messy_csv"]["read_log_over_pandas"],
        "errors_csv_to_parquet_over_pandas_csv":
            results["cases"]["clean_csv"]["errors_to_parquet_over_pandas_csv"],
        "errors_csv_to_csv_over_pandas_csv":
            results["cases"]["clean_csv"]["errors_to_csv_over_pandas_csv"],
        "errors_parquet_to_parquet_over_pandas_csv":
            results["cases"]["clean_parquet"]["errors_to_parquet_over_pandas_csv"],
        "errors_parquet_to_csv_over_pandas_csv":
            results["cases"]["clean_parquet"]["errors_to_csv_over_pandas_csv"],
        "cli_errors_over_pandas_csv": {
            f"{name}_to_{ext}": results["cases"][name][f"cli_errors_to_{ext}_over_pandas_csv"]
            for name in ("clean_csv", "clean_parquet") for ext in ("parquet", "csv")},
        "targets": "read <= 5x pandas; errors <= 5x a pandas CSV read",
    }
    results["summary"] = summary
    write_result("io", results)
    return summary
