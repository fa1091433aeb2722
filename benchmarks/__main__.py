"""Run every ``benchmarks/bench_*.py`` (or those named on the command line) and print a summary.

Each module defines ``main(quick: bool) -> dict`` and writes its own results file via
``benchmarks._common.write_result``.  ``python -m benchmarks --quick`` runs tiny sizes.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys

import jax

jax.config.update("jax_enable_x64", True)


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks")
    parser.add_argument("names", nargs="*", help="benchmark modules to run (default: all)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    args = parser.parse_args()
    import benchmarks

    names = args.names or sorted(
        m.name for m in pkgutil.iter_modules(benchmarks.__path__) if m.name.startswith("bench_")
    )
    for name in names:
        mod = importlib.import_module(f"benchmarks.{name}")
        print(f"== {name}", flush=True)
        summary = mod.main(quick=args.quick)
        print(json.dumps(summary, indent=2, default=float), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
