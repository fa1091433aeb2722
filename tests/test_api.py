"""The curated public API (docs/interfaces.md, "Python API") resolves, lazily."""

import subprocess
import sys

import toapos


def test_every_exported_name_resolves():
    for name in toapos.__all__:
        assert getattr(toapos, name) is not None, name


def test_unknown_attribute_is_an_attribute_error():
    import pytest

    with pytest.raises(AttributeError):
        toapos.no_such_thing  # noqa: B018


def test_import_is_lazy():
    code = "import sys, toapos; print('jax' in sys.modules, 'pandas' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
