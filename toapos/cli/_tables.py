"""Options, table reading and checks shared by the mixture verbs (``fit``, ``select``, ``compare``).

Every option that sets an amount of work is checked against the data before any fit starts
(:func:`check_work`): the number of components against what the data can support, and the
restarts, iterations, draws and chains against the memory they take [N-38].
"""

from __future__ import annotations

import argparse

from toapos.cli._shared import say, warn
from toapos.io import WHERE_HELP, InputError, read_value_table

# the fitters (and JAX) are imported by the functions that need them: `toapos --help` and the
# verbs that fit nothing stay fast

__all__ = [
    "MAX_ITERATIONS",
    "MEMORY_LIMIT_BYTES",
    "check_counts",
    "check_work",
    "GIBBS_KERNELS",
    "fit_kwargs",
    "gibbs_kernel_option",
    "mixture_table_options",
    "outliers_option",
    "read_table",
    "read_value_table",
    "report_gross_outliers",
    "weight_option",
    "where_option",
]

MAX_ITERATIONS = 100_000
"""Largest ``--max-iter``, ``--warmup`` and ``--samples`` accepted [N-38]."""

GIBBS_KERNELS = ("joint", "imh", "alg6")
"""``--kernel`` choices: ``toapos.inference.gibbs.KERNELS`` (written out: no JAX import here)."""

MEMORY_LIMIT_BYTES = 4 * 2**30
"""The arrays a fit holds (restarts x rows x components, draws, replicated data) stay below
this [N-38]."""


def where_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--where", action="append", metavar="COND", help=WHERE_HELP + " (the errors "
                   "table mixes kinds: TOF errors are round trips)")


def outliers_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--outliers", choices=["uniform", "none"], default="uniform",
                   help="a uniform outlier background over the data range beside the "
                        "--components Gaussian components (default uniform; 'none': the plain "
                        "mixture) [N-36]")


def weight_option(p: argparse.ArgumentParser, compare: bool = False) -> None:
    p.add_argument("--weight-column", metavar="COL",
                   help="column of non-negative frequency weights (a row of weight 2 counts "
                        "twice; rows of weight 0 are dropped); " + (
                            "whole numbers: each row is repeated by its weight, as Gibbs and "
                            "NUTS take no weights" if compare else "em and qb only"))


def gibbs_kernel_option(p: argparse.ArgumentParser) -> None:
    """``--kernel``: the Gibbs sampler's kernel (``toapos fit --method gibbs``, ``compare``)."""
    p.add_argument("--kernel", choices=GIBBS_KERNELS, metavar="|".join(GIBBS_KERNELS),
                   help="gibbs sampler: joint (default: Algorithm-6 sweeps plus "
                        "label-symmetrised independence moves on the parameters and the "
                        "outlier share [N-51]), imh (the moves with the outlier share fixed "
                        "[N-37]) or alg6 (Algorithm 6 alone, the thesis's)")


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
    outliers_option(p)
    p.add_argument("--a-rule", choices=["K", "D"], default="K",
                   help="QB penalty a = nu0 - K as the thesis prints (default) or nu0 - D [A-17]")
    p.add_argument("--restarts", type=int, metavar="N", help="EM/QB parallel restarts")
    p.add_argument("--max-iter", type=int, metavar="N", help="EM/QB iteration cap (default 100)")
    p.add_argument("--tol", type=float,
                   help="EM/QB stopping threshold on the objective increase (default exp(-6))")
    p.add_argument("--warmup", type=int, metavar="N", help="gibbs/nuts burn-in draws per chain")
    p.add_argument("--samples", type=int, metavar="N", help="gibbs/nuts kept draws per chain")
    p.add_argument("--chains", type=int, metavar="N", help="gibbs/nuts chains")


def outliers_arg(args: argparse.Namespace) -> str | None:
    """``--outliers`` as the library's ``outliers=`` (``"uniform"`` or None)."""
    return None if getattr(args, "outliers", "uniform") == "none" else "uniform"


def fit_kwargs(args: argparse.Namespace) -> dict:
    kw = {"max_iter": args.max_iter, "tol": args.tol, "num_restarts": args.restarts,
          "num_warmup": args.warmup, "num_samples": args.samples, "num_chains": args.chains,
          "outliers": outliers_arg(args)}
    if getattr(args, "kernel", None) is not None:
        kw["kernel"] = args.kernel
    return kw


def check_counts(args: argparse.Namespace) -> None:
    """Positive counts, and no count beyond :data:`MAX_ITERATIONS` [N-38]; ``--kernel`` only
    with ``--method gibbs``."""
    if getattr(args, "kernel", None) is not None and hasattr(args, "method"):
        if args.method != "gibbs":
            raise InputError(f"--kernel sets the Gibbs sampler: it needs --method gibbs, "
                             f"not {args.method}")
    for opt in ("restarts", "max_iter", "warmup", "samples", "chains"):
        v = getattr(args, opt, None)
        if v is not None and v < (0 if opt == "warmup" else 1):
            raise InputError(f"--{opt.replace('_', '-')}: expected a positive integer, found {v}")
        if v is not None and opt in ("max_iter", "warmup", "samples") and v > MAX_ITERATIONS:
            raise InputError(f"--{opt.replace('_', '-')} {v}: at most {MAX_ITERATIONS:,} (EM and "
                             "QB converge in tens to hundreds of iterations; chains of that "
                             "length give ample ESS) [N-38]")


def read_table(args: argparse.Namespace, *, weight_column: str | None = None):
    """Read the mixture verbs' table and say what was dropped (one line each).

    Returns :class:`toapos.io.ValueTable`.
    """
    table = read_value_table(args.data, args.columns, args.group_by, args.where, weight_column)
    if args.where:
        say(args, f"--where kept {table.kept:,} of {table.total:,} rows")
    if table.skipped:
        warn(args, f"skipped {table.skipped:,} row(s) with an empty or NaN value in "
                   f"{', '.join(table.columns)}")
    return table


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.1f} GB"


def check_work(args: argparse.Namespace, groups: dict, num_components: int, *,
               option: str = "--components", methods=None) -> None:
    """Check the work options against the data before any fit starts; InputError otherwise.

    * ``num_components`` (``option``) at most :data:`MAX_COMPONENTS` and feasible for every group
      (:func:`~toapos.inference.fit_result.validate_data`; with the outlier background enough
      inliers, :func:`~toapos.inference.em.prepare_background`);
    * EM/QB: ``restarts x N x K x D`` doubles of responsibilities below
      :data:`MEMORY_LIMIT_BYTES` (general D; the fused 1-D pass holds one block per restart);
    * Gibbs/NUTS: the draws and the replicated data of the InferenceData
      (``chains x samples x N x (D + 1)`` doubles) below it [N-38].
    """
    from toapos.inference.em import prepare_background
    from toapos.inference.fit_result import MAX_COMPONENTS, validate_data

    k = int(num_components)
    if k > MAX_COMPONENTS:
        raise InputError(f"{option} {k}: at most {MAX_COMPONENTS} components (each is unrolled in "
                         "the compiled kernels; beyond that a mixture is a density estimate, not "
                         "an error model) [N-38]")
    methods = methods or [args.method]
    outliers = outliers_arg(args)
    for name, x in groups.items():
        label = f" (group {args.group_by}={name})" if getattr(args, "group_by", None) else ""
        try:
            validate_data(x, k)
            if outliers:
                prepare_background(x, k, outliers)
        except ValueError as err:
            raise InputError(f"{option} {k} cannot be fitted{label}: {err}", path=args.data) \
                from None
    n = max(len(x) for x in groups.values())
    d = next(iter(groups.values())).shape[1]
    if any(m in ("em", "qb") for m in methods) and d > 1:
        restarts = getattr(args, "restarts", None) or 4
        need = 8.0 * restarts * n * (k + 1) * d * 2
        if need > MEMORY_LIMIT_BYTES:
            most = max(1, int(MEMORY_LIMIT_BYTES // (need / restarts)))
            raise InputError(f"--restarts {restarts}: {restarts} parallel restarts of {n:,} rows "
                             f"and {k} components need about {_gib(need)}, more than "
                             f"{_gib(MEMORY_LIMIT_BYTES)}; at most {most} fit [N-38]")
    for method in (m for m in methods if m in ("gibbs", "nuts")):
        chains_default, samples_default = _draw_sizes(method, getattr(args, "kernel", None))
        chains = getattr(args, "chains", None) or chains_default
        samples = getattr(args, "samples", None) or samples_default
        need = 8.0 * chains * samples * (n * (d + 1) + k * (d * d + d + 1))
        if need > MEMORY_LIMIT_BYTES:
            raise InputError(f"--chains {chains} x --samples {samples} on {n:,} rows: the draws "
                             f"and the replicated data need about {_gib(need)}, more than "
                             f"{_gib(MEMORY_LIMIT_BYTES)}; use fewer chains or samples [N-38]")


def _draw_sizes(method: str, kernel: str | None) -> tuple[int, int]:
    """Default (chains, kept draws per chain) of a sampler: Gibbs's per kernel, NUTS's own."""
    if method == "gibbs":
        from toapos.inference.gibbs import default_sizes

        return default_sizes(kernel)
    import inspect

    from toapos.inference.nuts import fit_nuts

    params = inspect.signature(fit_nuts).parameters
    return params["num_chains"].default, params["num_samples"].default


def report_gross_outliers(args: argparse.Namespace, name: str, x, weights=None) -> None:
    """One line per group with gross outliers (beyond 50 robust sd of the median) [N-36]."""
    from toapos.inference.em import count_gross_outliers

    if outliers_arg(args) is None:
        return
    count = count_gross_outliers(x, weights)
    if count:
        where = f"{name}: " if getattr(args, "group_by", None) else ""
        share = count / len(x)
        warn(args, f"{where}{count:,} row(s) ({share:.1%}) beyond 50 robust sd of the median: "
                   "modelled as outliers")


__all__ += ["outliers_arg"]
