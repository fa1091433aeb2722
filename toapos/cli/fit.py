"""``toapos fit``: a Gaussian-mixture error model fitted to table columns (fit.json)."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    expect_suffix,
    say,
    verb,
    warn,
)
from toapos.cli._tables import (
    check_counts,
    check_work,
    fit_kwargs,
    gibbs_kernel_option,
    mixture_table_options,
    read_table,
    report_gross_outliers,
)


@verb("fit", "fit a Gaussian-mixture error model (EM, Gibbs, quasi-Bayes or NUTS) to table columns")
def add(p: argparse.ArgumentParser) -> None:
    mixture_table_options(p)
    gibbs_kernel_option(p)  # fit only: select fits by its own defaults
    p.add_argument("--components", required=True, type=int, metavar="K",
                   help="number of Gaussian components (the outlier background is extra)")
    p.add_argument("--idata", metavar="NC",
                   help="gibbs/nuts: also write the ArviZ InferenceData (.nc); with --group-by "
                        "one file per group, NAME_GROUP.nc")
    p.add_argument("--engine", choices=["local", "dask"], default="local",
                   help="local (default): this process, groups batched by size (EM); dask: "
                        "partitions read and groups fitted on a Dask cluster, same numbers")
    p.add_argument("--workers", type=int, metavar="N",
                   help="dask: start a local cluster of N worker processes for this command")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="dask: use the running cluster at ADDRESS (e.g. tcp://10.0.0.5:8786); "
                        "nothing is started")
    p.add_argument("--spill-dir", metavar="DIR",
                   help="dask: the shuffle directory [N-78]: the workers write the partitions "
                        "they read there, sorted by group, and the fit tasks read them back, so "
                        "a worker's memory does not grow with the log; an existing directory "
                        "every worker and this process can write (a shared file system for "
                        "workers on other machines; a temporary directory is made inside it and "
                        "removed at the end). Default: a temporary directory when every worker "
                        "runs on this machine, else the workers' memory")
    common_options(p, out_help="fit.json to write (docs/interfaces.md; written atomically), or "
                               "fits.parquet: one row per group (for many groups)")


def _grouped_route(args: argparse.Namespace) -> bool:
    """Whether the fit goes through :func:`toapos.analysis.network.fit_groups` (many groups)."""
    from pathlib import Path

    if args.workers is not None or args.scheduler is not None:
        if args.engine != "dask":
            raise InputError("--workers and --scheduler need --engine dask")
    if args.spill_dir is not None:
        if args.engine != "dask":
            raise InputError("--spill-dir needs --engine dask")
        _check_spill_dir(args.spill_dir)
        if args.workers is not None and args.scheduler is not None:
            raise InputError("--workers starts a cluster, --scheduler uses one: give only one")
    many = (args.engine == "dask" or Path(args.out).suffix.lower() == ".parquet"
            or (args.group_by and args.method == "em"))
    if many and (args.idata or args.weight_column):
        if args.engine == "dask" or Path(args.out).suffix.lower() == ".parquet":
            what = "--idata" if args.idata else "--weight-column"
            raise InputError(f"{what} is not available with --engine dask or a .parquet --out")
        return False
    return bool(many)


def _check_spill_dir(path: str) -> None:
    """``--spill-dir``: an existing directory in which this process can create a directory."""
    import os
    import tempfile

    where = f"--spill-dir {path}"
    if not os.path.isdir(path):
        what = "is not a directory" if os.path.exists(path) else "no such directory"
        raise InputError(f"{where}: {what}; expected an existing directory that every Dask "
                         "worker and this process can write [N-78]")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".toapos-spill-check-", dir=path))
    except OSError as err:
        raise InputError(f"{where}: cannot write there ({err.strerror or err}); expected a "
                         "directory that every Dask worker and this process can write "
                         "[N-78]") from None


def _run_groups(args: argparse.Namespace) -> int:
    """Grouped fits through :func:`toapos.analysis.network.fit_groups`: fit.json or fits.parquet;
    a group that cannot be fitted is reported (``not_fitted``), the others are written."""
    from toapos.analysis.network import fit_groups, write_fits

    fits = fit_groups(args.data, args.group_by, columns=args.columns,
                      num_components=args.components, method=args.method, where=args.where,
                      seed=args.seed, engine=args.engine, workers=args.workers,
                      scheduler=args.scheduler, quiet=args.quiet, spill_dir=args.spill_dir,
                      a_rule=args.a_rule if args.method == "qb" else None, **fit_kwargs(args))
    if fits.skipped:
        say(args, f"skipped {fits.skipped} row(s) with an empty value in "
                  f"{', '.join(fits.columns)}")
    if not fits.records:
        name, rec = next(iter(fits.failed.items()))
        where = f" (group {args.group_by}={name})" if args.group_by else ""
        raise InputError(f"cannot fit{where}: {rec['error']}", path=args.data,
                         column=",".join(fits.columns))
    if len(fits.records) <= 20:
        for name, rec in fits.records.items():
            say(args, f"{name}: {args.method} K={args.components} N={rec['n']} "
                       f"log-likelihood {rec['log_likelihood']:.2f}, {rec['num_iterations']} "
                       "iterations")
    else:
        say(args, f"fitted {len(fits.records)} groups ({args.engine} engine)")
    gross = {name: rec["num_gross_outliers"] for name, rec in fits.records.items()
             if rec.get("num_gross_outliers")}
    for name, count in list(gross.items())[:5]:  # as report_gross_outliers words it [N-36]
        n = fits.records[name]["n"]
        warn(args, f"{name}: {count:,} row(s) ({count / n:.1%}) beyond 50 robust sd of the "
                   "median: modelled as outliers")
    if len(gross) > 5:
        warn(args, f"... and {len(gross) - 5} more group(s) with gross outliers")
    warned = [(name, rec["warning"]) for name, rec in fits.records.items() if "warning" in rec]
    for name, text in warned[:5]:
        say(args, f"{name}: warning: {text}")
    if len(warned) > 5:
        say(args, f"... and {len(warned) - 5} more group(s) with a warning")
    if fits.failed:
        names = list(fits.failed)
        shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
        first = fits.failed[names[0]]["error"]
        say(args, f"not fitted: {len(names)} group(s) ({shown}; e.g. {first}); listed under "
                  "not_fitted" + (" (rows with an error)" if args.out.endswith(".parquet")
                                  else ""))
    write_fits(args.out, fits)
    say(args, f"wrote {args.out}")
    return 0


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.inference.mixture_fit import fit_mixture, fit_record
    from toapos.io import atomic_path, write_json

    expect_suffix(args.out, "--out", ".json", ".parquet")
    expect_suffix(args.idata, "--idata", ".nc")
    if args.idata and args.method not in ("gibbs", "nuts"):
        raise InputError(f"--idata needs a Bayesian method (gibbs or nuts), not {args.method}")
    if args.components < 1:
        raise InputError(f"--components: expected a positive integer, found {args.components}")
    check_counts(args)
    if _grouped_route(args):
        return _run_groups(args)
    if args.weight_column and args.method not in ("em", "qb"):
        raise InputError(f"--weight-column needs method em or qb, not {args.method}")
    groups, _, columns, sample_weights, *_ = read_table(args, weight_column=args.weight_column)
    check_work(args, groups, args.components)
    records, idatas = {}, {}
    for name, x in groups.items():
        data = x[:, 0] if x.shape[1] == 1 else x
        report_gross_outliers(args, name, x)
        try:
            fit = fit_mixture(data, args.components, method=args.method, seed=args.seed,
                              a_rule=args.a_rule, weights=None if sample_weights is None
                              else sample_weights[name], **fit_kwargs(args))
        except ValueError as err:
            where = f" (group {args.group_by}={name})" if args.group_by else ""
            raise InputError(f"cannot fit{where}: {err}", path=args.data,
                             column=",".join(columns)) from None
        rec = fit_record(fit)
        if fit.samples is not None:
            from toapos.analysis.diagnostics import mixture_inference_data, summary_table

            idata = mixture_inference_data(fit, seed=args.seed)
            rec["summary"] = [{k: r[k] for k in ("parameter", "mean", "sd", "r_hat", "ess_bulk",
                                                 "ess_tail")} for r in summary_table(fit)]
            idatas[name] = idata
        records[name] = rec
        wsum = "" if sample_weights is None else f" (weight sum {sample_weights[name].sum():g})"
        bg = "" if fit.background is None else \
            f" + outliers {float(fit.background.weight):.2%}"
        say(args, f"{name}: {args.method} K={args.components}{bg} N={len(x)}{wsum} "
                   f"log-likelihood {fit.log_likelihood:.2f}, {fit.num_iterations} iterations, "
                   f"{fit.seconds:.2f} s")
    out = {"groups": records} if args.group_by else records["all"]
    write_json(args.out, out)
    if args.idata:
        target = Path(args.idata)
        for name, idata in idatas.items():
            path = target if not args.group_by else target.with_name(
                f"{target.stem}_{name}{target.suffix}")
            with atomic_path(path) as tmp:
                idata.to_netcdf(str(tmp))
            say(args, f"wrote {path}")
    say(args, f"wrote {args.out}")
    return 0


add.run = run
