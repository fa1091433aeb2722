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


# ----------------------------------------------------------------------------------------------
# Exported programs in the cache directory [N-76]
# ----------------------------------------------------------------------------------------------


def _probe(x, background, tol):
    """A small program with the pytrees of the grouped fit's arguments and results."""
    from toapos.inference.em import EMResult
    from toapos.models.noise import MixtureParams

    p = MixtureParams(x / jnp.sum(x), x[:, None], jnp.ones((x.shape[0], 1, 1)) * background.high)
    return EMResult(p, jnp.sum(jnp.log(x)) * tol, jnp.int32(3), jnp.bool_(True), jnp.bool_(True),
                    jnp.cumsum(x), background._replace(weight=background.weight * 2.0))


@pytest.fixture
def store(monkeypatch, tmp_path):
    pytest.importorskip("flatbuffers", reason="jax.export serializes with flatbuffers")
    from toapos.inference import em

    monkeypatch.setattr(em, "export_dir", lambda: tmp_path / "exported")
    monkeypatch.setattr(em, "_CALLS", {})
    return em, tmp_path / "exported"


def _args():
    from toapos.models.noise import UniformBackground

    return (jnp.arange(1.0, 6.0), UniformBackground(jnp.float32(0.01), jnp.float32(-3.0),
                                                     jnp.float32(4.0)), 0.25)


def _same(a, b):
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert jnp.asarray(u).dtype == jnp.asarray(v).dtype
        assert jnp.array_equal(u, v, equal_nan=True)
    assert jax.tree.structure(a) == jax.tree.structure(b)


def test_exported_program_is_stored_and_called_without_tracing(store, monkeypatch):
    """The first call exports and stores the program; a new process (here: the in-process table
    emptied) reads it back and never traces the function; same results as the function."""
    em, root = store
    args = _args()
    want = jax.jit(_probe)(*args)
    _same(em.exported_call("probe", _probe, args, static={}), want)
    (entry,) = root.iterdir()
    monkeypatch.setattr(em, "_CALLS", {})

    def no_trace(*a, **k):
        raise AssertionError("traced again")

    monkeypatch.setattr(jax.export, "export", no_trace)
    _same(em.exported_call("probe", _probe, args, static={}), want)
    # other shapes, other static options: other entries (and here: traced)
    with pytest.raises(AssertionError, match="traced again"):
        em.exported_call("probe", _probe, (jnp.arange(1.0, 8.0), *args[1:]), static={})
    with pytest.raises(AssertionError, match="traced again"):
        em.exported_call("probe", _probe, args, static={"k": 2})


@pytest.mark.parametrize("damage", ["flipped", "truncated", "other_key", "garbage", "empty"])
def test_corrupt_or_stale_entry_is_traced_again(store, monkeypatch, damage):
    """An entry with a bad checksum, cut short, stored under another key or not an export at
    all is never deserialised: the program is traced, exported and stored again."""
    em, root = store
    args = _args()
    want = jax.jit(_probe)(*args)
    em.exported_call("probe", _probe, args, static={})
    (entry,) = root.iterdir()
    blob = bytearray(entry.read_bytes())
    if damage == "flipped":
        blob[-10] ^= 0xFF
    elif damage == "truncated":
        blob = blob[: len(blob) // 2]
    elif damage == "other_key":  # a valid entry of another program copied to this name
        em.exported_call("probe", _probe, args, static={"k": 2})
        other = next(p for p in root.iterdir() if p != entry)
        blob = bytearray(other.read_bytes())
    elif damage == "garbage":
        blob = bytearray(b"\x00\x01" * 100)
    else:
        blob = bytearray()
    entry.write_bytes(bytes(blob))
    monkeypatch.setattr(em, "_CALLS", {})
    exports = []
    real = jax.export.export
    monkeypatch.setattr(jax.export, "export", lambda f: exports.append(1) or real(f))
    _same(em.exported_call("probe", _probe, args, static={}), want)
    assert exports == [1]
    digest = em._export_key("probe", args, {}, None)
    assert em._read_exported(entry, digest, args) is not None  # stored again, valid


def test_export_directory_follows_the_compilation_cache(monkeypatch, tmp_path):
    """Exported programs live beside JAX's persistent cache, and not at all without one."""
    from toapos.inference import em

    before = jax.config.jax_compilation_cache_dir  # None, or the test run's shared cache
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "c"))
        assert em.export_dir() == tmp_path / "c" / em.EXPORT_SUBDIR
        jax.config.update("jax_compilation_cache_dir", None)
        assert em.export_dir() is None
        assert em.exported_call("probe", _probe, _args(), static={}) is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    monkeypatch.setattr(em, "_can_serialize", lambda: False)  # no flatbuffers: no export
    monkeypatch.setattr(em, "export_dir", lambda: tmp_path / "e")
    assert em.exported_call("probe", _probe, _args(), static={}) is None
    assert not (tmp_path / "e").exists()


@pytest.mark.slow  # two compilations of the grouped program: ~20-40 s
def test_grouped_fit_through_its_exported_program_equals_the_compiled_one(store):
    """fit_em_batch with the cache on (the exported program) gives the arrays of the plain
    compiled program, bit for bit."""
    import numpy as np

    from toapos.inference import batched

    em, root = store
    rng = np.random.default_rng(5)
    groups = [np.concatenate([rng.normal(0, 1, n - 20), rng.normal(5, 2, 20)])[:, None]
              for n in (50, 64)]
    x, w = batched._padded(groups, 64, 2)
    reg, bg, far = batched.host_setup(x, w)
    kwargs = dict(num_components=2, screen_iter=3, row_tol=1e-6, reg_covar=reg, background=bg,
                  gross=far)
    key = batched.host_key(0)
    got = batched.fit_em_batch(key, x, w, **kwargs)
    assert len(list(root.iterdir())) == 1
    with pytest.MonkeyPatch.context() as m:
        m.setattr(em, "export_dir", lambda: None)
        want = batched.fit_em_batch(key, x, w, **kwargs)
    _same(got, want)
