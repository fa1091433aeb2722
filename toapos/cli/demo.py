"""``toapos demo``: the whole toolkit on a built-in campaign, one report.md."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    common_options,
    say,
    verb,
)


@verb("demo", "run the whole toolkit on a built-in campaign and write report.md with figures")
def add(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo-output", metavar="DIR",
                   help="output directory (default: demo-output/)")
    common_options(p)


def run(args: argparse.Namespace) -> int:
    from toapos.analysis.demo import run_demo

    path = run_demo(args.out, seed=args.seed, quiet=args.quiet)
    say(args, f"toapos demo: wrote {path}")
    return 0


add.run = run
