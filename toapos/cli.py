"""The ``toapos`` command-line app: parse -> call the library -> write outputs (DESIGN.md 5).

Every verb is ``toapos VERB INPUT... [options] --out PATH`` with ``--seed`` and ``--quiet``.  A user
mistake (bad file, bad option value) prints one line on stderr and exits with status 2, never a
traceback; outputs are written atomically by :mod:`toapos.io`.

Verbs register themselves with :func:`verb`; each adds its options in ``add`` and does its work in
``run(args) -> int``.  Only verbs that work are registered.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass

from toapos.io import InputError

__all__ = ["main"]


@dataclass(frozen=True)
class _Verb:
    name: str
    help: str
    add: Callable[[argparse.ArgumentParser], None]

    @property
    def run(self) -> Callable[[argparse.Namespace], int]:
        """``add.run``, set after the decorated ``add`` is defined."""
        return self.add.run


_VERBS: dict[str, _Verb] = {}


def verb(name: str, help: str):
    """Register ``(add, run)`` for ``toapos NAME``: decorate ``add``; ``run`` is ``add.run``."""

    def deco(add):
        _VERBS[name] = _Verb(name, help, add)
        return add

    return deco


def _common(p: argparse.ArgumentParser, *, out_help: str | None = None, seed: bool = True) -> None:
    """The options every verb shares: ``--out``, ``--seed``, ``--quiet``.

    ``seed=False`` marks a deterministic verb: ``--seed`` is still accepted (every command takes
    it, DESIGN.md 5) and changes nothing.
    """
    if out_help is not None:
        p.add_argument("--out", required=True, metavar="PATH", help=out_help)
    p.add_argument("--seed", type=int, default=0,
                   help="seed of all randomness (default 0)" if seed
                   else "accepted for uniformity; this command is deterministic")
    p.add_argument("--quiet", action="store_true", help="no progress bars or chatter on stderr")


def _expect_suffix(path, option: str, *suffixes: str) -> None:
    """One-line InputError unless ``path`` (when given) ends in one of ``suffixes``."""
    if path is None:
        return
    from pathlib import Path

    if Path(path).suffix.lower() not in suffixes:
        ends = " or ".join(suffixes)
        article = "an" if option.lstrip("-")[:1] in "aeiou" else "a"
        raise InputError(f"expected {article} {option} file ending in {ends}", path=path)


def _write_png(args: argparse.Namespace, fig, path) -> None:
    """Save a matplotlib figure as PNG atomically, close it, and say so."""
    import matplotlib.pyplot as plt

    from toapos.io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    _say(args, f"wrote {path}")


def _expect_runs_seed(args: argparse.Namespace) -> None:
    """One-line InputError for a non-positive ``--runs`` (when given) or a negative ``--seed``."""
    runs = getattr(args, "runs", None)
    if runs is not None and runs < 1:
        raise InputError(f"--runs: expected a positive integer, found {runs}")
    if args.seed < 0:
        raise InputError(f"--seed: expected a non-negative integer, found {args.seed}")


def _expect_dir(path, option: str = "--out") -> None:
    """One-line InputError when ``path`` exists and is not a directory."""
    from pathlib import Path

    if Path(path).exists() and not Path(path).is_dir():
        raise InputError(f"{option}: expected a directory, found an existing file", path=path)


def _say(args: argparse.Namespace, message: str) -> None:
    """Print a progress message on stderr unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        print(message, file=sys.stderr)


def _enable_x64() -> None:
    """The CLI computes in float64: field coordinates are large and errors small."""
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_platforms", "cpu")


class _Parser(argparse.ArgumentParser):
    """argparse that reports option mistakes as one line and exits 2 (its default status)."""

    def error(self, message: str):  # noqa: D102
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """Build the parser with every registered verb."""
    parser = _Parser(
        prog="toapos",
        description="Timing-based radio positioning with realistic, non-Gaussian NLOS errors.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=_Parser)
    sub.required = True
    for v in _VERBS.values():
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
        return int(args._run(args) or 0)
    except InputError as err:
        print(f"toapos {args.verb}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"toapos {args.verb}: interrupted", file=sys.stderr)
        return 130


# ----------------------------------------------------------------------------------------------
# Verbs.  One block each; keep each verb's code inside its own block.
# ----------------------------------------------------------------------------------------------

# === verb: simulate ===
@verb("simulate", "simulate a synthetic drive-test campaign and write it as a field log")
def _add_simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=["campaign"],
                   help="what to simulate: 'campaign' (3 sites, 1 s reports, Kista-like drive)")
    _common(p, out_help="output directory; receives measurements.csv, stations.csv, meta.json")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="drive duration in seconds (default 1080 = 18 min)")
    p.add_argument("--report-period-s", type=float, default=None, metavar="S",
                   help="time between reports in seconds (default 1)")
    p.add_argument("--noise-free", action="store_true",
                   help="every link LOS and every measurement error exactly zero")


def _run_simulate(args: argparse.Namespace) -> int:
    import dataclasses

    from toapos.analysis.campaign import write_campaign
    from toapos.models.campaign import CampaignConfig, simulate_campaign

    _expect_runs_seed(args)
    changes = {"noise_free": bool(args.noise_free)}
    for opt, name in (("--duration-s", "duration_s"), ("--report-period-s", "report_period_s")):
        value = getattr(args, name)
        if value is not None:
            if not (value > 0 and value < float("inf")):
                raise InputError(f"{opt}: expected a positive number of seconds, found {value:g}")
            changes[name] = value
    try:
        config = dataclasses.replace(CampaignConfig(), **changes)
    except ValueError as err:
        raise InputError(str(err)) from None
    if config.num_epochs > 1_000_000:
        raise InputError(f"--duration-s / --report-period-s: expected at most 1 000 000 "
                         f"reports, found {config.num_epochs}")

    _expect_dir(args.out)
    campaign = simulate_campaign(config, seed=args.seed)
    try:
        paths = write_campaign(campaign, args.out)
    except OSError as err:
        raise InputError(f"--out: cannot write the campaign ({err.strerror or err})",
                         path=args.out) from None
    _say(args, f"toapos simulate: {len(campaign.time_s)} epochs, "
               f"{len(campaign.measurements.value_m)} measurements -> "
               + ", ".join(str(p) for p in paths.values()))
    return 0


_add_simulate.run = _run_simulate
# === end simulate ===

# === verb: errors ===
@verb("errors", "per-measurement errors against the ground truth (measured minus geometric value)")
def _add_errors(p: argparse.ArgumentParser) -> None:
    p.add_argument("measurements", metavar="MEAS",
                   help="measurements table, .csv or .parquet (field-log v1, docs/field-logs.md)")
    p.add_argument("--stations", required=True, metavar="ST",
                   help="stations table, .csv or .parquet")
    _common(p, out_help="errors table to write, .csv or .parquet (written atomically)")


def _run_errors(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.io import errors_from_log, read_log, summarize_errors, write_table

    out = Path(args.out)
    _expect_suffix(out, "--out", ".csv", ".parquet")
    for given in (args.measurements, args.stations):
        if Path(given).exists() and out.exists() and out.resolve() == Path(given).resolve():
            raise InputError("--out is an input file; expected a different output path",
                             path=out)
    log = read_log(args.measurements, args.stations)
    errors = errors_from_log(log)
    write_table(out, errors)
    skipped = int((log.measurements["kind"] == "rss").sum())
    note = (f" ({skipped} rss row{'s' if skipped != 1 else ''} skipped: no geometric value "
            "without a path-loss model)")
    _say(args, f"wrote {len(errors)} errors to {out}" + (note if skipped else ""))
    summary = summarize_errors(errors)
    _say(args, "error_m per role and kind [m; rad for aoa]:\n"
         + summary.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return 0


_add_errors.run = _run_errors
# === end errors ===

# === verb: fit / select / compare ===
def _where_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--where", metavar="COL=V1[,V2]",
                   help="keep only the rows whose COL is one of the values, e.g. kind=toa (the "
                        "errors table mixes kinds: TOF errors are round trips)")


def _mixture_table_options(p: argparse.ArgumentParser) -> None:
    """DATA, --columns, --method, --group-by: shared by ``fit`` and ``select``."""
    p.add_argument("data", metavar="DATA",
                   help="table with the values to model, .csv or .parquet (e.g. the errors table "
                        "of 'toapos errors')")
    p.add_argument("--columns", required=True, metavar="C1[,C2]",
                   help="comma-separated numeric column(s): one column = 1-D data (e.g. error_m)")
    p.add_argument("--method", default="em", choices=["em", "gibbs", "qb", "nuts"],
                   help="fitter (default em)")
    p.add_argument("--group-by", metavar="COL",
                   help="fit each value of COL separately (e.g. role: serving / neighbour)")
    _where_option(p)
    p.add_argument("--a-rule", choices=["K", "D"], default="K",
                   help="QB penalty a = nu0 - K as the thesis prints (default) or nu0 - D [A-17]")
    p.add_argument("--restarts", type=int, metavar="N", help="EM/QB parallel restarts")
    p.add_argument("--max-iter", type=int, metavar="N", help="EM/QB iteration cap (default 100)")
    p.add_argument("--tol", type=float,
                   help="EM/QB stopping threshold on the objective increase (default exp(-6))")
    p.add_argument("--warmup", type=int, metavar="N", help="gibbs/nuts burn-in draws per chain")
    p.add_argument("--samples", type=int, metavar="N", help="gibbs/nuts kept draws per chain")
    p.add_argument("--chains", type=int, metavar="N", help="gibbs/nuts chains")


def _read_mixture_data(path: str, columns_text: str, group_by: str | None,
                       where: str | None = None):
    """Read the numeric ``columns`` of a CSV/Parquet table, optionally split by ``group_by``.

    ``where`` (``COL=V1[,V2]``) keeps only the rows whose COL is one of the values.
    Returns ``{group_name: (N, D) float array}`` (one group ``"all"`` without ``group_by``).
    Rows whose value is missing (empty cell) are skipped and counted; text that is not a number
    or an infinite value is an :class:`InputError` naming the file, the row and the column.
    """
    from pathlib import Path

    import numpy as np
    import pandas as pd

    columns = [c.strip() for c in columns_text.split(",") if c.strip()]
    if not columns:
        raise InputError("--columns: expected one or more column names, e.g. error_m")
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in (".csv", ".parquet"):
        raise InputError("expected a file ending in .csv or .parquet", path=path)
    if not p.is_file():
        raise InputError("no such file", path=path)
    try:
        frame = pd.read_csv(p, dtype=str, keep_default_na=False) if ext == ".csv" \
            else pd.read_parquet(p)
    except Exception as err:  # noqa: BLE001 - any reader failure is a bad input file
        raise InputError(f"cannot read the table ({str(err).splitlines()[0]})", path=path) \
            from None
    frame.columns = [str(c).strip() for c in frame.columns]
    where_col, where_values = None, None
    if where is not None:
        where_col, sep, vals = where.partition("=")
        where_col = where_col.strip()
        where_values = {v.strip() for v in vals.split(",") if v.strip()}
        if not sep or not where_col or not where_values:
            raise InputError(f"--where: expected COL=VALUE[,VALUE], found {where!r}")
    for col in [*columns, *([group_by] if group_by else []), *([where_col] if where else [])]:
        if col not in frame.columns:
            raise InputError(f"no such column; the table has: {', '.join(frame.columns)}",
                             path=path, column=col)
    if where is not None:
        keep = frame[where_col].astype(str).str.strip().isin(where_values).to_numpy()
        if not keep.any():
            raise InputError(f"--where: no row has {where_col} in {sorted(where_values)}",
                             path=path, column=where_col)
        # keep the original spreadsheet row numbers for messages about values
        frame = frame.assign(_row=np.arange(len(frame)) + 2)[keep].reset_index(drop=True)
    rows = frame["_row"].to_numpy() if where is not None else np.arange(len(frame)) + 2
    values = np.empty((len(frame), len(columns)))
    missing = np.zeros(len(frame), dtype=bool)
    for j, col in enumerate(columns):
        raw = frame[col]
        text = raw.astype(str).str.strip()
        empty = raw.isna().to_numpy() | text.str.lower().isin(["", "nan", "na", "none"]).to_numpy()
        num = pd.to_numeric(raw.where(~empty, None), errors="coerce").to_numpy(dtype=float)
        bad = ~empty & ~np.isfinite(num)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"expected a finite number, found {str(raw.iloc[i])[:40]!r}",
                             path=path, row=int(rows[i]), column=col)
        values[:, j] = num
        missing |= empty
    if group_by:
        keys = frame[group_by].astype(str).str.strip().to_numpy()
        groups = {g: values[(keys == g) & ~missing] for g in sorted(set(keys[~missing]))}
    else:
        groups = {"all": values[~missing]}
    if not groups:
        raise InputError("no rows with values to fit", path=path, column=columns[0])
    return groups, int(missing.sum()), columns


def _fit_kwargs(args: argparse.Namespace) -> dict:
    return {"max_iter": args.max_iter, "tol": args.tol, "num_restarts": args.restarts,
            "num_warmup": args.warmup, "num_samples": args.samples, "num_chains": args.chains}


def _check_counts(args: argparse.Namespace) -> None:
    for opt in ("restarts", "max_iter", "warmup", "samples", "chains"):
        v = getattr(args, opt)
        if v is not None and v < (0 if opt == "warmup" else 1):
            raise InputError(f"--{opt.replace('_', '-')}: expected a positive integer, found {v}")


@verb("fit", "fit a Gaussian-mixture error model (EM, Gibbs, quasi-Bayes or NUTS) to table columns")
def _add_fit(p: argparse.ArgumentParser) -> None:
    _mixture_table_options(p)
    p.add_argument("--components", required=True, type=int, metavar="K",
                   help="number of mixture components")
    p.add_argument("--idata", metavar="NC",
                   help="gibbs/nuts: also write the ArviZ InferenceData (.nc); with --group-by "
                        "one file per group, NAME_GROUP.nc")
    _common(p, out_help="fit.json to write (DESIGN.md 5; written atomically)")


def _run_fit(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.inference.mixture_fit import fit_mixture, fit_record
    from toapos.io import atomic_path, write_json

    _expect_suffix(args.out, "--out", ".json")
    _expect_suffix(args.idata, "--idata", ".nc")
    if args.idata and args.method not in ("gibbs", "nuts"):
        raise InputError(f"--idata needs a Bayesian method (gibbs or nuts), not {args.method}")
    if args.components < 1:
        raise InputError(f"--components: expected a positive integer, found {args.components}")
    _check_counts(args)
    groups, skipped, columns = _read_mixture_data(
        args.data, args.columns, args.group_by, args.where)
    if skipped:
        _say(args, f"skipped {skipped} row(s) with an empty value in {', '.join(columns)}")
    records, idatas = {}, {}
    for name, x in groups.items():
        data = x[:, 0] if x.shape[1] == 1 else x
        try:
            fit = fit_mixture(data, args.components, method=args.method, seed=args.seed,
                              a_rule=args.a_rule, **_fit_kwargs(args))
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
        _say(args, f"{name}: {args.method} K={args.components} N={len(x)} "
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
            _say(args, f"wrote {path}")
    _say(args, f"wrote {args.out}")
    return 0


_add_fit.run = _run_fit


@verb("select", "choose the number of mixture components by AIC/BIC (WAIC/LOO for Bayesian fits)")
def _add_select(p: argparse.ArgumentParser) -> None:
    _mixture_table_options(p)
    p.add_argument("--max-components", type=int, default=10, metavar="K",
                   help="largest number of components tried (default 10, the thesis's)")
    p.add_argument("--plot", metavar="PNG", help="also draw AIC and BIC against k (Fig. 6.5)")
    _common(p, out_help="selection.json to write (DESIGN.md 5; written atomically)")


def _run_select(args: argparse.Namespace) -> int:

    from toapos._progress import progress
    from toapos.inference.selection import select_components
    from toapos.io import write_json

    _expect_suffix(args.out, "--out", ".json")
    _expect_suffix(args.plot, "--plot", ".png")
    if args.max_components < 1:
        raise InputError(f"--max-components: expected a positive integer, found "
                         f"{args.max_components}")
    _check_counts(args)
    groups, skipped, columns = _read_mixture_data(
        args.data, args.columns, args.group_by, args.where)
    if skipped:
        _say(args, f"skipped {skipped} row(s) with an empty value in {', '.join(columns)}")
    results = {}
    for name, x in groups.items():
        data = x[:, 0] if x.shape[1] == 1 else x
        kw = _fit_kwargs(args)
        try:
            sel = select_components(
                data, args.max_components, method=args.method, seed=args.seed,
                progress=lambda ks, name=name: progress(ks, total=len(ks), desc=f"select {name}",
                                                        quiet=args.quiet),
                max_iter=kw["max_iter"], tol=kw["tol"], num_restarts=kw["num_restarts"],
                num_warmup=kw["num_warmup"], num_samples=kw["num_samples"],
                num_chains=kw["num_chains"], a_rule=args.a_rule)
        except ValueError as err:
            where = f" (group {args.group_by}={name})" if args.group_by else ""
            raise InputError(f"cannot select{where}: {err}", path=args.data,
                             column=",".join(columns)) from None
        results[name] = sel
        _say(args, f"{name}: best k by AIC {sel.best_aic}, by BIC {sel.best_bic}")
    out = {"groups": {n: s.to_dict() for n, s in results.items()}} if args.group_by \
        else results["all"].to_dict()
    write_json(args.out, out)
    if args.plot:
        from toapos.analysis.studies.gmm_scenarios import plot_selection

        fig = plot_selection(results, title=f"{args.method.upper()} on {', '.join(columns)}")
        _write_png(args, fig, args.plot)
    _say(args, f"wrote {args.out}")
    return 0


_add_select.run = _run_select

# (compare: added by the mixtures-Bayes helper below this line, inside this block)


@verb("compare", "fit EM, QB, Gibbs and NUTS to the same data: parameters, ESS/s, R-hat, KS, PPC")
def _add_compare(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", help="table with the values to model, .csv or .parquet")
    p.add_argument("--columns", required=True, metavar="C1[,C2]",
                   help="comma-separated numeric column(s): one column = 1-D data (e.g. error_m)")
    p.add_argument("--components", default="auto", metavar="K|auto",
                   help="number of components, or 'auto': BIC of QB fits (eq. 6.33; default)")
    p.add_argument("--max-components", type=int, default=5, metavar="K",
                   help="largest k tried by --components auto (default 5)")
    p.add_argument("--group-by", metavar="COL",
                   help="compare each value of COL separately (e.g. role: serving / neighbour)")
    _where_option(p)
    p.add_argument("--warmup", type=int, metavar="N", help="gibbs/nuts burn-in draws per chain")
    p.add_argument("--samples", type=int, metavar="N", help="gibbs/nuts kept draws per chain")
    p.add_argument("--chains", type=int, metavar="N", help="gibbs/nuts chains")
    _common(p, out_help="output directory: report.md, compare.json, figures/, gibbs.nc, nuts.nc")


def _run_compare(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.analysis.report import Report
    from toapos.analysis.sections.mixtures import add_comparison, compare_fits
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
    for opt in ("warmup", "samples", "chains"):
        v = getattr(args, opt)
        if v is not None and v < (0 if opt == "warmup" else 1):
            raise InputError(f"--{opt}: expected a positive integer, found {v}")
    _expect_dir(args.out)
    out = Path(args.out)
    groups, skipped, columns = _read_mixture_data(
        args.data, args.columns, args.group_by, args.where)
    if skipped:
        _say(args, f"skipped {skipped} row(s) with an empty value in {', '.join(columns)}")
    kw = {k: v for k, v in (("num_warmup", args.warmup), ("num_samples", args.samples),
                            ("num_chains", args.chains)) if v is not None}
    report = Report(out, f"toapos compare: {', '.join(columns)} of {Path(args.data).name}")
    report.text("All four fitters on the same data (DESIGN.md 5): EM (Algorithm 5), quasi-Bayes "
                "(Algorithm 7), Gibbs (Algorithm 6) and NUTS; priors: SPEC 8.4 defaults.")
    results, idatas = {}, {}
    for name, x in groups.items():
        data = x[:, 0] if x.shape[1] == 1 else x
        where = f" (group {args.group_by}={name})" if args.group_by else ""
        try:
            prefit, selection = {}, None
            if k_fixed is None:
                from toapos.inference.selection import select_components

                _say(args, f"{name}: choosing K by BIC (QB, k = 1..{args.max_components})")
                sel = select_components(data, args.max_components, method="qb", seed=args.seed)
                k = int(sel.best_bic)
                prefit["qb"] = next(f for r, f in zip(sel.criteria, sel.fits, strict=True)
                                    if r["num_components"] == k)
                selection = sel.to_dict()
            else:
                k = k_fixed
            _say(args, f"{name}: K = {k}, N = {len(x)}")
            fits = compare_fits(data, k, seed=args.seed, bayes_kwargs=kw, prefit=prefit,
                                say=lambda m: _say(args, m))
        except ValueError as err:
            raise InputError(f"cannot fit{where}: {err}", path=args.data,
                             column=",".join(columns)) from None
        from toapos.analysis.diagnostics import mixture_inference_data

        report.heading(f"{name}: K = {k}" + (" (BIC)" if k_fixed is None else ""))
        idatas[name] = {m: mixture_inference_data(f, seed=args.seed) for m, f in fits.items()
                        if f.samples is not None}
        records = add_comparison(report, name if args.group_by else "data", fits,
                                 seed=args.seed, unit="m" if "_m" in columns[0] else "units",
                                 idatas=idatas[name])
        results[name] = {"num_components": k, "num_points": int(len(x)), "methods": records,
                         **({"selection": selection} if selection else {})}
    report.write()
    write_json(out / "compare.json", {"groups": results} if args.group_by else results["all"])
    for name, per in idatas.items():
        for m, idata in per.items():
            path = out / (f"{m}.nc" if not args.group_by else f"{m}_{name}.nc")
            with atomic_path(path) as tmp:
                idata.to_netcdf(str(tmp))
    _say(args, f"wrote {out / 'report.md'}, {out / 'compare.json'} and "
               f"{len(report.figures)} figures")
    return 0


_add_compare.run = _run_compare
# === end fit / select / compare ===

# === verb: locate ===
@verb("locate", "per-epoch snapshot positions (WLS, SD, GN, damped GN, ML incl. robust mixtures)")
def _add_locate(p: argparse.ArgumentParser) -> None:
    p.add_argument("measurements", metavar="MEAS", help="measurements table, .csv or .parquet")
    p.add_argument("--stations", required=True, metavar="ST", help="stations table")
    p.add_argument("--estimator", default="gn", choices=["wls", "sd", "gn", "dgn", "ml"],
                   help="estimator (default gn: Gauss-Newton on the Gaussian NLS cost)")
    p.add_argument("--error-model", metavar="FIT_JSON",
                   help="fit.json error density (grouped by role or kind allowed); needs ml")
    p.add_argument("--kinds", metavar="K1,K2",
                   help="kinds to use, e.g. toa,tof (default: toa, tof, aoa; tdoa without toa)")
    p.add_argument("--sigma", metavar="KIND=STD,...",
                   help="per-kind error std overriding the defaults toa=10,tof=14,tdoa=14 [m], "
                        "aoa=0.05 [rad]")
    p.add_argument("--weights", default="thesis", choices=["thesis", "identity", "propagated"],
                   help="WLS weighting [A-3] (default thesis)")
    p.add_argument("--max-iter", type=int, default=None, help="iteration cap (default 50)")
    p.add_argument("--cdf-plot", metavar="PNG",
                   help="also write the error-CDF figure (needs ground truth)")
    _common(p, out_help="positions table to write, .csv or .parquet", seed=False)


def _parse_sigma(text: str | None) -> dict | None:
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


def _run_locate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from toapos.analysis.locate import locate
    from toapos.analysis.metrics import error_cdf_figure, error_summary
    from toapos.io import read_log, write_table

    out = Path(args.out)
    _expect_suffix(out, "--out", ".csv", ".parquet")
    _expect_suffix(args.cdf_plot, "--cdf-plot", ".png")
    if args.max_iter is not None and args.max_iter < 1:
        raise InputError(f"--max-iter must be at least 1, got {args.max_iter}")
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()] if args.kinds else None
    log = read_log(args.measurements, args.stations)
    table = locate(log, estimator=args.estimator, error_model=args.error_model, kinds=kinds,
                   sigma=_parse_sigma(args.sigma), weights=args.weights, max_iter=args.max_iter)
    if args.cdf_plot and "error_m" not in table.columns:
        raise InputError("--cdf-plot needs ground truth (true_x_m, true_y_m) in the log",
                         path=args.measurements)
    write_table(out, table)
    n_ok = int(table["converged"].sum())
    failed = table.loc[~table["converged"], "status"].value_counts().to_dict()
    _say(args, f"wrote {len(table)} epochs to {out} ({n_ok} positioned"
               + (f"; not positioned: {failed})" if failed else ")"))
    if "error_m" in table.columns:
        errs = table.loc[table["converged"], "error_m"].to_numpy()
        if errs.size:
            s = error_summary(errs)
            _say(args, f"{args.estimator}: RMSE {s['rmse_m']:.2f} m, 67 % {s['p67_m']:.2f} m, "
                       f"90 % {s['p90_m']:.2f} m, 95 % {s['p95_m']:.2f} m over {s['n']} epochs")
            if args.cdf_plot:
                _write_png(args, error_cdf_figure({args.estimator: errs}), args.cdf_plot)
    return 0


_add_locate.run = _run_locate
# === end locate ===

# === verb: track ===
@verb("track", "track devices of a field log with the EKF or the two-station filter bank")
def _add_track(p: argparse.ArgumentParser) -> None:
    p.add_argument("measurements", metavar="MEAS", help="measurements table (.csv or .parquet)")
    p.add_argument("--stations", required=True, metavar="ST", help="stations table")
    p.add_argument("--method", choices=["ekf", "filter-bank"], default="ekf",
                   help="ekf: every station, CV model, gating; filter-bank: serving TOF + "
                        "strongest neighbour's TDOA (thesis Ch. 5)")  # fmt: skip
    p.add_argument("--sigma-dl", type=float, default=8.0, metavar="M",
                   help="one-way downlink error std [m] (default 8)")
    p.add_argument("--sigma-ul", type=float, default=8.0, metavar="M",
                   help="uplink error std [m] (default 8)")
    p.add_argument("--sigma-w", type=float, default=1.0, metavar="A",
                   help="CV process noise [m/s^2] (default 1)")
    p.add_argument("--no-gate", action="store_true", help="EKF: no innovation gating")
    p.add_argument("--cdf-plot", metavar="PNG", default=None,
                   help="also write the error CDF (needs ground truth in the log)")
    _common(p, out_help="track table (.csv or .parquet)", seed=False)


def _run_track(args: argparse.Namespace) -> int:
    import numpy as np

    from toapos.analysis.track import track
    from toapos.io import read_log, write_table

    for opt, v in (("--sigma-dl", args.sigma_dl), ("--sigma-ul", args.sigma_ul),
                   ("--sigma-w", args.sigma_w)):  # fmt: skip
        if not (v > 0 and v < float("inf")):
            raise InputError(f"{opt}: expected a positive number, found {v:g}")
    if not str(args.out).lower().endswith((".csv", ".parquet")):
        raise InputError("--out: expected a .csv or .parquet file name", path=args.out)
    if args.cdf_plot is not None and not str(args.cdf_plot).lower().endswith(".png"):
        raise InputError("--cdf-plot: expected a .png file name", path=args.cdf_plot)
    log = read_log(args.measurements, args.stations)
    gate = None if args.no_gate else 0.99
    table = track(log.measurements, log.stations, method=args.method, sigma_dl=args.sigma_dl,
                  sigma_ul=args.sigma_ul, sigma_w=args.sigma_w, gate_probability=gate)  # fmt: skip
    write_table(args.out, table)
    msg = f"toapos track: {len(table)} epochs ({args.method}) -> {args.out}"
    if "error_m" in table and table["error_m"].notna().any():
        e = table["error_m"].dropna().to_numpy()
        msg += (f"; RMSE {np.sqrt(np.mean(e**2)):.1f} m, 95 % {np.percentile(e, 95):.1f} m, "
                f"median {np.median(e):.1f} m")  # fmt: skip
        if "error_sel_m" in table:
            es = table["error_sel_m"].dropna().to_numpy()
            msg += f"; after state selection 95 % {np.percentile(es, 95):.1f} m"
        print(msg)
    else:
        _say(args, msg)
    if args.cdf_plot is not None:
        if "error_m" not in table:
            raise InputError("--cdf-plot: the log has no ground truth (true_x_m/true_y_m)",
                             path=args.measurements)  # fmt: skip
        from toapos.analysis.track import error_cdf_figure

        _write_png(args, error_cdf_figure({args.method: table}), args.cdf_plot)
    return 0


_add_track.run = _run_track
# === end track ===

# === verb: study ===
# Studies register with ``study("NAME", help)`` the same way verbs do; ``toapos study NAME``.
_STUDIES: dict[str, _Verb] = {}


def study(name: str, help: str):
    """Register ``(add, run)`` for ``toapos study NAME``, as :func:`verb` does for verbs."""

    def deco(add):
        _STUDIES[name] = _Verb(name, help, add)
        return add

    return deco


def _add_study(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="study", metavar="NAME", parser_class=_Parser)
    sub.required = True
    for s in _STUDIES.values():
        q = sub.add_parser(s.name, help=s.help, description=s.help)
        s.add(q)
        q.set_defaults(_run=s.run)


# (the per-study blocks below register into _STUDIES; the verb itself is registered at the end)


# --- study: two-bs (tracking helper) ---
@study("two-bs", "thesis Ch. 5: two-BS TOF+TDOA fusion with a jump-Markov Kalman filter bank")
def _add_study_two_bs(p: argparse.ArgumentParser) -> None:
    _common(p, out_help="output directory (report.md, figures/, config.json, summary.json)")
    p.add_argument("--runs", type=int, default=1000, help="Monte Carlo runs (default 1000)")
    p.add_argument("--init", choices=["disc", "closest-bs"], default="disc",
                   help="initial position: thesis disc around the closest BS (default) or "
                        "exactly at it; the other one runs as the comparison")  # fmt: skip
    p.add_argument("--stay", type=float, default=None, metavar="P",
                   help="sticky mode-transition probability [A-12] (default: uniform 0.5)")


def _run_study_two_bs(args: argparse.Namespace) -> int:
    import dataclasses

    from toapos.analysis.studies.two_bs import TwoBSConfig, run_two_bs, write_two_bs

    _expect_runs_seed(args)
    if args.stay is not None and not 0.0 < args.stay < 1.0:
        raise InputError(f"--stay: expected a probability in (0, 1), found {args.stay:g}")
    _expect_dir(args.out)
    cfg = TwoBSConfig(runs=args.runs, seed=args.seed, init=args.init, stay=args.stay)
    other = "closest-bs" if args.init == "disc" else "disc"
    _say(args, f"toapos study two-bs: {args.runs} runs (init {args.init}, then {other}, then "
               "closest-bs with Gauss-approximation moments) ...")
    res = run_two_bs(cfg)
    var = run_two_bs(dataclasses.replace(cfg, init=other))
    gauss = run_two_bs(dataclasses.replace(cfg, init="closest-bs", pseudo="gauss"))
    path = write_two_bs(res, args.out, var, extras=(gauss,))
    took = res["seconds"] + var["seconds"] + gauss["seconds"]
    _say(args, f"toapos study two-bs: {took:.1f} s -> {path}")
    return 0


_add_study_two_bs.run = _run_study_two_bs
# --- end study: two-bs ---


# --- study: nbiot (lead) ---
@study("nbiot", "thesis Ch. 4: NB-IoT OTDOA over EPA/ETU, RSTD snapshots and EKF tracking")
def _add_study_nbiot(p: argparse.ArgumentParser) -> None:
    _common(p, out_help="output directory (report.md, figures/, config.json, static/tracking.csv)")
    p.add_argument("--runs", type=int, default=None,
                   help="Monte Carlo runs per curve (default 50, as in the thesis)")
    p.add_argument("--quick", action="store_true",
                   help="small sizes (10 NPRS subframes, 4 runs, 2-minute tracks): a smoke run")


def _run_study_nbiot(args: argparse.Namespace) -> int:
    import dataclasses

    from toapos.analysis.studies.nbiot import NbiotConfig, quick_config, run_study

    _expect_runs_seed(args)
    _expect_dir(args.out)
    cfg = quick_config(seed=args.seed) if args.quick else NbiotConfig(seed=args.seed)
    if args.runs is not None:
        cfg = dataclasses.replace(cfg, runs=args.runs)
    path = run_study(args.out, cfg, quiet=args.quiet)
    _say(args, f"toapos study nbiot: wrote {path}")
    return 0


_add_study_nbiot.run = _run_study_nbiot
# --- end study: nbiot ---


# --- study: mixtures (mixtures-core helper) ---
@study("mixtures", "thesis Ch. 6: EM, Gibbs and QB on the three GMM scenarios (Table 6.2, floor)")
def _add_study_mixtures(p: argparse.ArgumentParser) -> None:
    _common(p, out_help="output directory (report.md, figures/, table_6_2.csv, config.json)")
    p.add_argument("--runs", type=int, default=500, help="data sets per scenario (default 500)")
    p.add_argument("--size", type=int, default=1000, help="draws per data set N (default 1000)")
    p.add_argument("--methods", default="em,gibbs,qb",
                   help="comma-separated subset of em,gibbs,qb (default all three)")
    p.add_argument("--nuts-runs", type=int, default=0, metavar="R",
                   help="also fit the first R data sets of each scenario with NUTS (slow)")
    p.add_argument("--fisher-samples", type=int, default=200_000, metavar="M",
                   help="Monte Carlo draws for the Fisher-information floor (default 200000)")


def _run_study_mixtures(args: argparse.Namespace) -> int:

    from toapos.analysis.studies.gmm_scenarios import StudyConfig, run_study, write_study

    for opt in ("runs", "size", "fisher_samples"):
        if getattr(args, opt) < 1:
            raise InputError(f"--{opt.replace('_', '-')}: expected a positive integer, found "
                             f"{getattr(args, opt)}")
    if args.size < 12:
        raise InputError(f"--size: expected at least 12 draws (J(2) = 11), found {args.size}")
    if args.nuts_runs < 0:
        raise InputError(f"--nuts-runs: expected a non-negative integer, found {args.nuts_runs}")
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    bad = [m for m in methods if m not in ("em", "gibbs", "qb")]
    if bad or not methods:
        raise InputError(f"--methods: expected a subset of em,gibbs,qb, found {args.methods!r}")
    _expect_dir(args.out)
    cfg = StudyConfig(runs=args.runs, size=args.size, methods=methods, seed=args.seed,
                      nuts_runs=args.nuts_runs, fisher_samples=args.fisher_samples)
    _say(args, f"toapos study mixtures: 3 scenarios x {args.runs} runs x N = {args.size}, "
               f"methods {', '.join(methods)}")
    result = run_study(cfg, quiet=args.quiet)
    path = write_study(result, args.out)
    _say(args, f"toapos study mixtures: wrote {path}")
    return 0


_add_study_mixtures.run = _run_study_mixtures
# --- end study: mixtures ---
# === end study ===

# === verb: demo ===
@verb("demo", "run the whole toolkit on a built-in campaign and write report.md with figures")
def _add_demo(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo-output", metavar="DIR",
                   help="output directory (default: demo-output/)")
    _common(p)


def _run_demo(args: argparse.Namespace) -> int:
    from toapos.analysis.demo import run_demo

    path = run_demo(args.out, seed=args.seed, quiet=args.quiet)
    _say(args, f"toapos demo: wrote {path}")
    return 0


_add_demo.run = _run_demo
# === end demo ===

if _STUDIES:
    _add_study.run = lambda args: 0  # each study sets its own ``_run`` default
    _VERBS["study"] = _Verb("study", "reproduce the thesis's studies", _add_study)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
