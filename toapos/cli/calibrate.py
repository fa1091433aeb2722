"""``toapos calibrate``: error mixtures from a field log without ground truth (fit.json)."""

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
)


@verb("calibrate", "fit error mixtures from a log without ground truth (self-calibration: "
                   "robust ML positions and mixture fits alternated)")
def add(p: argparse.ArgumentParser) -> None:
    log_inputs(p, "measurements table, .csv or .parquet (truth columns, if any, are ignored)")
    p.add_argument("--components", required=True, type=int, metavar="K",
                   help="Gaussian components per group")
    p.add_argument("--group-by", choices=["role", "kind"], default=None,
                   help="one density per role (serving/neighbour toa rows) or per kind "
                        "(default: one density of the toa rows)")
    kinds_sigma_options(p, sigma_help="per-kind std of the first (Gaussian) round, overriding "
                                      "toa=10,tof=14,tdoa=14 [m], aoa=0.05 [rad]")
    p.add_argument("--max-rounds", type=int, default=10,
                   help="most position/density rounds (default 10)")
    p.add_argument("--tol", type=float, default=1e-3,
                   help="stop when the objective improves by less than this [nats per row] "
                        "(default 1e-3)")
    common_options(p, out_help="fit.json to write (read by locate/track --error-model)")


def run(args: argparse.Namespace) -> int:
    import math

    from toapos.analysis.calibrate import calibrate
    from toapos.io import read_log, write_json

    expect_suffix(args.out, "--out", ".json")
    if args.components < 1:
        raise InputError(f"--components: expected a positive integer, found {args.components}")
    if args.max_rounds < 1:
        raise InputError(f"--max-rounds: expected a positive integer, found {args.max_rounds}")
    if not (math.isfinite(args.tol) and args.tol >= 0):
        raise InputError(f"--tol: expected a non-negative number, found {args.tol}")
    kinds = parse_kinds(args.kinds)
    log = read_log(args.measurements, args.stations)

    def report(r, obj):
        say(args, f"round {r}: objective {obj:.4f} nats per row")

    try:
        cal = calibrate(log, num_components=args.components, group_by=args.group_by,
                        kinds=kinds, sigma=parse_sigma(args.sigma), seed=args.seed,
                        max_rounds=args.max_rounds, tol=args.tol, progress=report)
    except InputError as err:
        if err.path is not None:
            raise
        raise InputError(err.detail, path=args.measurements, row=err.row,
                         column=err.column) from None
    write_json(args.out, cal.model)
    obj = cal.objective
    rows = ", ".join(f"{g} {n}" for g, n in cal.num_rows.items())
    say(args, f"{cal.num_usable} of {cal.num_epochs} epochs usable ({rows} rows); objective "
               f"{obj[0]:.4f} -> {min(obj):.4f} nats per row in {len(obj) - 1} round(s)"
               + ("" if cal.converged else " (max rounds reached, still improving)"))
    say(args, f"wrote {args.out}")
    return 0


add.run = run
