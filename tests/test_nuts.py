"""NUTS on the mixture program: recovery of known parameters, relabelling, caching, errors."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.inference import nuts
from toapos.inference.nuts import align_labels, fit_nuts, initial_params
from toapos.models.noise import mixture_log_prob, mixture_params

# one static configuration shared by the test modules, so the NUTS program compiles once
N, WARMUP, SAMPLES, CHAINS = 300, 300, 300, 2
TRUE = {"weights": [0.4, 0.6], "means": [-5.0, 4.0], "variances": [1.0, 2.25]}


def well_separated(seed: int = 7) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.random(N) < TRUE["weights"][1]
    return np.where(
        s,
        rng.normal(TRUE["means"][1], np.sqrt(TRUE["variances"][1]), N),
        rng.normal(TRUE["means"][0], np.sqrt(TRUE["variances"][0]), N),
    )


@pytest.fixture(scope="module")
def fit():
    return fit_nuts(
        jax.random.PRNGKey(0),
        well_separated(),
        2,
        num_warmup=WARMUP,
        num_samples=SAMPLES,
        num_chains=CHAINS,
    )


def test_shapes_and_bookkeeping(fit):
    assert fit.method == "nuts"
    assert fit.samples["weights"].shape == (CHAINS, SAMPLES, 2)
    assert fit.samples["means"].shape == (CHAINS, SAMPLES, 2, 1)
    assert fit.samples["covariances"].shape == (CHAINS, SAMPLES, 2, 1, 1)
    assert fit.data.shape == (N, 1) and fit.num_iterations == SAMPLES
    assert isinstance(fit.info["num_divergences"], int) and fit.info["num_divergences"] == 0
    worst = max(fit.info["r_hat_max"], fit.info["r_hat_max_invariant"])
    assert fit.converged == (worst < 1.01)
    assert worst < 1.05  # 2 chains x 300 draws: ArviZ's rank-normalised R-hat near 1
    assert fit.info["invariant"]["log_likelihood"].shape == (CHAINS, SAMPLES)
    # point estimate = posterior mean of the aligned draws; log-likelihood at that point
    np.testing.assert_allclose(fit.means, fit.samples["means"].mean(axis=(0, 1)))
    point = mixture_params(fit.weights, fit.means, fit.covariances)
    want = float(jnp.sum(jax.jit(mixture_log_prob)(point, jnp.asarray(fit.data))))
    assert fit.log_likelihood == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(fit.samples["weights"].sum(axis=-1), 1.0, rtol=1e-12)


def test_nuts_fit_gets_divergences_and_lp(fit):
    """The sampler's statistics reach the InferenceData (this module's fit: the data, key and
    sizes the test had in tests/test_diagnostics.py, without a second run)."""
    from toapos.analysis.diagnostics import waic_loo

    idata = fit.to_inference_data()
    assert idata.sample_stats["diverging"].shape == (2, 300)
    assert idata.sample_stats["diverging"].dtype == bool
    assert int(idata.sample_stats["diverging"].sum()) == fit.info["num_divergences"]
    assert np.isfinite(idata.sample_stats["lp"].values).all()
    out = waic_loo(fit, idata=idata)
    assert np.isfinite(out["loo"]) and out["pareto_k_max"] < 0.7


def test_recovers_known_parameters(fit):
    # the truth lies within 4 posterior standard deviations plus the sampling error of the
    # data set itself (posterior sd already reflects it); labels are aligned to the truth order
    order = np.argsort(fit.means[:, 0])
    sd = {name: a.std(axis=(0, 1)) for name, a in fit.samples.items()}
    truth_w, truth_mu, truth_var = (np.asarray(TRUE[n]) for n in ("weights", "means", "variances"))
    assert np.all(np.abs(fit.weights[order] - truth_w) < 4 * sd["weights"][order])
    assert np.all(np.abs(fit.means[order, 0] - truth_mu) < 4 * sd["means"][order, 0])
    assert np.all(
        np.abs(fit.covariances[order, 0, 0] - truth_var) < 4 * sd["covariances"][order, 0, 0]
    )


def test_second_fit_of_same_shape_does_not_retrace(fit):
    before = nuts.sample_chains._cache_size()
    again = fit_nuts(
        jax.random.PRNGKey(1),
        well_separated(seed=8),
        2,
        num_warmup=WARMUP,
        num_samples=SAMPLES,
        num_chains=CHAINS,
    )
    assert nuts.sample_chains._cache_size() == before
    assert max(again.info["r_hat_max"], again.info["r_hat_max_invariant"]) < 1.05
    # a different key gives different draws
    assert not np.allclose(again.samples["means"], fit.samples["means"])


def test_same_key_same_draws(fit):
    again = fit_nuts(
        jax.random.PRNGKey(0),
        well_separated(),
        2,
        num_warmup=WARMUP,
        num_samples=SAMPLES,
        num_chains=CHAINS,
    )
    np.testing.assert_array_equal(again.samples["means"], fit.samples["means"])


def test_align_labels_undoes_random_permutations(rng):
    m, k, d = 200, 3, 2
    base_mu = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    mu = base_mu + 0.3 * rng.normal(size=(m, k, d))
    cov = np.broadcast_to(np.eye(d), (m, k, d, d)) * rng.uniform(0.5, 1.5, size=(m, k, 1, 1))
    w = rng.dirichlet(np.ones(k) * 50, size=m)
    perms = np.array([rng.permutation(k) for _ in range(m)])
    rows = np.arange(m)[:, None]
    scrambled = {
        "weights": w[rows, perms],
        "means": mu[rows, perms],
        "covariances": cov[rows, perms],
    }
    aligned, found = align_labels(scrambled)
    # the labelling is recovered up to one global permutation
    matches = [
        np.allclose(aligned["means"], mu[:, list(g)]) for g in itertools.permutations(range(k))
    ]
    assert sum(matches) == 1
    for name in ("weights", "covariances"):
        g = list(itertools.permutations(range(k)))[matches.index(True)]
        np.testing.assert_array_equal(aligned[name], {"weights": w, "covariances": cov}[name][:, g])
    np.testing.assert_array_equal(aligned["means"], scrambled["means"][rows, found])


def test_initial_params_are_valid_for_tied_data():
    x = np.repeat(np.array([[0.0], [1.0], [2.0]]), 10, axis=0)
    p = initial_params(x, 3)
    assert np.all(np.linalg.eigvalsh(p.covariances) > 0)
    np.testing.assert_allclose(np.sort(p.means[:, 0]), [0.0, 1.0, 2.0])


def test_tied_data_give_finite_draws_without_collapse():
    """Two distinct values for two components: the proper NIW prior keeps every Sigma > 0."""
    x = np.where(np.arange(N) % 3 == 0, -5.0, 4.0)
    f = fit_nuts(
        jax.random.PRNGKey(5), x, 2, num_warmup=WARMUP, num_samples=SAMPLES, num_chains=CHAINS
    )
    for a in f.samples.values():
        assert np.all(np.isfinite(a))
    assert np.all(f.samples["covariances"] > 0) and np.isfinite(f.log_likelihood)
    np.testing.assert_allclose(np.sort(f.means[:, 0]), [-5.0, 4.0], atol=0.1)


def test_bad_input():
    with pytest.raises(ValueError, match="finite"):
        fit_nuts(jax.random.PRNGKey(0), np.array([1.0, np.nan, 2.0]), 2)
    with pytest.raises(ValueError, match="chain_method"):
        fit_nuts(jax.random.PRNGKey(0), np.arange(10.0), 2, chain_method="parallel")


@pytest.mark.slow
def test_recovers_two_dimensional_mixture():
    rng = np.random.default_rng(3)
    mu = np.array([[1.0, 2.0], [-2.0, 1.0]])
    cov = np.array([np.diag([1.0, 0.25]), np.diag([1.0, 0.25])])
    s = rng.random(1000) < 0.5
    x = np.where(
        s[:, None],
        rng.multivariate_normal(mu[1], cov[1], 1000),
        rng.multivariate_normal(mu[0], cov[0], 1000),
    )
    f = fit_nuts(jax.random.PRNGKey(2), x, 2, num_warmup=500, num_samples=500)
    order = np.argsort(-f.means[:, 0])
    sd = f.samples["means"].std(axis=(0, 1))[order]
    assert f.info["r_hat_max"] < 1.05 and f.info["num_divergences"] == 0
    assert np.all(np.abs(f.means[order] - mu) < 4 * sd)
    csd = f.samples["covariances"].std(axis=(0, 1))[order]
    assert np.all(np.abs(f.covariances[order] - cov) < 4 * csd + 1e-12)


def _summary_by_param(f):
    from toapos.analysis.diagnostics import summary_table

    # relabel to increasing first mean, so both samplers name components alike
    order = np.argsort(f.means[:, 0])
    s = {n: np.take(a, order, axis=2) if a.ndim > 2 else a for n, a in f.samples.items()}
    g = type(f)(**{**f.__dict__, "samples": s})
    return {r["parameter"]: r for r in summary_table(g)}


@pytest.mark.slow  # statistical, a default Gibbs fit; test_gibbs.py keeps exact oracles
def test_gibbs_and_nuts_posteriors_agree(fit):
    """Same data, same prior (6.12)-(6.15): posterior means agree within MCSE-based tolerances.

    Gibbs (Algorithm 6) and NUTS target the identical posterior (the NUTS program marginalises
    the labels that Gibbs samples), so no prior-difference allowance is needed; tolerance per
    parameter 4 * sqrt(mcse_gibbs^2 + mcse_nuts^2).
    """
    from toapos.inference.mixture_fit import fit_mixture

    gibbs = fit_mixture(fit.data[:, 0], 2, method="gibbs", seed=3, outliers=None)  # as `fit`
    assert gibbs.samples["means"].shape[2:] == (2, 1)
    sg, sn = _summary_by_param(gibbs), _summary_by_param(fit)
    assert set(sg) == set(sn)
    for name in sn:
        g, n = sg[name], sn[name]
        tol = 4 * np.hypot(g["mcse_mean"], n["mcse_mean"])
        assert abs(g["mean"] - n["mean"]) < tol, (name, g["mean"], n["mean"], tol)
        # and the posterior spreads agree to within 25 % (ESS of several hundred each)
        assert g["sd"] == pytest.approx(n["sd"], rel=0.25), name


@pytest.mark.slow
def test_gibbs_and_nuts_agree_in_two_dimensions():
    """Scenario 1 of Table 6.1 (N = 500): the 11 free parameters' posterior means agree."""
    from toapos.inference.mixture_fit import fit_mixture

    rng = np.random.default_rng(21)
    mu = np.array([[1.0, 2.0], [-2.0, 1.0]])
    s = (rng.random(500) < 0.5).astype(int)
    x = mu[s] + np.sqrt([1.0, 0.25]) * rng.normal(size=(500, 2))
    nuts_fit = fit_nuts(jax.random.PRNGKey(4), x, 2, num_warmup=500, num_samples=1000)
    gibbs = fit_mixture(x, 2, method="gibbs", seed=4, outliers=None)  # NUTS's model
    sg, sn = _summary_by_param(gibbs), _summary_by_param(nuts_fit)
    for name in sn:
        tol = 4 * np.hypot(sg[name]["mcse_mean"], sn[name]["mcse_mean"])
        assert abs(sg[name]["mean"] - sn[name]["mean"]) < tol, name


@pytest.mark.slow
def test_compiled_sampler_vmaps_over_data_sets():
    from toapos.models.mixture import default_prior

    rng = np.random.default_rng(0)
    xs = np.stack([np.r_[rng.normal(0, 1, 100), rng.normal(6, 1, 100)] for _ in range(2)])
    xs = jnp.asarray(xs[..., None])
    z0 = nuts._unconstrained(initial_params(np.asarray(xs[0]), 2), jnp.float64)
    z0 = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), z0)
    priors = [default_prior(x, 2) for x in xs]
    prior = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *priors)
    keys = jax.random.split(jax.random.PRNGKey(0), 4).reshape(2, 2, -1)

    def run(k, x, p):
        return nuts.sample_chains(
            k, z0, x, p, num_components=2, num_warmup=100, num_samples=100,
            chain_method="sequential", target_accept=0.8, max_tree_depth=10,
        )  # fmt: skip

    batched = jax.vmap(run)(keys, xs, prior)
    single = run(keys[1], xs[1], priors[1])
    # the same trajectory; batched reductions round differently (~1e-9 relative)
    np.testing.assert_allclose(batched[0]["means"][1], single[0]["means"], rtol=1e-6, atol=1e-7)


@pytest.mark.slow  # ~15 s: NUTS with the background, its own program
def test_outlier_background_absorbs_gross_errors():
    """5 % gross errors spread over +-200: with outliers="uniform" NUTS puts them in the
    background (w0 within 4 binomial sd of 0.05) and recovers the Gaussian components."""
    rng = np.random.default_rng(3)
    x = well_separated()
    bad = rng.random(N) < 0.05
    x = np.where(bad, rng.uniform(-200.0, 200.0, N), x)
    f = fit_nuts(jax.random.PRNGKey(2), x, 2, num_warmup=WARMUP, num_samples=SAMPLES,
                 num_chains=CHAINS, outliers="uniform")
    w0 = f.samples["outlier_weight"]
    assert w0.shape == (CHAINS, SAMPLES) and f.background is not None
    share = bad.mean() * (1 - 10 / 400)  # a few gross errors land among the inliers
    assert abs(f.background.weight - share) < 4 * np.sqrt(share * (1 - share) / N) + 0.01
    np.testing.assert_allclose(np.sort(f.means[:, 0]), TRUE["means"], atol=0.5)
    assert f.background.low <= x.min() and f.background.high >= x.max()
    point = mixture_params(f.weights, f.means, f.covariances)
    bg = nuts.UniformBackground(*(jnp.asarray(v) for v in f.background))
    want = float(jnp.sum(mixture_log_prob(point, jnp.asarray(f.data), bg)))
    assert f.log_likelihood == pytest.approx(want, rel=1e-10)
    assert np.isfinite(f.info["r_hat_max_invariant"])
    with pytest.raises(ValueError, match="outliers"):
        fit_nuts(jax.random.PRNGKey(2), x, 2, outliers="gaussian")
