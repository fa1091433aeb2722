"""The CLI's persistent compilation cache: where it lives, how it is turned off, that it is used."""

import jax
import jax.numpy as jnp
import pytest
from jax.experimental.compilation_cache import compilation_cache as cc

from toapos import cli


def test_cache_directory_precedence(monkeypatch, tmp_path):
    # the test suite itself runs with the cache off (conftest)
    assert cli.compilation_cache_dir() is None
    monkeypatch.setenv("TOAPOS_NO_CACHE", "0")
    monkeypatch.delenv("TOAPOS_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.compilation_cache_dir() == tmp_path / "xdg" / "toapos" / "jax"
    monkeypatch.setenv("TOAPOS_CACHE_DIR", str(tmp_path / "mine"))
    assert cli.compilation_cache_dir() == tmp_path / "mine"
    for off in ("1", "yes", "true"):
        monkeypatch.setenv("TOAPOS_NO_CACHE", off)
        assert cli.compilation_cache_dir() is None


_CACHE_SETTINGS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                   "jax_persistent_cache_min_entry_size_bytes")


@pytest.fixture
def restore_cache_config():
    before = {name: getattr(jax.config, name) for name in _CACHE_SETTINGS}
    yield
    for name, value in before.items():
        jax.config.update(name, value)
    cc.reset_cache()


def test_enabled_cache_writes_compiled_programs(monkeypatch, tmp_path, restore_cache_config):
    """Even a program that compiles in milliseconds is written (min compile time 0)."""
    monkeypatch.delenv("TOAPOS_NO_CACHE", raising=False)
    monkeypatch.setenv("TOAPOS_CACHE_DIR", str(tmp_path / "c"))
    cc.reset_cache()
    cli._enable_compilation_cache()
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    jax.jit(lambda x: jnp.sin(x) * 3.25 + 17.0)(jnp.arange(7.0)).block_until_ready()
    assert any(p.is_file() for p in (tmp_path / "c").rglob("*"))


def test_uncreatable_directory_leaves_the_cache_off(monkeypatch, tmp_path, restore_cache_config):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.delenv("TOAPOS_NO_CACHE", raising=False)
    monkeypatch.setenv("TOAPOS_CACHE_DIR", str(blocker / "jax"))
    before = jax.config.jax_compilation_cache_dir  # None, or the test run's shared cache
    cli._enable_compilation_cache()
    assert jax.config.jax_compilation_cache_dir == before
