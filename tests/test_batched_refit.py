"""The background's weight at the end of EM [N-75]: the grouped and the single fits reach
scikit-learn's log-likelihood on the benchmark cells where they stopped short of it."""

import warnings

import jax
import numpy as np
import pytest

from toapos.inference import em
from toapos.inference.batched import fit_em_groups
from toapos.models.noise import MixtureParams

#: cells of ``bench_groups``' 10,000 x 200 log (``cell_errors(10_000, 200, seed=0)``) whose fit
#: ended 0.0006-0.0014 nats below scikit-learn's before [N-75]: the background dropped by
#: [N-45] with the Gaussians fitted beside it (113, 5853), or kept at ~0.1 % (7582, 9121)
CELLS = ("cell-000113", "cell-005853", "cell-007582", "cell-009121")

#: float round-off of a 200-term log-likelihood and the different covariance floors (scikit-
#: learn adds 1e-6, toapos 1e-6 robust sd^2 [N-25]) -- both below 1e-12 relative -- and what
#: the two stopping rules leave of the same maximum (measured <= 2.5e-7 nats on these cells,
#: 4e-10 relative); before [N-75] these cells were 1e-6 to 2.4e-6 relative below
REL_TOL = 1e-9


@pytest.fixture(scope="module")
def cells():
    from benchmarks._synthetic import cell_errors

    frame = cell_errors(10_000, 200, seed=0)
    frame = frame[frame["cell"].isin(CELLS)]
    return [g["error_m"].to_numpy()[:, None] for _, g in frame.groupby("cell", sort=True)]


def _sklearn(x):
    from sklearn.mixture import GaussianMixture

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm = GaussianMixture(2, random_state=0).fit(x)  # bench_groups' reference
    return float(gm.score(x) * len(x))


def test_grouped_and_single_fits_reach_sklearn_on_the_cells_they_missed(cells):
    """Each fit at least scikit-learn's log-likelihood (REL_TOL); on main before [N-75] every
    one of these cells failed by 0.0006-0.0014 nats."""
    grouped = fit_em_groups(cells, 2, seed=0)
    for x, g in zip(cells, grouped, strict=True):
        ref = _sklearn(x)
        assert g["log_likelihood"] >= ref - REL_TOL * abs(ref)
        # at least its own Gaussians without the background
        assert g["log_likelihood"] >= float(em._log_likelihood_jit(
            MixtureParams(*(jax.numpy.asarray(a) for a in (g["weights"], g["means"],
                                                           g["covariances"]))),
            jax.numpy.asarray(x))) - 1e-9


def test_background_weight_at_its_maximum_over_a_grid(cells):
    """maximise_background_weight: the objective at w0* is the largest over a fine grid of w0
    (brute force, the Gaussians fixed), and w0* = 0 exactly where settle_background drops it."""
    x = jax.numpy.asarray(cells[2])
    params = MixtureParams(jax.numpy.array([0.85, 0.15]), jax.numpy.array([[-1.5], [37.0]]),
                           jax.numpy.array([[[9.0]], [[60.0]]]))
    bg = jax.jit(em.default_background)(x)
    grid = np.concatenate([[0.0], np.geomspace(1e-7, 0.2, 400)])
    ll = jax.jit(jax.vmap(lambda w0: em.log_likelihood(params, x, None,
                                                       bg._replace(weight=w0))))(grid)
    for start in (1e-3, 0.05):  # the maximum does not depend on where w0 was
        res = em.EMResult(params, em.log_likelihood(params, x, None, bg._replace(weight=start)),
                          jax.numpy.array(5), jax.numpy.array(True), jax.numpy.array(True),
                          jax.numpy.full((11,), np.nan), bg._replace(weight=start))
        got = jax.jit(em.maximise_background_weight)(res, x)
        settled = jax.jit(em.settle_background)(res, x)
        assert float(got.objective) >= float(np.max(ll)) - 1e-10 * abs(float(np.max(ll)))
        assert float(got.objective) == pytest.approx(float(em.log_likelihood(
            params, x, None, got.background)), rel=1e-13)
        assert (float(got.background.weight) == 0.0) == (float(settled.background.weight) == 0.0)
        w_grid = grid[int(np.argmax(ll))]
        assert float(got.background.weight) == pytest.approx(w_grid, rel=0.05, abs=1e-7)
