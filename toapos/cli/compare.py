"""``toapos compare``: EM, QB, Gibbs and NUTS on the same data, one report."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    expect_dir,
    say,
    verb,
)
from toapos.cli._tables import (
    check_counts,
    check_work,
    gibbs_kernel_option,
    outliers_arg,
    outliers_option,
    read_table,
    report_gross_outliers,
    weight_option,
    where_option,
)


@verb("compare", "fit EM, QB, Gibbs and NUTS to the same data: parameters, ESS/s, R-hat, KS, PPC")
def add(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", help="table with the values to model, .csv or .parquet")
    p.add_argument("--columns", required=True, metavar="C1[,C2]",
                   help="comma-separated numeric column(s): one column = 1-D data (e.g. error_m)")
    p.add_argument("--components", default="auto", metavar="K|auto",
                   help="number of Gaussian components (the outlier background is extra), or "
                        "'auto': BIC of QB fits (eq. 6.33; default)")
    p.add_argument("--max-components", type=int, default=5, metavar="K",
                   help="largest k tried by --components auto (default 5)")
    p.add_argument("--group-by", metavar="COL",
                   help="compare each value of COL separately (e.g. role: serving / neighbour)")
    where_option(p)
    weight_option(p, compare=True)
    outliers_option(p)
    p.add_argument("--warmup", type=int, metavar="N", help="gibbs/nuts burn-in draws per chain")
    p.add_argument("--samples", type=int, metavar="N", help="gibbs/nuts kept draws per chain")
    p.add_argument("--chains", type=int, metavar="N", help="gibbs/nuts chains")
    gibbs_kernel_option(p)
    common_options(
        p, out_help="output directory: report.md, compare.json, figures/, gibbs.nc, nuts.nc")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.analysis.compare import compare_group, expand_rows
    from toapos.analysis.report import Report
    from toapos.io import atomic_path, write_json

    if args.components == "auto":
        k_fixed = None
    else:
        try:
            k_fixed = int(args.components)
        except ValueError:
            k_fixed = 0
        if k_fixed < 1:
            raise InputError(f"--components: expected a positive integer or 'auto', found "
                             f"{args.components!r}")
    if args.max_components < 1:
        raise InputError(f"--max-components: expected a positive integer, found "
                         f"{args.max_components}")
    check_counts(args)
    expect_dir(args.out)
    out = Path(args.out)
    groups, _, columns, sample_weights, *_ = read_table(args, weight_column=args.weight_column)
    if sample_weights is not None:
        try:
            groups = {name: expand_rows(x, sample_weights[name]) for name, x in groups.items()}
        except ValueError as err:
            raise InputError(str(err), path=args.data, column=args.weight_column) from None
    check_work(args, groups, args.max_components if k_fixed is None else k_fixed,
               option="--max-components" if k_fixed is None else "--components",
               methods=("em", "qb", "gibbs", "nuts"))
    kw = {k: v for k, v in (("num_warmup", args.warmup), ("num_samples", args.samples),
                            ("num_chains", args.chains)) if v is not None}
    if args.kernel is not None:  # Gibbs only; NUTS keeps the shared sizes
        kw = {"gibbs": {**kw, "kernel": args.kernel}, "nuts": kw}
    report = Report(out, f"toapos compare: {', '.join(columns)} of {Path(args.data).name}")
    report.text("All four fitters on the same data: EM (Algorithm 5), quasi-Bayes "
                "(Algorithm 7), Gibbs (Algorithm 6) and NUTS; priors: the default prior [N-24].")
    results, idatas = {}, {}
    for name, x in groups.items():
        data = x[:, 0] if x.shape[1] == 1 else x
        report_gross_outliers(args, name, x)
        try:
            res = compare_group(report, name if args.group_by else "data", data,
                                num_components=k_fixed, max_components=args.max_components,
                                seed=args.seed, bayes_kwargs=kw, outliers=outliers_arg(args),
                                unit="m" if "_m" in columns[0] else "units",
                                say=lambda m: say(args, m))
        except ValueError as err:
            where = f" (group {args.group_by}={name})" if args.group_by else ""
            raise InputError(f"cannot fit{where}: {err}", path=args.data,
                             column=",".join(columns)) from None
        results[name], idatas[name] = res.record, res.idatas
    report.write()
    write_json(out / "compare.json", {"groups": results} if args.group_by else results["all"])
    for name, per in idatas.items():
        for m, idata in per.items():
            path = out / (f"{m}.nc" if not args.group_by else f"{m}_{name}.nc")
            with atomic_path(path) as tmp:
                idata.to_netcdf(str(tmp))
    say(args, f"wrote {out / 'report.md'}, {out / 'compare.json'} and "
               f"{len(report.figures)} figures")
    return 0


add.run = run
