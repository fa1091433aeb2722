"""``toapos demo``: the whole toolkit on a built-in simulated campaign, as one report.

The demo simulates the default drive-test campaign with a fixed seed, reads it back through the
field-log reader (exactly what a user's log goes through), computes the per-measurement errors,
and then lets each room of the package add its section to one ``report.md``:

1. errors      — per-role error statistics, histograms, the drive map with NLOS segments;
2. mixtures    — NLOS error mixtures per role: K by BIC, EM / Gibbs / QB / NUTS compared, PPCs;
3. positioning — Gaussian NLS against robust ML with the fitted mixture, error CDFs;
4. tracking    — EKF with all stations against the two-station filter bank.

Each section is a function ``add_section(report, ctx)`` in ``toapos.analysis.demo_sections.NAME``;
sections hand results to later ones through ``ctx.shared``.
"""

from __future__ import annotations

import importlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from toapos.analysis.report import Report

__all__ = ["DemoContext", "SECTIONS", "run_demo"]

#: The report's sections, in order (modules of ``toapos.analysis.demo_sections``).
SECTIONS: tuple[str, ...] = ("errors", "mixtures", "positioning", "tracking")

#: The seed of the embedded default campaign.
DEMO_SEED = 2017


@dataclass
class DemoContext:
    """What every demo section sees.

    Attributes:
        out_dir: the demo's output directory (report.md, figures/, campaign/).
        seed: seed for the sections' own random choices.
        quiet: no progress bars or chatter when True.
        log: the simulated campaign read back by :func:`toapos.io.read_log`.
        meta: the campaign's meta.json (every generating parameter).
        errors: :func:`toapos.io.errors_from_log` of ``log``.
        shared: results handed to later sections (e.g. ``"error_model"``).
    """

    out_dir: Path
    seed: int
    quiet: bool
    log: Any
    meta: dict
    errors: Any
    shared: dict = field(default_factory=dict)


def _available_sections() -> list[tuple[str, Any]]:
    out = []
    for name in SECTIONS:
        try:
            mod = importlib.import_module(f"toapos.analysis.demo_sections.{name}")
        except ModuleNotFoundError as err:
            if err.name == f"toapos.analysis.demo_sections.{name}":
                continue
            raise
        out.append((name, mod.add_section))
    return out


def run_demo(out_dir: str | Path = "demo-output", *, seed: int = 0, quiet: bool = False) -> Path:
    """Run the demo into ``out_dir`` and return the path of ``report.md``."""
    from toapos.analysis.campaign import write_campaign
    from toapos.io import errors_from_log, read_log, write_table
    from toapos.models.campaign import CampaignConfig, simulate_campaign

    out = Path(out_dir)
    camp_dir = out / "campaign"
    t0 = time.perf_counter()
    campaign = simulate_campaign(CampaignConfig(), seed=DEMO_SEED)
    write_campaign(campaign, camp_dir)
    log = read_log(camp_dir / "measurements.csv", camp_dir / "stations.csv")
    meta = json.loads((camp_dir / "meta.json").read_text())
    errors = errors_from_log(log)
    write_table(camp_dir / "errors.csv", errors)

    ctx = DemoContext(out_dir=out, seed=seed, quiet=quiet, log=log, meta=meta, errors=errors)
    report = Report(out, "toapos demo")
    report.text(
        "Everything below was computed by `toapos demo` on a built-in simulated drive-test "
        f"campaign (seed {DEMO_SEED}), modelled on the thesis's Kista campaign: "
        f"{len(log.stations)} sites, {len(log.measurements)} measurements. The campaign files "
        "are in `campaign/` (measurements.csv, stations.csv, meta.json, errors.csv), so every "
        "step can be re-run with the CLI on them."
    )
    timings = []
    for name, add_section in _available_sections():
        t1 = time.perf_counter()
        if not quiet:
            import sys

            print(f"toapos demo: section {name} ...", file=sys.stderr, flush=True)
        add_section(report, ctx)
        timings.append({"section": name, "seconds": time.perf_counter() - t1})
    report.heading("Run")
    report.text(f"Total wall time {time.perf_counter() - t0:.1f} s; per section:")
    report.table(timings, floatfmt=".1f")
    return report.write()
