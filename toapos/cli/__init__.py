"""The ``toapos`` command-line app: parse -> call the library -> write outputs.

The verbs and what they write: docs/interfaces.md, "Command line".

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
from pathlib import Path

from toapos.cli import (  # noqa: F401  (each module registers its verb on import)
    calibrate,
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

__all__ = ["build_parser", "compilation_cache_dir", "main"]

_ORDER = ("simulate", "errors", "fit", "select", "compare", "calibrate", "locate", "track",
          "demo")


def _enable_x64() -> None:
    """The CLI computes in float64 on the CPU: field coordinates are large and errors small.

    Set through the environment, so verbs that never use JAX (``errors``) do not import it, and
    processes started by a verb (Dask workers) inherit it; a JAX imported already is configured.
    It also switches on JAX's persistent compilation cache (:func:`_enable_compilation_cache`).
    """
    os.environ["JAX_ENABLE_X64"] = "1"
    os.environ["JAX_PLATFORMS"] = "cpu"
    if "jax" in sys.modules:
        import jax

        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_platforms", "cpu")
    _enable_compilation_cache()


def compilation_cache_dir() -> Path | None:
    """Where the CLI keeps compiled programs between runs, or None when the cache is off.

    ``TOAPOS_NO_CACHE`` set to anything but ``""`` or ``"0"`` turns the cache off;
    ``TOAPOS_CACHE_DIR`` names the directory; otherwise it is the user cache directory of the
    platform (:func:`platformdirs.user_cache_path`: ``$XDG_CACHE_HOME/toapos/jax``, by default
    ``~/.cache/toapos/jax`` on Linux, ``~/Library/Caches/toapos/jax`` on macOS).
    """
    if os.environ.get("TOAPOS_NO_CACHE", "") not in ("", "0"):
        return None
    if os.environ.get("TOAPOS_CACHE_DIR"):
        return Path(os.environ["TOAPOS_CACHE_DIR"]).expanduser()
    import platformdirs

    return platformdirs.user_cache_path("toapos") / "jax"


def _enable_compilation_cache() -> None:
    """Persist compiled XLA programs across runs (JAX's persistent compilation cache).

    Every program is cached, however quick its compilation
    (``jax_persistent_cache_min_compile_time_secs`` 0, ``..._min_entry_size_bytes`` -1): a CLI
    run compiles hundreds of small programs, and their sum is most of a short run's time.  The
    cache is keyed by the program, the JAX/XLA versions and the machine, so a stale entry is
    never used; it is a trusted directory (JAX runs what it finds there), so it lives in the
    user's own cache directory.  A directory that cannot be created leaves the cache off (the
    run only compiles as before).  Set through the environment like x64, so Dask workers
    started by a verb share the cache.  The grouped EM program is also kept there exported
    (``toapos-exported/``), so a warm run does not even trace it [N-76].
    """
    path = compilation_cache_dir()
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    settings = {"jax_compilation_cache_dir": str(path),
                "jax_persistent_cache_min_compile_time_secs": 0.0,
                "jax_persistent_cache_min_entry_size_bytes": -1}
    for name, value in settings.items():
        os.environ[name.upper()] = str(value)
    if "jax" in sys.modules:
        import jax

        for name, value in settings.items():
            jax.config.update(name, value)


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
