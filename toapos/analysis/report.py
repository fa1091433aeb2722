"""Assemble a readable ``report.md`` with PNG figures (demo, compare, studies).

A :class:`Report` collects blocks in order; each room of the package adds its own section to the
same report.  Figures are saved atomically under ``figures/`` beside ``report.md``, and the report
itself is written atomically by :meth:`Report.write`.

Example:
    >>> rep = Report("out", "toapos demo")          # doctest: +SKIP
    >>> rep.heading("Errors"); rep.text("Per-role statistics.")
    >>> rep.table(frame); rep.figure(fig, "errors_hist", "Histogram of errors")
    >>> rep.write()
"""

from __future__ import annotations

import math
from pathlib import Path

from toapos.io import atomic_path, write_text

__all__ = ["Report", "markdown_table"]


def _fmt(value, floatfmt: str) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "–"
        return format(value, floatfmt)
    try:  # numpy scalars
        import numpy as np

        if isinstance(value, np.integer):
            return str(int(value))
        if isinstance(value, np.floating):
            return _fmt(float(value), floatfmt)
        if isinstance(value, np.bool_):
            return _fmt(bool(value), floatfmt)
    except ImportError:  # pragma: no cover
        pass
    return str(value)


def markdown_table(rows, columns=None, floatfmt: str = ".4g") -> str:
    """Render a DataFrame, or a list of dicts, as a GitHub-flavoured markdown table."""
    if hasattr(rows, "to_dict"):  # pandas DataFrame
        columns = list(rows.columns) if columns is None else list(columns)
        rows = rows.to_dict(orient="records")
    rows = list(rows)
    if columns is None:
        columns = list(rows[0].keys()) if rows else []
    head = "| " + " | ".join(str(c) for c in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(_fmt(r.get(c, ""), floatfmt) for c in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


class Report:
    """An ordered markdown report with figures, written atomically into ``out_dir``.

    Args:
        out_dir: directory that receives ``report.md`` and ``figures/*.png``.
        title: the level-1 heading.
    """

    def __init__(self, out_dir: str | Path, title: str):
        self.out_dir = Path(out_dir)
        self.title = title
        self.blocks: list[str] = []
        self.figures: list[Path] = []

    def heading(self, text: str, level: int = 2) -> None:
        """Add a heading (level 2 by default: one per section)."""
        self.blocks.append("#" * level + " " + text)

    def text(self, markdown: str) -> None:
        """Add a paragraph of markdown."""
        self.blocks.append(markdown.strip())

    def table(self, rows, columns=None, floatfmt: str = ".4g") -> None:
        """Add a table from a DataFrame or a list of dicts."""
        self.blocks.append(markdown_table(rows, columns, floatfmt))

    def figure(self, fig, name: str, caption: str, dpi: int = 110) -> Path:
        """Save a matplotlib figure as ``figures/NAME.png`` (atomically), close it, embed it."""
        import matplotlib.pyplot as plt

        path = self.out_dir / "figures" / f"{name}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
        plt.close(fig)
        self.figures.append(path)
        self.blocks.append(f"![{caption}](figures/{name}.png)\n\n*{caption}*")
        return path

    def render(self) -> str:
        """Return the whole report as markdown text."""
        return "\n\n".join([f"# {self.title}", *self.blocks]) + "\n"

    def write(self) -> Path:
        """Write ``report.md`` atomically and return its path."""
        return write_text(self.out_dir / "report.md", self.render())
