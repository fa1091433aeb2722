"""``toapos track``: tracking of a field log (EKF or the two-station filter bank)."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    kinds_sigma_options,
    log_inputs,
    nlos_stay_value,
    parse_kinds,
    parse_sigma,
    say,
    verb,
    write_png,
)


@verb("track", "track devices of a field log with the EKF or the two-station filter bank")
def add(p: argparse.ArgumentParser) -> None:
    log_inputs(p, "measurements table (.csv or .parquet, or a directory or glob of them)")
    p.add_argument("--method", choices=["ekf", "filter-bank"], default="ekf",
                   help="ekf: every station, CV model, gating; filter-bank: serving TOF + "
                        "one neighbour's TDOA (thesis Ch. 5; the tightest pair, [T-5])")
    p.add_argument("--error-model", metavar="FIT_JSON",
                   help="fit.json error density (as for locate; grouped by role or kind): the "
                        "NLOS-aware EKF, one sticky Markov mode per link over its components; "
                        "with --method filter-bank the bank's (TOF, TDOA) pair density, its "
                        "component combinations merged per branch [T-4, T-6]")
    p.add_argument("--nlos-stay", default="auto", metavar="P|auto",
                   help="with --error-model: probability that a link keeps its error component "
                        "from one epoch to the next, or 'auto' (default): the EKF takes per "
                        "device the value with the highest predictive likelihood, the bank "
                        "draws the components afresh each epoch [T-2, T-6]")
    p.add_argument("--smooth", action="store_true",
                   help="also a Rauch-Tung-Striebel pass (x_smooth_m, y_smooth_m); the bank "
                        "smooths along its surviving branch lineage")
    kinds_sigma_options(
        p, kinds_help="EKF kinds to use, e.g. toa,tof (default: tof and toa; tdoa without toa)",
        sigma_help="Gaussian error std per kind [m]: toa (one way), tof (round trip), tdoa; "
                   "overrides --sigma-dl/--sigma-ul")
    p.add_argument("--sigma-dl", type=float, default=8.0, metavar="M",
                   help="one-way downlink error std [m] (default 8)")
    p.add_argument("--sigma-ul", type=float, default=8.0, metavar="M",
                   help="uplink error std [m] (default 8)")
    p.add_argument("--sigma-w", type=float, default=1.0, metavar="A",
                   help="CV process noise [m/s^2] (default 1)")
    p.add_argument("--no-gate", action="store_true", help="EKF: no innovation gating")
    p.add_argument("--cdf-plot", metavar="PNG", default=None,
                   help="also write the error CDF (needs ground truth in the log)")
    common_options(p, out_help="track table (.csv or .parquet)", seed=False)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from toapos.analysis.track import track
    from toapos.io import read_log, write_table

    for opt, v in (("--sigma-dl", args.sigma_dl), ("--sigma-ul", args.sigma_ul),
                   ("--sigma-w", args.sigma_w)):  # fmt: skip
        if not (v > 0 and v < float("inf")):
            raise InputError(f"{opt}: expected a positive number, found {v:g}")
    if not str(args.out).lower().endswith((".csv", ".parquet")):
        raise InputError("--out: expected a .csv or .parquet file name", path=args.out)
    if args.cdf_plot is not None and not str(args.cdf_plot).lower().endswith(".png"):
        raise InputError("--cdf-plot: expected a .png file name", path=args.cdf_plot)
    stay = nlos_stay_value(args.nlos_stay)
    kinds = parse_kinds(args.kinds)
    sigma = parse_sigma(args.sigma)
    log = read_log(args.measurements, args.stations)
    gate = None if args.no_gate else 0.99
    table = track(log, method=args.method, error_model=args.error_model, sigma=sigma,
                  sigma_dl=args.sigma_dl, sigma_ul=args.sigma_ul, sigma_w=args.sigma_w,
                  gate_probability=gate, kinds=kinds, nlos_stay=stay,
                  smooth=args.smooth)  # fmt: skip
    write_table(args.out, table)
    msg = f"toapos track: {len(table)} epochs ({args.method}) -> {args.out}"
    if "error_m" in table and table["error_m"].notna().any():
        e = table["error_m"].dropna().to_numpy()
        msg += (f"; RMSE {np.sqrt(np.mean(e**2)):.1f} m, 95 % {np.percentile(e, 95):.1f} m, "
                f"median {np.median(e):.1f} m")  # fmt: skip
        if "error_sel_m" in table:
            es = table["error_sel_m"].dropna().to_numpy()
            msg += f"; after state selection 95 % {np.percentile(es, 95):.1f} m"
        if "error_smooth_m" in table:
            es = table["error_smooth_m"].dropna().to_numpy()
            msg += f"; smoothed 95 % {np.percentile(es, 95):.1f} m"
        print(msg)
    else:
        say(args, msg)
    if args.cdf_plot is not None:
        if "error_m" not in table:
            raise InputError("--cdf-plot: the log has no ground truth (true_x_m/true_y_m)",
                             path=args.measurements)  # fmt: skip
        from toapos.analysis.plots import plot_track_cdfs

        write_png(args, plot_track_cdfs({args.method: table}), args.cdf_plot)
    return 0


add.run = run
