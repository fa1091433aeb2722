"""What every verb of the ``toapos`` CLI shares: the verb registry and the option/output helpers.

A verb module registers itself with :func:`verb` (``toapos NAME``) or :func:`study`
(``toapos study NAME``) by decorating its ``add(parser)`` function and setting ``add.run`` to its
``run(args) -> int``.  User mistakes are raised as :class:`toapos.io.InputError` and printed as one
line with exit status 2 by :func:`toapos.cli.main`.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from toapos.io import InputError

__all__ = [
    "InputError",
    "Parser",
    "STUDIES",
    "VERBS",
    "common_options",
    "expect_dir",
    "expect_not_an_input",
    "expect_runs_seed",
    "expect_suffix",
    "parse_sigma",
    "say",
    "study",
    "verb",
    "warn",
    "warnings_as_lines",
    "write_png",
]


@dataclass(frozen=True)
class Verb:
    """A registered verb: its name, its help line and its ``add(parser)`` (``add.run`` runs it)."""

    name: str
    help: str
    add: Callable[[argparse.ArgumentParser], None]

    @property
    def run(self) -> Callable[[argparse.Namespace], int]:
        """``add.run``, set after the decorated ``add`` is defined."""
        return self.add.run


VERBS: dict[str, Verb] = {}
STUDIES: dict[str, Verb] = {}


def verb(name: str, help: str):
    """Register ``(add, run)`` for ``toapos NAME``: decorate ``add``; ``run`` is ``add.run``."""

    def deco(add):
        VERBS[name] = Verb(name, help, add)
        return add

    return deco


def study(name: str, help: str):
    """Register ``(add, run)`` for ``toapos study NAME``, as :func:`verb` does for verbs."""

    def deco(add):
        STUDIES[name] = Verb(name, help, add)
        return add

    return deco


class Parser(argparse.ArgumentParser):
    """argparse that reports option mistakes as one line and exits 2 (its default status)."""

    def error(self, message: str):  # noqa: D102
        self.exit(2, f"{self.prog}: error: {message}\n")


def common_options(p: argparse.ArgumentParser, *, out_help: str | None = None,
                   seed: bool = True) -> None:
    """The options every verb shares: ``--out``, ``--seed``, ``--quiet``.

    ``seed=False`` marks a deterministic verb: ``--seed`` is still accepted (every command takes
    it, docs/interfaces.md "Command line") and changes nothing.
    """
    if out_help is not None:
        p.add_argument("--out", required=True, metavar="PATH", help=out_help)
    p.add_argument("--seed", type=int, default=0,
                   help="seed of all randomness (default 0)" if seed
                   else "accepted for uniformity; this command is deterministic")
    p.add_argument("--quiet", action="store_true", help="no progress bars or chatter on stderr")


def expect_suffix(path, option: str, *suffixes: str) -> None:
    """One-line InputError unless ``path`` (when given) ends in one of ``suffixes``."""
    if path is None:
        return
    from pathlib import Path

    if Path(path).suffix.lower() not in suffixes:
        ends = " or ".join(suffixes)
        article = "an" if option.lstrip("-")[:1] in "aeiou" else "a"
        raise InputError(f"expected {article} {option} file ending in {ends}", path=path)


def write_png(args: argparse.Namespace, fig, path) -> None:
    """Save a matplotlib figure as PNG atomically, close it, and say so."""
    import matplotlib.pyplot as plt

    from toapos.io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    say(args, f"wrote {path}")


def expect_runs_seed(args: argparse.Namespace) -> None:
    """One-line InputError for a non-positive ``--runs`` (when given) or a negative ``--seed``."""
    runs = getattr(args, "runs", None)
    if runs is not None and runs < 1:
        raise InputError(f"--runs: expected a positive integer, found {runs}")
    if args.seed < 0:
        raise InputError(f"--seed: expected a non-negative integer, found {args.seed}")


def expect_dir(path, option: str = "--out") -> None:
    """One-line InputError when ``path`` exists and is not a directory."""
    from pathlib import Path

    if Path(path).exists() and not Path(path).is_dir():
        raise InputError(f"{option}: expected a directory, found an existing file", path=path)


def expect_not_an_input(out, *inputs) -> None:
    """One-line InputError when ``out`` is an input file, or would be one of the files of an input
    directory or glob the next time it is read."""
    import fnmatch
    from pathlib import Path

    target = Path(out).resolve()
    for given in inputs:
        if given is None:
            continue
        p = Path(given)
        if p.is_dir():
            if target.is_relative_to(p.resolve()):
                raise InputError("--out is inside an input directory (it would be read with it "
                                 "next time); expected a path outside it", path=out)
        elif p.exists():
            if target == p.resolve():
                raise InputError("--out is an input file; expected a different output path",
                                 path=out)
        elif fnmatch.fnmatch(str(target), str(Path(given).absolute())) or fnmatch.fnmatch(
                str(out), str(given)):
            raise InputError("--out matches an input pattern (it would be read with it next "
                             "time); expected a path outside it", path=out)


def say(args: argparse.Namespace, message: str) -> None:
    """Print a progress message on stderr unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        print(message, file=sys.stderr)


def warn(args: argparse.Namespace, message: str) -> None:
    """Print one warning line ``toapos VERB: warning: MESSAGE`` on stderr unless ``--quiet``."""
    if getattr(args, "quiet", False):
        return
    text = " ".join(str(message).split()) or "warning"
    print(f"toapos {getattr(args, 'verb', None) or 'toapos'}: warning: {text}", file=sys.stderr)


@contextlib.contextmanager
def warnings_as_lines(args: argparse.Namespace) -> Iterator[None]:
    """Route every Python warning raised while a verb runs through :func:`warn`.

    One line each (the message's first line; no source line, no category, no traceback), each
    distinct message once; silenced by ``--quiet``.  Deprecation and future warnings of the
    libraries underneath are not the user's business and stay hidden.
    """
    seen: set[str] = set()

    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ARG001
        text = (str(message).strip().splitlines() or [category.__name__])[0]
        if text not in seen:
            seen.add(text)
            warn(args, text)

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        for category in (DeprecationWarning, PendingDeprecationWarning, FutureWarning):
            warnings.simplefilter("ignore", category)
        warnings.showwarning = show
        yield


def log_inputs(p: argparse.ArgumentParser, measurements_help: str) -> None:
    """The field log of the positioning verbs (locate, track, calibrate): ``MEAS --stations ST``."""
    p.add_argument("measurements", metavar="MEAS", help=measurements_help)
    p.add_argument("--stations", required=True, metavar="ST", help="stations table")


#: ``--kinds`` of the snapshot verbs (``toapos.analysis.locate``'s default kinds).
KINDS_HELP = "kinds to use, e.g. toa,tof (default: toa, tof, aoa; tdoa without toa)"


def kinds_sigma_options(p: argparse.ArgumentParser, *, sigma_help: str,
                        kinds_help: str = KINDS_HELP) -> None:
    """``--kinds K1,K2`` (read by :func:`parse_kinds`) and ``--sigma KIND=STD,...``
    (:func:`parse_sigma`) of the positioning verbs."""
    p.add_argument("--kinds", metavar="K1,K2", help=kinds_help)
    p.add_argument("--sigma", metavar="KIND=STD,...", help=sigma_help)


def parse_kinds(text: str | None) -> list[str] | None:
    """``K1,K2`` -> ``["K1", "K2"]`` (blanks dropped; None when empty: the verb's default)."""
    return [k.strip() for k in text.split(",") if k.strip()] if text else None


def parse_sigma(text: str | None) -> dict | None:
    """``KIND=STD,...`` -> ``{kind: std}`` (None when empty); a malformed pair is an InputError."""
    if not text:
        return None
    out = {}
    for part in text.split(","):
        name, eq, val = part.partition("=")
        try:
            out[name.strip()] = float(val)
        except ValueError:
            raise InputError(f"--sigma expects KIND=STD pairs, got {part!r}") from None
        if not eq:
            raise InputError(f"--sigma expects KIND=STD pairs, got {part!r}")
    return out


def nlos_stay_value(text: str) -> float | str:
    """`--nlos-stay`: "auto" or a probability in (0, 1) [T-2]; anything else is an InputError."""
    if text == "auto":
        return text
    try:
        stay = float(text)
    except ValueError:
        stay = float("nan")
    if not 0.0 < stay < 1.0:
        raise InputError(f"--nlos-stay: expected a probability in (0, 1) or 'auto', found {text!r}")
    return stay
