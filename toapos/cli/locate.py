"""``toapos locate``: per-epoch snapshot positions of a field log."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    expect_suffix,
    kinds_sigma_options,
    log_inputs,
    parse_kinds,
    parse_sigma,
    say,
    verb,
    write_png,
)


@verb("locate", "per-epoch snapshot positions (WLS, SD, GN, damped GN, ML incl. robust mixtures)")
def add(p: argparse.ArgumentParser) -> None:
    log_inputs(p, "measurements table, .csv or .parquet, or a directory or glob of them")
    p.add_argument("--estimator", default="gn", choices=["wls", "sd", "gn", "dgn", "ml"],
                   help="estimator (default gn: Gauss-Newton on the Gaussian NLS cost)")
    p.add_argument("--error-model", metavar="FIT",
                   help="fit.json error density (grouped by role or kind allowed), or with "
                        "--group-by station a fits.parquet / fit.json with one group per "
                        "station; needs ml")
    p.add_argument("--group-by", choices=["station", "cell"], metavar="station",
                   help="the error model has one density per station (cell is the same): each "
                        "row gets its station's (tof: round trip, tdoa: difference)")
    kinds_sigma_options(p, sigma_help="per-kind error std overriding the defaults toa=10,tof=14,"
                                      "tdoa=14 [m], aoa=0.05 [rad]")
    p.add_argument("--weights", default="thesis", choices=["thesis", "identity", "propagated"],
                   help="WLS weighting [A-3] (default thesis)")
    p.add_argument("--max-iter", type=int, default=None, help="iteration cap (default 50)")
    p.add_argument("--cdf-plot", metavar="PNG",
                   help="also write the error-CDF figure (needs ground truth)")
    common_options(p, out_help="positions table to write, .csv or .parquet", seed=False)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.analysis.locate import locate
    from toapos.analysis.metrics import error_summary
    from toapos.io import read_log, write_table

    out = Path(args.out)
    expect_suffix(out, "--out", ".csv", ".parquet")
    expect_suffix(args.cdf_plot, "--cdf-plot", ".png")
    if args.max_iter is not None and args.max_iter < 1:
        raise InputError(f"--max-iter must be at least 1, got {args.max_iter}")
    kinds = parse_kinds(args.kinds)
    log = read_log(args.measurements, args.stations)
    table = locate(log, estimator=args.estimator, error_model=args.error_model,
                   group_by=args.group_by, kinds=kinds, sigma=parse_sigma(args.sigma),
                   weights=args.weights, max_iter=args.max_iter)
    if args.cdf_plot and "error_m" not in table.columns:
        raise InputError("--cdf-plot needs ground truth (true_x_m, true_y_m) in the log",
                         path=args.measurements)
    missing, rows = table.attrs.pop("unmodelled_stations", ([], 0))
    write_table(out, table)
    if missing:
        shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        say(args, f"no error model for {len(missing)} station(s) ({shown}): their {rows} "
                  "timing row(s) use the Gaussian --sigma")
    n_ok = int(table["converged"].sum())
    failed = table.loc[~table["converged"], "status"].value_counts().to_dict()
    say(args, f"wrote {len(table)} epochs to {out} ({n_ok} positioned"
               + (f"; not positioned: {failed})" if failed else ")"))
    if "error_m" in table.columns:
        errs = table.loc[table["converged"], "error_m"].to_numpy()
        if errs.size:
            s = error_summary(errs)
            say(args, f"{args.estimator}: RMSE {s['rmse_m']:.2f} m, 67 % {s['p67_m']:.2f} m, "
                       f"90 % {s['p90_m']:.2f} m, 95 % {s['p95_m']:.2f} m over {s['n']} epochs")
            if args.cdf_plot:
                from toapos.analysis.plots import error_cdf_figure  # matplotlib only when asked

                write_png(args, error_cdf_figure({args.estimator: errs}), args.cdf_plot)
    return 0


add.run = run
