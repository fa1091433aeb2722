"""Two builds of a compiled program: without LLVM's optimisation for small inputs [N-50].

On the CPU, XLA's compile of toapos's programs is mostly LLVM code generation of their many
small kernels; with ``xla_backend_optimization_level=0`` it takes ~40-50 % less CPU time and
the program runs ~2-4x slower -- a good trade for a program that runs once on a few thousand
rows (a first run of ``toapos fit`` on a field log, every test), a bad one for the EM step of a
10^6-row fit.  :func:`dual_jit` builds both and picks one per call by the size of the inputs.
The two builds agree to round-off.
"""

from __future__ import annotations

import functools

import jax

__all__ = ["QUICK_OPTIONS", "dual_jit"]

QUICK_OPTIONS = {"xla_backend_optimization_level": 0}
"""XLA options of the quick build: LLVM's optimisation passes off [N-50]."""


def dual_jit(fn=None, *, size, limit: float, static_argnames=(), donate_argnums=()):
    """``jax.jit`` of ``fn`` built twice: :data:`QUICK_OPTIONS` when ``size(*args, **kwargs)``
    is at most ``limit``, XLA's defaults above (each build compiled on its first use) [N-50].

    Args:
        fn: the function (usable as a decorator with the keywords only).
        size: the work of a call, e.g. its rows, from the call's arguments.
        limit: the largest size of the quick build (``float("inf")``: always quick).
        static_argnames, donate_argnums: as ``jax.jit``.
    """
    if fn is None:
        return functools.partial(dual_jit, size=size, limit=limit,
                                 static_argnames=static_argnames, donate_argnums=donate_argnums)
    options = {"static_argnames": static_argnames, "donate_argnums": donate_argnums}
    full = jax.jit(fn, **options)
    quick = jax.jit(fn, compiler_options=QUICK_OPTIONS, **options)

    @functools.wraps(fn)
    def run(*args, **kwargs):
        return (quick if size(*args, **kwargs) <= limit else full)(*args, **kwargs)

    return run
