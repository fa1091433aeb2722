"""``toapos simulate campaign``: a synthetic drive-test campaign written as a field log."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    expect_dir,
    expect_runs_seed,
    say,
    verb,
)


@verb("simulate", "simulate a synthetic drive-test campaign and write it as a field log")
def add(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["campaign"],
                   help="what to simulate: 'campaign' (3 sites, 1 s reports, Kista-like drive)")
    common_options(
        p, out_help="output directory; receives measurements.csv, stations.csv, meta.json")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="drive duration in seconds (default 1080 = 18 min)")
    p.add_argument("--report-period-s", type=float, default=None, metavar="S",
                   help="time between reports in seconds (default 1)")
    p.add_argument("--noise-free", action="store_true",
                   help="every link LOS and every measurement error exactly zero")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from toapos.analysis.campaign import write_campaign
    from toapos.models.campaign import CampaignConfig, simulate_campaign

    expect_runs_seed(args)
    changes = {"noise_free": bool(args.noise_free)}
    for opt, name in (("--duration-s", "duration_s"), ("--report-period-s", "report_period_s")):
        value = getattr(args, name)
        if value is not None:
            if not (value > 0 and value < float("inf")):
                raise InputError(f"{opt}: expected a positive number of seconds, found {value:g}")
            changes[name] = value
    try:
        config = dataclasses.replace(CampaignConfig(), **changes)
    except ValueError as err:
        raise InputError(str(err)) from None
    if config.num_epochs > 1_000_000:
        raise InputError(f"--duration-s / --report-period-s: expected at most 1 000 000 "
                         f"reports, found {config.num_epochs}")

    expect_dir(args.out)
    campaign = simulate_campaign(config, seed=args.seed)
    try:
        paths = write_campaign(campaign, args.out)
    except OSError as err:
        raise InputError(f"--out: cannot write the campaign ({err.strerror or err})",
                         path=args.out) from None
    say(args, f"toapos simulate: {len(campaign.time_s)} epochs, "
               f"{len(campaign.measurements.value_m)} measurements -> "
               + ", ".join(str(p) for p in paths.values()))
    return 0


add.run = run
