"""The ``toapos`` command-line app: parse -> call the library -> write outputs (DESIGN.md 5).

Every verb is ``toapos VERB INPUT... [options] --out PATH`` with ``--seed`` and ``--quiet``.  A user
mistake (bad file, bad option value) prints one line on stderr and exits with status 2, never a
traceback; outputs are written atomically by :mod:`toapos.io`.  Every warning is one line
``toapos VERB: warning: ...`` (no source line, no traceback), silenced by ``--quiet``.

One small module per verb (``toapos/cli/fit.py`` is ``toapos fit``); each registers itself with
:func:`toapos.cli._shared.verb` (or ``study``), adds its options in ``add`` and does its work in
``run(args) -> int``.  Only verbs that work are registered; ``toapos --help`` lists them in the
order of :data:`_ORDER` (``study`` last).
"""

from __future__ import annotations

import argparse
import os
import sys

from toapos.cli import (  # noqa: F401  (each module registers its verb on import)
    compare,
    demo,
    errors,
    fit,
    locate,
    select,
    simulate,
    study,
    track,
)
from toapos.cli._shared import STUDIES, VERBS, InputError, Parser, Verb, warnings_as_lines

__all__ = ["build_parser", "main"]

_ORDER = ("simulate", "errors", "fit", "select", "compare", "locate", "track", "demo")


def _enable_x64() -> None:
    """The CLI computes in float64 on the CPU: field coordinates are large and errors small.

    Set through the environment, so verbs that never use JAX (``errors``) do not import it, and
    processes started by a verb (Dask workers) inherit it; a JAX imported already is configured.
    """
    os.environ["JAX_ENABLE_X64"] = "1"
    os.environ["JAX_PLATFORMS"] = "cpu"
    if "jax" in sys.modules:
        import jax

        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_platforms", "cpu")


def _add_study(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="study", metavar="NAME", parser_class=Parser)
    sub.required = True
    for s in STUDIES.values():
        q = sub.add_parser(s.name, help=s.help, description=s.help)
        s.add(q)
        q.set_defaults(_run=s.run)


_add_study.run = lambda args: 0  # each study sets its own ``_run`` default


def build_parser() -> argparse.ArgumentParser:
    """Build the parser with every registered verb (and ``study`` with its studies)."""
    parser = Parser(
        prog="toapos",
        description="Timing-based radio positioning with realistic, non-Gaussian NLOS errors.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=Parser)
    sub.required = True
    rank = {name: i for i, name in enumerate(_ORDER)}
    verbs = dict(sorted(VERBS.items(), key=lambda kv: rank.get(kv[0], len(rank))))
    if STUDIES:
        verbs["study"] = Verb("study", "reproduce the thesis's studies", _add_study)
    for v in verbs.values():
        p = sub.add_parser(v.name, help=v.help, description=v.help)
        v.add(p)
        p.set_defaults(_run=v.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``toapos``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _enable_x64()
    try:
        with warnings_as_lines(args):
            return int(args._run(args) or 0)
    except InputError as err:
        print(f"toapos {args.verb}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"toapos {args.verb}: interrupted", file=sys.stderr)
        return 130
