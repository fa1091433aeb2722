"""``toapos errors``: per-measurement errors against the ground truth of a field log."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    common_options,
    expect_not_an_input,
    expect_suffix,
    say,
    verb,
)
from toapos.io import WHERE_HELP


@verb("errors", "per-measurement errors against the ground truth (measured minus geometric value)")
def add(p: argparse.ArgumentParser) -> None:
    p.add_argument("measurements", metavar="MEAS",
                   help="measurements table, .csv or .parquet, or a directory or glob of them "
                        "(field-log v1, docs/field-logs.md)")
    p.add_argument("--stations", required=True, metavar="ST",
                   help="stations table, .csv or .parquet (or a directory/glob)")
    p.add_argument("--where", action="append", metavar="COND",
                   help=WHERE_HELP + "; applied to the errors table (measurement columns, "
                        "role, true_value, error_m) before it is written")
    common_options(p, out_help="errors table to write, .csv or .parquet (written atomically)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.io import (
        InputError,
        errors_from_log,
        read_log,
        summarize_errors,
        where_mask,
        write_table,
    )

    out = Path(args.out)
    expect_suffix(out, "--out", ".csv", ".parquet")
    expect_not_an_input(out, args.measurements, args.stations)
    log = read_log(args.measurements, args.stations)
    errors = errors_from_log(log)
    skipped = len(log.measurements) - len(errors)  # errors_from_log leaves out the rss rows only
    if args.where:
        keep = where_mask(errors, args.where)
        if not keep.any():
            raise InputError(f"--where: no error satisfies {' and '.join(args.where)}")
        say(args, f"--where kept {int(keep.sum()):,} of {len(errors):,} errors")
        errors = errors[keep].reset_index(drop=True)
    write_table(out, errors)
    note = (f" ({skipped} rss row{'s' if skipped != 1 else ''} skipped: no geometric value "
            "without a path-loss model)")
    say(args, f"wrote {len(errors)} errors to {out}" + (note if skipped else ""))
    if not args.quiet:  # nobody reads the summary under --quiet: no need to compute it
        summary = summarize_errors(errors)
        say(args, "error_m per role and kind [m; rad for aoa]:\n"
            + summary.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return 0


add.run = run
