"""Options and table reading shared by the mixture verbs (``fit``, ``select``, ``compare``)."""

from __future__ import annotations

import argparse

from toapos.io import InputError, read_value_table

__all__ = [
    "check_counts",
    "fit_kwargs",
    "mixture_table_options",
    "read_value_table",
    "weight_option",
    "where_option",
]


def where_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--where", metavar="COL=V1[,V2]",
                   help="keep only the rows whose COL is one of the values, e.g. kind=toa (the "
                        "errors table mixes kinds: TOF errors are round trips)")


def weight_option(p: argparse.ArgumentParser, compare: bool = False) -> None:
    p.add_argument("--weight-column", metavar="COL",
                   help="column of non-negative frequency weights (a row of weight 2 counts "
                        "twice; rows of weight 0 are dropped); " + (
                            "whole numbers: each row is repeated by its weight, as Gibbs and "
                            "NUTS take no weights" if compare else "em and qb only"))


def mixture_table_options(p: argparse.ArgumentParser) -> None:
    """DATA, --columns, --method, --group-by: shared by ``fit`` and ``select``."""
    p.add_argument("data", metavar="DATA",
                   help="table with the values to model, .csv or .parquet, or a directory or glob "
                        "of them (e.g. the errors table of 'toapos errors')")
    p.add_argument("--columns", required=True, metavar="C1[,C2]",
                   help="comma-separated numeric column(s): one column = 1-D data (e.g. error_m)")
    p.add_argument("--method", default="em", choices=["em", "gibbs", "qb", "nuts"],
                   help="fitter (default em)")
    p.add_argument("--group-by", metavar="COL",
                   help="fit each value of COL separately (e.g. role: serving / neighbour)")
    where_option(p)
    weight_option(p)
    p.add_argument("--a-rule", choices=["K", "D"], default="K",
                   help="QB penalty a = nu0 - K as the thesis prints (default) or nu0 - D [A-17]")
    p.add_argument("--restarts", type=int, metavar="N", help="EM/QB parallel restarts")
    p.add_argument("--max-iter", type=int, metavar="N", help="EM/QB iteration cap (default 100)")
    p.add_argument("--tol", type=float,
                   help="EM/QB stopping threshold on the objective increase (default exp(-6))")
    p.add_argument("--warmup", type=int, metavar="N", help="gibbs/nuts burn-in draws per chain")
    p.add_argument("--samples", type=int, metavar="N", help="gibbs/nuts kept draws per chain")
    p.add_argument("--chains", type=int, metavar="N", help="gibbs/nuts chains")


def fit_kwargs(args: argparse.Namespace) -> dict:
    return {"max_iter": args.max_iter, "tol": args.tol, "num_restarts": args.restarts,
            "num_warmup": args.warmup, "num_samples": args.samples, "num_chains": args.chains}


def check_counts(args: argparse.Namespace) -> None:
    for opt in ("restarts", "max_iter", "warmup", "samples", "chains"):
        v = getattr(args, opt)
        if v is not None and v < (0 if opt == "warmup" else 1):
            raise InputError(f"--{opt.replace('_', '-')}: expected a positive integer, found {v}")
