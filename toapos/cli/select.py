"""``toapos select``: the number of mixture components by AIC/BIC (selection.json)."""

from __future__ import annotations

import argparse

from toapos.cli._shared import (
    InputError,
    common_options,
    expect_suffix,
    say,
    verb,
    write_png,
)
from toapos.cli._tables import (
    check_counts,
    check_work,
    fit_kwargs,
    mixture_table_options,
    read_table,
    report_gross_outliers,
)


@verb("select", "choose the number of mixture components by AIC/BIC (WAIC/LOO for Bayesian fits)")
def add(p: argparse.ArgumentParser) -> None:
    mixture_table_options(p)
    p.add_argument("--max-components", type=int, default=10, metavar="K",
                   help="largest number of components tried (default 10, the thesis's)")
    p.add_argument("--plot", metavar="PNG", help="also draw AIC and BIC against k (Fig. 6.5)")
    common_options(p, out_help="selection.json to write (docs/interfaces.md; written atomically)")


def run(args: argparse.Namespace) -> int:

    from toapos._progress import progress
    from toapos.inference.selection import select_components
    from toapos.io import write_json

    expect_suffix(args.out, "--out", ".json")
    expect_suffix(args.plot, "--plot", ".png")
    if args.max_components < 1:
        raise InputError(f"--max-components: expected a positive integer, found "
                         f"{args.max_components}")
    check_counts(args)
    if args.weight_column and args.method not in ("em", "qb"):
        raise InputError(f"--weight-column needs method em or qb, not {args.method}")
    groups, _, columns, sample_weights, *_ = read_table(args, weight_column=args.weight_column)
    check_work(args, groups, args.max_components, option="--max-components")
    criteria = None
    if args.method in ("gibbs", "nuts"):
        from toapos.analysis.diagnostics import waic_loo

        def criteria(fit):
            wl = waic_loo(fit)
            return {"waic": wl["waic"], "loo": wl["loo"]}
    results = {}
    for name, x in groups.items():
        data = x[:, 0] if x.shape[1] == 1 else x
        report_gross_outliers(args, name, x)
        kw = fit_kwargs(args)
        try:
            sel = select_components(
                data, args.max_components, method=args.method, seed=args.seed,
                progress=lambda ks, name=name: progress(ks, total=len(ks), desc=f"select {name}",
                                                        quiet=args.quiet),
                max_iter=kw["max_iter"], tol=kw["tol"], num_restarts=kw["num_restarts"],
                num_warmup=kw["num_warmup"], num_samples=kw["num_samples"],
                num_chains=kw["num_chains"], a_rule=args.a_rule, outliers=kw["outliers"],
                weights=None if sample_weights is None else sample_weights[name],
                criteria=criteria)
        except ValueError as err:
            where = f" (group {args.group_by}={name})" if args.group_by else ""
            raise InputError(f"cannot select{where}: {err}", path=args.data,
                             column=",".join(columns)) from None
        results[name] = sel
        say(args, f"{name}: best k by AIC {sel.best_aic}, by BIC {sel.best_bic}")
    out = {"groups": {n: s.to_dict() for n, s in results.items()}} if args.group_by \
        else results["all"].to_dict()
    write_json(args.out, out)
    if args.plot:
        from toapos.analysis.plots import plot_selection

        fig = plot_selection(results, title=f"{args.method.upper()} on {', '.join(columns)}")
        write_png(args, fig, args.plot)
    say(args, f"wrote {args.out}")
    return 0


add.run = run
