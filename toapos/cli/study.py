"""``toapos study NAME``: the thesis's studies (mixtures, two-bs, nbiot)."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    expect_dir,
    expect_runs_seed,
    nlos_stay_value,
    say,
    study,
)


@study("two-bs", "thesis Ch. 5: two-BS TOF+TDOA fusion with a jump-Markov Kalman filter bank")
def add_two_bs_study(p: argparse.ArgumentParser) -> None:
    common_options(p, out_help="output directory (report.md, figures/, config.json, summary.json)")
    p.add_argument("--runs", type=int, default=1000, help="Monte Carlo runs (default 1000)")
    p.add_argument("--init", choices=["closest-bs", "disc"], default="closest-bs",
                   help="filter start: exactly at the closest BS (default, symmetric: weights "
                        "equal until the first pair change as in Fig. 5.8 [S-4]) or uniform in "
                        "the 50 m disc around it (the simulation text); the other runs as a "
                        "variant")  # fmt: skip
    p.add_argument("--p0-sd", type=float, default=10.0, metavar="M",
                   help="initial position standard deviation [m] (default 10 [A-25])")
    p.add_argument("--alpha-velocity", type=float, default=None, metavar="M/S",
                   help="alpha of (5.24) also requires the mirror velocities to agree within "
                        "this [m/s] (an option; default: positions only, as written)")
    p.add_argument("--stay", type=float, default=None, metavar="P",
                   help="sticky mode-transition probability [A-12] (default: uniform 0.5)")


def run_two_bs_study(args: argparse.Namespace) -> int:
    from toapos.analysis.studies import two_bs

    expect_runs_seed(args)
    if args.stay is not None and not 0.0 < args.stay < 1.0:
        raise InputError(f"--stay: expected a probability in (0, 1), found {args.stay:g}")
    if not args.p0_sd > 0:
        raise InputError(f"--p0-sd: expected a positive standard deviation [m], found "
                         f"{args.p0_sd:g}")
    if args.alpha_velocity is not None and not args.alpha_velocity > 0:
        raise InputError(f"--alpha-velocity: expected a positive speed [m/s], found "
                         f"{args.alpha_velocity:g}")
    expect_dir(args.out)
    cfg = two_bs.TwoBSConfig(runs=args.runs, seed=args.seed, init=args.init, stay=args.stay,
                             p0_pos_std=args.p0_sd, close_speed=args.alpha_velocity)
    say(args, f"toapos study two-bs: {args.runs} runs ({two_bs.variant_label(cfg)}) and "
              f"{len(two_bs.variants(cfg))} variants ...")
    result = two_bs.run(cfg)
    path = two_bs.write(result, args.out)
    say(args, f"toapos study two-bs: {sum(result.seconds.values()):.1f} s -> {path}")
    return 0


add_two_bs_study.run = run_two_bs_study


@study("nbiot", "thesis Ch. 4: NB-IoT OTDOA over EPA/ETU, RSTD snapshots and EKF tracking")
def add_nbiot_study(p: argparse.ArgumentParser) -> None:
    common_options(
        p, out_help="output directory (report.md, figures/, config.json, static/tracking/crlb.csv)")
    p.add_argument("--runs", type=int, default=None,
                   help="Monte Carlo runs per curve (default 50, as in the thesis)")
    p.add_argument("--quick", action="store_true",
                   help="small sizes (10 NPRS subframes, 4 runs, 2-minute tracks): a smoke run")


def run_nbiot_study(args: argparse.Namespace) -> int:
    import dataclasses

    from toapos.analysis.studies import nbiot

    expect_runs_seed(args)
    expect_dir(args.out)
    cfg = nbiot.quick_config(seed=args.seed) if args.quick else nbiot.NbiotConfig(seed=args.seed)
    if args.runs is not None:
        cfg = dataclasses.replace(cfg, runs=args.runs)
    result = nbiot.run(cfg, quiet=args.quiet)
    path = nbiot.write(result, args.out)
    say(args, f"toapos study nbiot: {sum(result.seconds.values()):.1f} s -> {path}")
    return 0


add_nbiot_study.run = run_nbiot_study


@study("mixtures", "thesis Ch. 6: EM, Gibbs and QB on the three GMM scenarios (Table 6.2, floor)")
def add_mixtures_study(p: argparse.ArgumentParser) -> None:
    common_options(p, out_help="output directory (report.md, figures/, table_6_2.csv, config.json)")
    p.add_argument("--runs", type=int, default=500, help="data sets per scenario (default 500)")
    p.add_argument("--size", type=int, default=1000, help="draws per data set N (default 1000)")
    p.add_argument("--methods", default="em,gibbs,qb",
                   help="comma-separated subset of em,gibbs,qb (default all three)")
    p.add_argument("--nuts-runs", type=int, default=0, metavar="R",
                   help="also fit the first R data sets of each scenario with NUTS (slow)")
    p.add_argument("--fisher-samples", type=int, default=200_000, metavar="M",
                   help="Monte Carlo draws for the Fisher-information floor (default 200000)")
    p.add_argument("--start", choices=["signed", "thesis"], default="signed",
                   help="EM/QB start: the thesis's random start with a sign (default [S-1]) or "
                        "literally in [0, max x] [A-27]")
    p.add_argument("--starts", type=int, default=4, metavar="N",
                   help="starts per data set for EM and for QB, best kept (default 4 [S-2])")
    p.add_argument("--gibbs-chains", type=int, default=8, metavar="N",
                   help="prior-draw Gibbs chains per data set, best kept (default 8 [S-2]); "
                        "--start thesis --starts 1 --gibbs-chains 1 is the literal study")


def run_mixtures_study(args: argparse.Namespace) -> int:

    from toapos.analysis.studies.mixtures import StudyConfig, run, write

    for opt in ("runs", "size", "fisher_samples", "starts", "gibbs_chains"):
        if getattr(args, opt) < 1:
            raise InputError(f"--{opt.replace('_', '-')}: expected a positive integer, found "
                             f"{getattr(args, opt)}")
    if args.size < 12:
        raise InputError(f"--size: expected at least 12 draws (J(2) = 11), found {args.size}")
    if args.nuts_runs < 0:
        raise InputError(f"--nuts-runs: expected a non-negative integer, found {args.nuts_runs}")
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    bad = [m for m in methods if m not in ("em", "gibbs", "qb")]
    if bad or not methods:
        raise InputError(f"--methods: expected a subset of em,gibbs,qb, found {args.methods!r}")
    expect_dir(args.out)
    cfg = StudyConfig(runs=args.runs, size=args.size, methods=methods, seed=args.seed,
                      nuts_runs=args.nuts_runs, fisher_samples=args.fisher_samples,
                      start=args.start, num_starts=args.starts, gibbs_chains=args.gibbs_chains)
    say(args, f"toapos study mixtures: 3 scenarios x {args.runs} runs x N = {args.size}, "
               f"methods {', '.join(methods)}, {args.start} start x {args.starts}")
    result = run(cfg, quiet=args.quiet)
    path = write(result, args.out)
    say(args, f"toapos study mixtures: wrote {path}")
    return 0


add_mixtures_study.run = run_mixtures_study


@study("tracking-nlos", "Gaussian vs NLOS-aware trackers (EKF on every station, two-station "
                        "bank, smoothed) on drives with persistent NLOS")
def add_tracking_nlos_study(p: argparse.ArgumentParser) -> None:
    common_options(p, out_help="output directory (report.md, figures/, config.json, "
                               "summary.csv, track tables)")
    p.add_argument("--runs", type=int, default=10,
                   help="drives per part, tracked as that many devices (default 10)")
    p.add_argument("--duration-s", type=float, default=600.0, metavar="S",
                   help="length of each test drive [s] (default 600)")
    p.add_argument("--components", type=int, default=3, metavar="K",
                   help="components of the fitted per-role error model (default 3)")
    p.add_argument("--nlos-stay", default="auto", metavar="P|auto",
                   help="stay probability of the NLOS-aware filters (default auto)")


def run_tracking_nlos_study(args: argparse.Namespace) -> int:
    import dataclasses

    from toapos.analysis.studies.tracking_nlos import TrackingNlosConfig, run, write

    expect_runs_seed(args)
    if not (args.duration_s > 10 and args.duration_s < 1e6):
        raise InputError(f"--duration-s: expected a number of seconds in (10, 1e6), found "
                         f"{args.duration_s:g}")
    if args.components < 1 or args.components > 8:
        raise InputError(f"--components: expected 1 to 8, found {args.components}")
    stay = nlos_stay_value(args.nlos_stay)
    expect_dir(args.out)
    base = TrackingNlosConfig()
    cfg = TrackingNlosConfig(
        runs=args.runs, seed=args.seed, components=args.components, nlos_stay=stay,
        all_stations=dataclasses.replace(base.all_stations, duration_s=args.duration_s),
        two_stations=dataclasses.replace(base.two_stations, duration_s=args.duration_s))
    say(args, f"toapos study tracking-nlos: {args.runs} drives per part, {args.duration_s:g} s")
    path = write(run(cfg, quiet=args.quiet), args.out)
    say(args, f"toapos study tracking-nlos: wrote {path}")
    return 0


add_tracking_nlos_study.run = run_tracking_nlos_study
