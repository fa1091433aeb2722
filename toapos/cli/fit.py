"""``toapos fit``: a Gaussian-mixture error model fitted to table columns (fit.json)."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    expect_suffix,
    say,
    verb,
)
from toapos.cli._tables import (
    check_counts,
    fit_kwargs,
    mixture_table_options,
    read_value_table,
)


@verb("fit", "fit a Gaussian-mixture error model (EM, Gibbs, quasi-Bayes or NUTS) to table columns")
def add(p: argparse.ArgumentParser) -> None:
    mixture_table_options(p)
    p.add_argument("--components", required=True, type=int, metavar="K",
                   help="number of mixture components")
    p.add_argument("--idata", metavar="NC",
                   help="gibbs/nuts: also write the ArviZ InferenceData (.nc); with --group-by "
                        "one file per group, NAME_GROUP.nc")
    common_options(p, out_help="fit.json to write (DESIGN.md 5; written atomically)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.inference.mixture_fit import fit_mixture, fit_record
    from toapos.io import atomic_path, write_json

    expect_suffix(args.out, "--out", ".json")
    expect_suffix(args.idata, "--idata", ".nc")
    if args.idata and args.method not in ("gibbs", "nuts"):
        raise InputError(f"--idata needs a Bayesian method (gibbs or nuts), not {args.method}")
    if args.components < 1:
        raise InputError(f"--components: expected a positive integer, found {args.components}")
    check_counts(args)
    if args.weight_column and args.method not in ("em", "qb"):
        raise InputError(f"--weight-column needs method em or qb, not {args.method}")
    groups, skipped, columns, sample_weights = read_value_table(
        args.data, args.columns, args.group_by, args.where, args.weight_column)
    if skipped:
        say(args, f"skipped {skipped} row(s) with an empty value in {', '.join(columns)}")
    records, idatas = {}, {}
    for name, x in groups.items():
        data = x[:, 0] if x.shape[1] == 1 else x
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
        say(args, f"{name}: {args.method} K={args.components} N={len(x)}{wsum} "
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
