"""A grouped EM program compiled once and shipped to other processes [N-80]: the loaded
executable gives the compiled program's fits bit for bit (here and in a fresh process), and
bytes that cannot be loaded -- corrupt, of another host, not ours -- are refused, the caller
then compiling the program itself (the oracle: the jitted program of the same shapes)."""

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from toapos.inference import batched, em

#: a program of its own (3 restarts, 2 groups of 128 rows): compiled first by the shipping
#: code in this process, so JAX can serialize it (an executable this process compiled twice
#: cannot be)
SIZE, COUNT, RESTARTS = 128, 2, 3


def _groups():
    rng = np.random.default_rng(80)
    return [np.where(rng.random((n, 1)) < 0.3, 15.0 + rng.normal(0, 4, (n, 1)),
                     rng.normal(0, 2, (n, 1))) for n in (100, 128)]


def _fit(groups):
    return batched.fit_em_groups(groups, 2, num_restarts=RESTARTS, bucket=SIZE, batch=COUNT)


def _numbers(fits) -> list:
    """Every number of the fits (not the timing) as plain Python values."""
    return [json.loads(json.dumps({k: np.asarray(v, dtype=float).tolist()
                                   if k not in ("num_iterations", "converged") else v
                                   for k, v in f.items() if k != "seconds"}, default=float))
            for f in fits]


@pytest.fixture(scope="module")
def shipped():
    """``(bytes, digest, the fits of the jitted program)``, no exported programs [N-76]."""
    mp = pytest.MonkeyPatch()
    mp.setattr(em, "export_dir", lambda: None)
    mp.setattr(em, "_LOADED", {})
    mp.setattr(em, "_SHIPPED", {})
    blob = batched.compile_em_groups(SIZE, COUNT, 1, 2, num_restarts=RESTARTS)
    assert isinstance(blob, bytes) and len(em._LOADED) == 1
    digest = next(iter(em._LOADED))
    em._LOADED.clear()
    want = _numbers(_fit(_groups()))  # the jitted program (compiled here, not loaded)
    yield blob, digest, want
    mp.undo()


def test_a_loaded_program_gives_the_compiled_fits_without_compiling(shipped, monkeypatch):
    blob, digest, want = shipped
    monkeypatch.setattr(em, "_LOADED", {})
    assert em.load_program(blob) == digest and em.has_program(digest)

    def no_compile(*args, **kwargs):
        raise AssertionError("the program was compiled, not loaded")

    monkeypatch.setattr(batched, "_fit_em_batch_jit", no_compile)
    assert _numbers(_fit(_groups())) == want  # bit for bit
    assert em.load_program(blob) == digest  # already here: nothing loaded again
    # a process that loaded it ships the bytes it came in (nothing compiled)
    monkeypatch.setattr(em, "_SHIPPED", {})
    assert em.load_program(blob) == digest
    monkeypatch.setattr(em, "_LOADED", {})
    assert em.load_program(blob) == digest and em._SHIPPED == {digest: blob}
    assert batched.compile_em_groups(SIZE, COUNT, 1, 2, num_restarts=RESTARTS) == blob


def test_a_fresh_process_loads_it_and_gets_the_same_fits(shipped, tmp_path):
    """Another process (a Dask worker) that has run no JAX program: the executable needs the
    LAPACK kernels initialised first (without, the call crashed the process)."""
    blob, digest, want = shipped
    (tmp_path / "program.bin").write_bytes(blob)
    code = (
        "import json, sys, jax; jax.config.update('jax_enable_x64', True)\n"
        "sys.path.insert(0, sys.argv[2])\n"
        "import test_batched_ship as t\n"
        "from toapos.inference import batched, em\n"
        "digest = em.load_program(open(sys.argv[1], 'rb').read())\n"
        "batched._fit_em_batch_jit = None  # a call would raise: loaded, not compiled\n"
        "print(json.dumps([digest, t._numbers(t._fit(t._groups()))]))\n")
    env = {**os.environ, "TOAPOS_NO_CACHE": "1"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "program.bin"),
                          os.path.dirname(__file__)], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    got_digest, got = json.loads(out.stdout.splitlines()[-1])
    assert got_digest == digest and got == want


def _with_body(blob: bytes, body: bytes, host: bytes | None = None) -> bytes:
    head = blob[len(em._SHIP_FORMAT):].split(b"\n", 3)
    return (em._SHIP_FORMAT + head[0] + b"\n" + (head[1] if host is None else host) + b"\n"
            + hashlib.sha256(body).hexdigest().encode() + b"\n" + body)


def test_bytes_that_cannot_be_loaded_are_refused_and_the_program_is_compiled(shipped,
                                                                             monkeypatch):
    blob, digest, want = shipped
    monkeypatch.setattr(em, "_LOADED", {})
    body = blob[len(em._SHIP_FORMAT):].split(b"\n", 3)[3]
    flipped = bytearray(blob)
    flipped[-1000] ^= 0xFF
    other_host = hashlib.sha256(b"another CPU").hexdigest().encode()
    for bad in (None, b"", b"not a program", blob[: len(blob) // 2], bytes(flipped),
                _with_body(blob, body, host=other_host),  # another machine / CPU flags
                _with_body(blob, b"garbage"),  # a valid checksum, bytes JAX cannot read
                _with_body(blob, body[:-5000])):  # a truncated executable, re-checksummed
        assert em.load_program(bad) is None
    assert em._LOADED == {}
    assert _numbers(_fit(_groups())) == want  # compiled here (jit), the same fits


def test_the_client_looks_up_the_key_the_workers_compile_under(shipped, monkeypatch):
    """The Dask engine's client skips the compile task of a program an earlier run exported
    into the cache [N-76]: it must look under the very key the compiled program has."""
    _, digest, _ = shipped
    seen = []

    def stored(name, args, *, static, compiler_options=None):
        seen.append(em.program_key(name, args, static=static, compiler_options=compiler_options))
        return False

    monkeypatch.setattr(em, "exported_stored", stored)
    assert not batched.em_groups_stored(SIZE, COUNT, 1, 2, num_restarts=RESTARTS)
    assert seen == [digest]
