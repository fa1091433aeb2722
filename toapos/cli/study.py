"""``toapos study NAME``: the thesis's studies (mixtures, two-bs, nbiot)."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    expect_dir,
    expect_runs_seed,
    say,
    study,
)


@study("two-bs", "thesis Ch. 5: two-BS TOF+TDOA fusion with a jump-Markov Kalman filter bank")
def add_two_bs_study(p: argparse.ArgumentParser) -> None:
    common_options(p, out_help="output directory (report.md, figures/, config.json, summary.json)")
    p.add_argument("--runs", type=int, default=1000, help="Monte Carlo runs (default 1000)")
    p.add_argument("--init", choices=["disc", "closest-bs"], default="disc",
                   help="initial position: thesis disc around the closest BS (default) or "
                        "exactly at it; the other one runs as the comparison")  # fmt: skip
    p.add_argument("--stay", type=float, default=None, metavar="P",
                   help="sticky mode-transition probability [A-12] (default: uniform 0.5)")


def run_two_bs_study(args: argparse.Namespace) -> int:
    import dataclasses

    from toapos.analysis.studies.two_bs import TwoBSConfig, run_two_bs, write_two_bs

    expect_runs_seed(args)
    if args.stay is not None and not 0.0 < args.stay < 1.0:
        raise InputError(f"--stay: expected a probability in (0, 1), found {args.stay:g}")
    expect_dir(args.out)
    cfg = TwoBSConfig(runs=args.runs, seed=args.seed, init=args.init, stay=args.stay)
    other = "closest-bs" if args.init == "disc" else "disc"
    say(args, f"toapos study two-bs: {args.runs} runs (init {args.init}, then {other}, then "
               "closest-bs with Gauss-approximation moments) ...")
    res = run_two_bs(cfg)
    var = run_two_bs(dataclasses.replace(cfg, init=other))
    gauss = run_two_bs(dataclasses.replace(cfg, init="closest-bs", pseudo="gauss"))
    path = write_two_bs(res, args.out, var, extras=(gauss,))
    took = res["seconds"] + var["seconds"] + gauss["seconds"]
    say(args, f"toapos study two-bs: {took:.1f} s -> {path}")
    return 0


add_two_bs_study.run = run_two_bs_study


@study("nbiot", "thesis Ch. 4: NB-IoT OTDOA over EPA/ETU, RSTD snapshots and EKF tracking")
def add_nbiot_study(p: argparse.ArgumentParser) -> None:
    common_options(
        p, out_help="output directory (report.md, figures/, config.json, static/tracking.csv)")
    p.add_argument("--runs", type=int, default=None,
                   help="Monte Carlo runs per curve (default 50, as in the thesis)")
    p.add_argument("--quick", action="store_true",
                   help="small sizes (10 NPRS subframes, 4 runs, 2-minute tracks): a smoke run")


def run_nbiot_study(args: argparse.Namespace) -> int:
    import dataclasses

    from toapos.analysis.studies.nbiot import NbiotConfig, quick_config, run_study

    expect_runs_seed(args)
    expect_dir(args.out)
    cfg = quick_config(seed=args.seed) if args.quick else NbiotConfig(seed=args.seed)
    if args.runs is not None:
        cfg = dataclasses.replace(cfg, runs=args.runs)
    path = run_study(args.out, cfg, quiet=args.quiet)
    say(args, f"toapos study nbiot: wrote {path}")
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


def run_mixtures_study(args: argparse.Namespace) -> int:

    from toapos.analysis.studies.gmm_scenarios import StudyConfig, run_study, write_study

    for opt in ("runs", "size", "fisher_samples"):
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
                      nuts_runs=args.nuts_runs, fisher_samples=args.fisher_samples)
    say(args, f"toapos study mixtures: 3 scenarios x {args.runs} runs x N = {args.size}, "
               f"methods {', '.join(methods)}")
    result = run_study(cfg, quiet=args.quiet)
    path = write_study(result, args.out)
    say(args, f"toapos study mixtures: wrote {path}")
    return 0


add_mixtures_study.run = run_mixtures_study
