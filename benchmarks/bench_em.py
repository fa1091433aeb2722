"""EM on 1,000,000 one-dimensional errors, K = 3, exactly 100 iterations, one start.

Compares, on the same data, from the same start, in the same process:

* toapos EM (compiled as the fitters compile it, ``em.em_jit`` [N-74]; the fused 1-D step: one
  blocked pass per iteration accumulating the sufficient statistics), float64 and float32
  (compile time reported apart from run time);
* scikit-learn ``GaussianMixture(max_iter=100, tol=0, n_init=1)`` with the same initial weights,
  means and precisions;
* a plain NumPy EM (``tests/reference/numpy_em.py::em_1d``).

* the exponential floor: 3 exps per point per iteration (with the squares and the sums), the
  same 100 iterations in one compiled loop (:func:`_exp_floor`).

Reports wall times and the ratios sklearn / toapos and NumPy / toapos (issue 12 item 1: >= 25x;
>= 2x), toapos / the floor (target ~3x), CPU times (all threads), and the largest parameter
difference between the implementations (they compute the same iterates; float32 is checked
against float64).

Converged fits (issue 12 item 1's second target): ``toapos.fit_mixture(x, 3)`` at its defaults
(4 restarts, k-means++ and random starts alternately, tol exp(-6) on the log-likelihood, at
most 100 iterations; with and without the outlier background) against scikit-learn converging
from its own k-means start (``tol=1e-6``, ``max_iter=1000``, one start): the time ratio
(target >= 5x; toapos's compiling first call reported apart) and the log-likelihoods of the
fitted densities on the data (target: toapos's at least scikit-learn's).
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

from benchmarks._common import timed, write_result

NUM_ITER = 100


def _data(n: int, seed: int = 0) -> np.ndarray:
    """LOS noise, multipath and NLOS errors [m] (a campaign-like 3-component mixture)."""
    rng = np.random.default_rng(seed)
    z = rng.choice(3, size=n, p=[0.6, 0.3, 0.1])
    loc, scale = np.array([0.0, 4.0, 25.0]), np.array([3.0, 6.0, 15.0])
    return loc[z] + scale[z] * rng.standard_normal(n)


def _start(x: np.ndarray):
    w = np.full(3, 1 / 3)
    mu = np.quantile(x, [0.1, 0.5, 0.9])
    var = np.full(3, np.var(x))
    return w, mu, var


def main(quick: bool = False) -> dict:
    import jax
    import jax.numpy as jnp

    from toapos.inference import em
    from toapos.models.mixture import MixtureParams

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from reference.numpy_em import em_1d

    n = 20_000 if quick else 1_000_000
    x = _data(n)
    w0, mu0, var0 = _start(x)
    reg = 1e-6
    results: dict = {"num_samples": n, "num_components": 3, "num_iterations": NUM_ITER}

    def run(dtype):
        xj = jnp.asarray(x, dtype)
        p0 = MixtureParams(jnp.asarray(w0, dtype), jnp.asarray(mu0[:, None], dtype),
                           jnp.asarray(var0[:, None, None], dtype))
        f = em.em_jit(lambda xx, p: em.run_em(xx, p, max_iter=NUM_ITER, tol=-jnp.inf,
                                              reg_covar=reg))  # the fitters' build [N-74]
        t = timed(f, xj, p0, repeats=2)
        c0 = time.process_time()  # one more call: CPU time of all threads
        jax.block_until_ready(f(xj, p0))
        t["cpu_s"] = time.process_time() - c0
        res = t["result"]
        assert int(res.num_iterations) == NUM_ITER
        return t, res

    t64, r64 = run(jnp.float64)
    t32, r32 = run(jnp.float32)
    floor = _exp_floor(jnp.asarray(x), em.em_jit)
    mu64 = np.asarray(r64.params.means).ravel()
    var64 = np.asarray(r64.params.covariances).ravel()

    t0 = time.perf_counter()
    wn, mun, varn, _ = em_1d(x, w0, mu0, var0, NUM_ITER, reg)
    numpy_s = time.perf_counter() - t0

    from sklearn.mixture import GaussianMixture

    gm = GaussianMixture(3, covariance_type="full", max_iter=NUM_ITER, tol=0.0, n_init=1,
                         reg_covar=reg, weights_init=w0, means_init=mu0[:, None],
                         precisions_init=(1.0 / var0)[:, None, None])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        gm.fit(x[:, None])
        sklearn_s = time.perf_counter() - t0
    assert gm.n_iter_ == NUM_ITER

    results.update({
        "toapos_f64_run_s": t64["run_s"],
        "toapos_f64_compile_s": max(t64["first_call_s"] - t64["run_s"], 0.0),
        "toapos_f32_run_s": t32["run_s"],
        "toapos_f32_compile_s": max(t32["first_call_s"] - t32["run_s"], 0.0),
        "sklearn_s": sklearn_s,
        "numpy_s": numpy_s,
        "ratio_sklearn_over_toapos_f64": sklearn_s / t64["run_s"],
        "ratio_numpy_over_toapos_f64": numpy_s / t64["run_s"],
        "ratio_sklearn_over_toapos_f32": sklearn_s / t32["run_s"],
        "ratio_numpy_over_toapos_f32": numpy_s / t32["run_s"],
        "exp_floor_s": floor["run_s"],
        "exp_floor_cpu_s": floor["cpu_s"],
        "toapos_f64_cpu_s": t64["cpu_s"],
        "ratio_toapos_f64_over_exp_floor": t64["run_s"] / floor["run_s"],
        "ratio_toapos_f32_over_exp_floor": t32["run_s"] / floor["run_s"],
        "max_abs_mean_diff_vs_sklearn_m": float(np.max(np.abs(mu64 - gm.means_.ravel()))),
        "max_abs_mean_diff_vs_numpy_m": float(np.max(np.abs(mu64 - mun))),
        "max_rel_var_diff_vs_numpy": float(np.max(np.abs(var64 / varn - 1))),
        "max_abs_mean_diff_f32_vs_f64_m": float(np.max(np.abs(
            np.asarray(r32.params.means, np.float64).ravel() - mu64))),
        "max_rel_var_diff_f32_vs_f64": float(np.max(np.abs(
            np.asarray(r32.params.covariances, np.float64).ravel() / var64 - 1))),
        "targets": {"sklearn_ratio": 25.0, "numpy_ratio": 2.0, "exp_floor_ratio": 3.0},
        "note": "run_s = best of 2 calls after the compiling first call; the fused 1-D step "
                "makes one blocked pass per iteration (toapos.inference.em.make_em_step_1d)",
    })
    results["converged"] = _converged(x)
    write_result("bench_em", results)
    return results


def _exp_floor(x, jit) -> dict:
    """The exponential floor of one run: 3 exps per point per iteration (with the squares and
    the sums of their results), ``NUM_ITER`` iterations in one compiled loop, best of 3."""
    import jax
    import jax.numpy as jnp
    from jax import lax

    def loop(x):
        def body(_, acc):
            y = x + acc * 1e-300  # depends on the last iteration: no hoisting
            return acc + sum(jnp.sum(jnp.exp(-c * y * y)) for c in (0.5, 0.125, 0.02))
        return lax.fori_loop(0, NUM_ITER, body, jnp.zeros((), x.dtype))

    f = jit(loop)
    jax.block_until_ready(f(x))
    best = (np.inf, np.inf)
    for _ in range(3):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(f(x))
        best = min(best, (time.perf_counter() - t0, time.process_time() - c0))
    return {"run_s": best[0], "cpu_s": best[1]}


def _converged(x: np.ndarray) -> dict:
    """Default fits to convergence, toapos against scikit-learn (see the module docstring)."""
    from sklearn.mixture import GaussianMixture

    from toapos.inference.mixture_fit import fit_mixture

    gm = GaussianMixture(3, tol=1e-6, max_iter=1000, n_init=1, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        gm.fit(x[:, None])
        sklearn_s = time.perf_counter() - t0
    sk_ll = float(gm.score(x[:, None]) * x.size)
    out = {"sklearn_s": sklearn_s, "sklearn_iterations": int(gm.n_iter_),
           "sklearn_converged": bool(gm.converged_), "sklearn_log_likelihood": sk_ll,
           "target_ratio": 5.0}
    for name, outliers in (("plain", None), ("with_background", "uniform")):
        t0 = time.perf_counter()
        fit_mixture(x, 3, seed=0, outliers=outliers)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        fit = fit_mixture(x, 3, seed=0, outliers=outliers)
        run = time.perf_counter() - t0
        out[name] = {"first_call_s": first, "run_s": run,
                     "ratio_sklearn_over_toapos": sklearn_s / run,
                     "log_likelihood": float(fit.log_likelihood),
                     "log_likelihood_minus_sklearn": float(fit.log_likelihood) - sk_ll,
                     "iterations": int(fit.num_iterations), "converged": bool(fit.converged)}
    return out


if __name__ == "__main__":  # pragma: no cover
    import jax

    jax.config.update("jax_enable_x64", True)
    print(main(quick="--quick" in sys.argv))
