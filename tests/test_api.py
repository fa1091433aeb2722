"""The curated public API (docs/interfaces.md, "Python API") resolves, lazily."""

import importlib
import re
import subprocess
import sys
from pathlib import Path

import toapos


def test_every_exported_name_is_the_object_where_it_is_defined():
    """Each public name is the function or class of that name in the module that defines it
    (its ``__module__``): no copy, no stale alias, no object bound under another name."""
    assert toapos.__all__[0] == "__version__" and len(toapos.__all__) > 20
    for name in toapos.__all__[1:]:
        obj = getattr(toapos, name)
        assert obj.__name__ == name and obj.__module__.startswith("toapos."), name
        assert getattr(importlib.import_module(obj.__module__), obj.__qualname__) is obj, name
    assert dir(toapos) == sorted(toapos.__all__)


def test_docs_list_exactly_the_exported_names():
    """docs/interfaces.md, "Python API": its table names every export, and only those."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "interfaces.md").read_text("utf-8")
    section = text.split("## Python API", 1)[1].split("\n## ", 1)[0]
    rows = [line.split("|")[2] for line in section.splitlines() if line.startswith("| ")][1:]
    documented = [name for row in rows for name in re.findall(r"`(\w+)`", row)]
    assert sorted(documented) == toapos.__all__[1:]


def test_unknown_attribute_is_an_attribute_error():
    import pytest

    with pytest.raises(AttributeError):
        toapos.no_such_thing  # noqa: B018


def test_import_is_lazy():
    code = "import sys, toapos; print('jax' in sys.modules, 'pandas' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
