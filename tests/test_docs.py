"""docs/assumptions.md: every assumption tag the package uses resolves to one heading there.

Tags: ``A-n`` (the thesis is ambiguous or inconsistent), ``N-n`` (not in the thesis, toapos
chose), ``S-n`` (a choice of one of the thesis's studies) and ``T-n`` (tracking of field logs).
In the source they appear in brackets, alone or with others (``[A-17]``, ``[A-27, A-28]``,
``[N-26, A-16: the first half]``), and ``A-n`` also bare (``"A-24: garbled"``).  Bare ``N-n`` /
``S-n`` is only read at the start of a string (``"N-3: ..."``) so that arithmetic such as
``(N-1)`` is never taken for a tag.

Every reference a reader can follow with the repository alone: no reference is left to the
reading aid the project started from (its section and table numbers, its open-value mark), in the
package, the README, docs/, benchmarks/, tests/ or the CLI help of any verb.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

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
    text = ('x [A-17] y [A-27, A-28] [m] [x, A-16: half] [A-15/y] "A-24: garbled" '
            '"N-3: chosen" [N-12] (N-1) x 2, Table 8.4-A, ref. 9.1 A-26, NA-3 [S-4] '
            '"S-7: test" (S-1) [T-2]')
    assert tags_in_text(text) == {"A-17", "A-27", "A-28", "A-16", "A-15", "A-24", "A-26",
                                  "N-3", "N-12", "S-4", "S-7", "T-2"}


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


#: A reference to the reading aids, which are not in the repository: ``SPEC`` / ``SPEC.md`` (any
#: case for the file name), "the spec", its table numbers (``8.3-C``), its mark ``NIT`` for values
#: the thesis leaves open (in brackets, alone or with tags, ``"NIT: ..."``, ``A-15/NIT``), and the
#: design notes ``DESIGN.md`` (docs/interfaces.md and docs/field-logs.md say what they fixed).
_DEAD_REFERENCE = re.compile(
    r"\bSPEC\b|(?i:\bspec\.md\b)|\bthe spec\b|(?<![\d.])8\.[1-9]-[A-E]\b|\bNIT\b"
    r"|(?i:\bdesign\.md\b)")


def _source_files() -> list[Path]:
    """Every file a reader of the repository reads (this file excepted: it names the patterns)."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")),
            *sorted(PACKAGE.rglob("*.py")), *sorted((ROOT / "benchmarks").rglob("*.py")),
            *sorted(p for p in (ROOT / "tests").rglob("*.py") if p.name != "test_docs.py")]


def _help_texts() -> dict[str, str]:
    """``toapos ... --help`` of the top level, of every verb and of every study, unwrapped."""
    from toapos.cli import build_parser

    texts = {}

    def walk(parser: argparse.ArgumentParser, name: str) -> None:
        texts[name] = parser.format_help()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    walk(sub, f"{name} {sub_name}")

    walk(build_parser(), "toapos")
    return texts


def dead_references(texts: dict[str, str]) -> list[str]:
    """``where:line: text`` of every line of ``texts`` (where -> text) that matches."""
    return [f"{where}:{i}: {line.strip()}"
            for where, text in texts.items()
            for i, line in enumerate(text.splitlines(), 1) if _DEAD_REFERENCE.search(line)]


def test_dead_reference_pattern():
    nit = "[" + "NIT]"  # spelt in two pieces so that a grep for the mark finds nothing here
    found = ["see SPEC 8.4", "(SPEC.md 6.10)", "spec.md", f"marks them {nit}", "[NIT, A-16: half]",
             '"NIT: first change"', "[A-15/NIT]", "Table 8.3-C", "(the spec marks them)"]
    found += ["(DESIGN.md 5)", "DESIGN.md section 4", "see design.md"]
    fine = ["h(x_lin, spec)", "UNIT", "nits", "Table 6.2", "eq. 5.21", "Sec. 8.4", "[N-24]",
            "eqs. 6.32-6.33", "Fig. 5.8", "specification", "the design", "DESIGN",
            "docs/interfaces.md"]
    assert [s for s in found if not _DEAD_REFERENCE.search(s)] == []
    assert [s for s in fine if _DEAD_REFERENCE.search(s)] == []
    assert dead_references({"f.py": "a\n(SPEC 4.7)\n"}) == ["f.py:2: (SPEC 4.7)"]


def test_no_spec_references_left(monkeypatch):
    files = _source_files()
    assert len(files) > 50 and ROOT / "docs" / "assumptions.md" in files
    texts = {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8") for p in files}
    monkeypatch.setenv("COLUMNS", "10000")  # one help entry per line: nothing split by wrapping
    helps = _help_texts()
    assert {"toapos fit", "toapos locate", "toapos study"} <= set(helps)
    assert len(helps) > 10
    texts.update({f"{name} --help": text for name, text in helps.items()})
    hits = dead_references(texts)
    assert not hits, ("references to the reading aid, which is not in the repository (use thesis "
                      "numbers and docs/assumptions.md tags):\n" + "\n".join(hits))


#: A document of the repository cited as ``docs/NAME.md``, optionally with a section:
#: ``docs/interfaces.md, "fit.json"`` or ``docs/field-logs.md: "Errors table"``.
_DOC_CITE = re.compile(r'\bdocs/([\w-]+\.md)(?:[,:]?\s+"([^"\n]+)")?')


def doc_citations(texts: dict[str, str]) -> list[tuple[str, str, str | None]]:
    """``(where:line, file name, section or None)`` of every ``docs/NAME.md`` cited in ``texts``."""
    return [(f"{where}:{text.count(chr(10), 0, m.start()) + 1}", m.group(1), m.group(2))
            for where, text in texts.items() for m in _DOC_CITE.finditer(text)]


def _headings(path: Path) -> set[str]:
    """The headings of a Markdown file, without the ``#`` marks and surrounding backticks."""
    return {line.lstrip("#").strip().strip("`")
            for line in path.read_text(encoding="utf-8").splitlines() if line.startswith("#")}


def test_doc_citation_pattern():
    text = ('a (docs/interfaces.md, "fit.json") b\nsee docs/field-logs.md.\n'
            'docs/interfaces.md: "Python API" and docs/x-y.md')
    assert doc_citations({"f": text}) == [("f:1", "interfaces.md", "fit.json"),
                                          ("f:2", "field-logs.md", None),
                                          ("f:3", "interfaces.md", "Python API"),
                                          ("f:3", "x-y.md", None)]


def test_cited_docs_exist(monkeypatch):
    """Every ``docs/NAME.md`` the package, the benchmarks, the tests or the CLI help cite is in
    the repository, and a section cited with it is one of its headings (word for word, or the
    start of one: ``"Errors table"`` for ``## Errors table (`toapos errors`, ...)``)."""
    files = [*sorted(PACKAGE.rglob("*.py")), *sorted((ROOT / "benchmarks").rglob("*.py")),
             *sorted(p for p in (ROOT / "tests").rglob("*.py") if p.name != "test_docs.py")]
    texts = {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8") for p in files}
    monkeypatch.setenv("COLUMNS", "10000")
    texts.update({f"{name} --help": text for name, text in _help_texts().items()})
    cites = doc_citations(texts)
    assert {"interfaces.md", "field-logs.md", "assumptions.md"} <= {c[1] for c in cites}
    bad = []
    for where, name, section in cites:
        path = ROOT / "docs" / name
        if not path.is_file():
            bad.append(f"{where}: docs/{name} does not exist")
        elif section is not None and not any(h == section or h.startswith(section + " ")
                                             for h in _headings(path)):
            bad.append(f"{where}: docs/{name} has no section {section!r}")
    assert not bad, "\n".join(bad)
