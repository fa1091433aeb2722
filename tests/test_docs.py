"""docs/assumptions.md: every assumption tag the package uses resolves to one heading there.

Tags: ``A-n`` (the thesis is ambiguous or inconsistent), ``N-n`` (not in the thesis, toapos
chose) and ``S-n`` (a choice of one of the thesis's studies).  In the source they appear in
brackets, alone or with others (``[A-17]``, ``[A-27, A-28]``, ``[NIT, A-16: the first half]``),
and ``A-n`` also bare (``"A-24: garbled"``).  ``[NIT]`` itself is not a tag.  Bare ``N-n`` /
``S-n`` is only read at the start of a string (``"N-3: ..."``) so that arithmetic such as
``(N-1)`` is never taken for a tag.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "assumptions.md"
PACKAGE = ROOT / "toapos"

_BRACKET = re.compile(r"\[([^\[\]\n]*)\]")
_TAG = re.compile(r"(?<![\w.-])([ANST])-(\d+)(?![\w.])")
_BARE_A = re.compile(r"(?<![\w.-])A-(\d+)(?![\w.])")
_STRING_N = re.compile(r"""["']([NST])-(\d+)(?![\w.])""")
_HEADING = re.compile(r"^### ([ANST]-\d+) — \S", re.MULTILINE)
_ANCHOR = re.compile(r'<a id="([^"]+)"></a>')
_LINK = re.compile(r"\]\(#([^)]+)\)")


def tags_in_text(text: str) -> set[str]:
    """The ``A-n`` / ``N-n`` / ``S-n`` tags used in ``text`` (see the module docstring)."""
    tags = set()
    for group in _BRACKET.findall(text):
        tags.update(f"{kind}-{int(num)}" for kind, num in _TAG.findall(group))
    tags.update(f"A-{int(num)}" for num in _BARE_A.findall(text))
    tags.update(f"{kind}-{int(num)}" for kind, num in _STRING_N.findall(text))
    return tags


def package_tags() -> dict[str, list[str]]:
    """Tag -> the package files (relative paths) that use it."""
    where: dict[str, list[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        for tag in tags_in_text(path.read_text(encoding="utf-8")):
            where.setdefault(tag, []).append(str(path.relative_to(ROOT)))
    return where


def heading_tags() -> list[str]:
    return _HEADING.findall(DOC.read_text(encoding="utf-8"))


def test_tag_extraction():
    text = ('x [A-17] y [A-27, A-28] [NIT] [NIT, A-16: half] [A-15/NIT] "A-24: garbled" '
            '"N-3: chosen" [N-12] (N-1) x 2, Table 8.4-A, SPEC.md 9.1 A-26, NA-3 [S-4] '
            '"S-7: test" (S-1)')
    assert tags_in_text(text) == {"A-17", "A-27", "A-28", "A-16", "A-15", "A-24", "A-26",
                                  "N-3", "N-12", "S-4", "S-7"}


def test_every_package_tag_resolves():
    used = package_tags()
    assert len(used) >= 20, "suspiciously few tags found: is the extraction broken?"
    defined = set(heading_tags())
    missing = {tag: files for tag, files in used.items() if tag not in defined}
    assert not missing, f"tags without a heading in docs/assumptions.md: {missing}"


def test_headings_unique():
    tags = heading_tags()
    dupes = sorted({t for t in tags if tags.count(t) > 1})
    assert not dupes, f"tags with more than one heading: {dupes}"


def test_anchors_and_contents_links():
    text = DOC.read_text(encoding="utf-8")
    anchors = _ANCHOR.findall(text)
    assert sorted(anchors) == sorted(heading_tags()), "every heading needs its <a id> anchor"
    missing = sorted(set(_LINK.findall(text)) - set(anchors))
    assert not missing, f"links to anchors that do not exist: {missing}"
    assert set(_LINK.findall(text)) == set(anchors), "the contents must list every entry"


def spec_references() -> list[str]:
    """``file:line: text`` of every reference to SPEC.md (outside the repository) that is left."""
    pattern = re.compile(r"\bSPEC(\.md)?\b|\bthe spec\b|(?<![\d.])8\.[1-5]-[A-E]\b")
    files = [ROOT / "README.md", *sorted(PACKAGE.rglob("*.py")),
             *sorted((ROOT / "benchmarks").rglob("*.py")),
             *sorted(p for p in (ROOT / "tests").rglob("*.py") if p.name != "test_docs.py")]
    hits = []
    for path in files:
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if pattern.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    return hits


@pytest.mark.skip(reason="enabled after the SPEC-reference sweep (issue 11)")
def test_no_spec_references_left():
    hits = spec_references()
    assert not hits, "references to SPEC.md, which is not in the repository:\n" + "\n".join(hits)
