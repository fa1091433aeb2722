"""Layers import downward only: models <- inference <- analysis <- cli.

Every module of the package is parsed with :mod:`ast`, imports inside functions included:
``toapos.models`` imports no ``inference``/``analysis``/``cli``, ``toapos.inference`` no
``analysis``/``cli``, ``toapos.analysis`` no ``cli``, and the shared modules every layer uses
(``toapos.io``, ``toapos.constants``, ``toapos._progress``, ``toapos._cells``) import no layer at
all (else a layer would reach upward through them).  ``from toapos import name`` counts as an
import of the module that ``toapos.__getattr__`` loads ``name`` from, and
``importlib.import_module("...")`` with a literal name counts too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import toapos

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "toapos"

#: Layer of each subpackage; a module may import only layers below its own.
LAYERS = {"models": 0, "inference": 1, "analysis": 2, "cli": 3}
#: Top-level modules usable by every layer: below all of them.
SHARED = {"io", "constants", "_progress", "_cells"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, imported module)`` of every import in ``source`` (any depth), made absolute.

    ``module`` is the dotted name of the importing module (its package when ``is_package``), used
    to resolve relative imports.  ``from A import b`` yields ``A.b`` (``b`` may be a submodule);
    for ``from toapos import name`` of a lazily exported name, the module it is exported from.
    """
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            for alias in node.names:
                if target == "toapos" and alias.name in toapos._EXPORTS:
                    found.append((node.lineno, toapos._EXPORTS[alias.name]))
                else:
                    found.append((node.lineno, f"{target}.{alias.name}"))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value))
    return sorted(found)


def layer(module: str) -> int | None:
    """Layer of a ``toapos`` module (-1 for the shared modules), None outside the layers."""
    parts = module.split(".")
    if parts[0] != "toapos" or len(parts) < 2:
        return None
    if parts[1] in SHARED:
        return -1
    return LAYERS.get(parts[1])


def upward_imports() -> list[str]:
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        name = module_name(path)
        own = layer(name)
        if own is None:
            continue
        for line, target in imports(path.read_text(encoding="utf-8"), name,
                                    path.name == "__init__.py"):
            other = layer(target)
            if other is not None and other > own:
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {target}")
    return bad


def test_import_extraction():
    source = ("import numpy as np\n"
              "from toapos.models import noise\n"
              "def f():\n"
              "    from ..analysis.diagnostics import summary_table\n"
              "    from . import kalman\n"
              "    from toapos import track\n"
              "    return importlib.import_module('toapos.cli.fit')\n")
    assert imports(source, "toapos.inference.fit_result") == [
        (1, "numpy"), (2, "toapos.models.noise"), (4, "toapos.analysis.diagnostics.summary_table"),
        (5, "toapos.inference.kalman"), (6, "toapos.analysis.track"), (7, "toapos.cli.fit")]
    assert imports("from .em import fit_em\n", "toapos.inference", is_package=True) == [
        (1, "toapos.inference.em.fit_em")]
    assert [layer(m) for m in ("toapos.models.noise", "toapos.inference", "toapos.cli.fit",
                               "toapos.io", "toapos", "numpy")] == [0, 1, 3, -1, None, None]


def test_layers_import_downward_only():
    names = {module_name(p) for p in PACKAGE.rglob("*.py")}
    assert {"toapos.models.noise", "toapos.inference.fit_result", "toapos.cli.fit"} <= names
    bad = upward_imports()
    assert not bad, ("upward imports (layers: models <- inference <- analysis <- cli; io, "
                     "constants, _progress, _cells below all):\n" + "\n".join(bad))


#: The modules that may import matplotlib: the figures, and the two PNG writers (saving only).
FIGURE_MODULES = {"toapos.analysis.plots", "toapos.analysis.report", "toapos.cli._shared"}


def test_figures_are_drawn_in_one_module():
    drawing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        name = module_name(path)
        for line, target in imports(path.read_text(encoding="utf-8"), name,
                                    path.name == "__init__.py"):
            if target.split(".")[0] == "matplotlib" and name not in FIGURE_MODULES:
                drawing.append(f"{path.relative_to(ROOT)}:{line}: imports {target}")
    assert not drawing, "figures belong in toapos/analysis/plots.py:\n" + "\n".join(drawing)
    # the writers only save and close: no axes are drawn outside plots.py
    for name in FIGURE_MODULES - {"toapos.analysis.plots"}:
        source = (ROOT / (name.replace(".", "/") + ".py")).read_text(encoding="utf-8")
        assert "subplots" not in source and ".plot(" not in source, name
