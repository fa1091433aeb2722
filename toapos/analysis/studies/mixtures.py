"""The thesis's Gaussian-mixture simulation study (SPEC.md 7.7, 8.4; thesis Section 6.2.1).

Three scenarios of 2-component, 2-D mixtures (Table 8.4-B); for each, ``runs`` (500) data sets of
``size`` (1000) draws; EM, Gibbs and QB on every data set, each ``vmap``ped over the data sets; the
MSE per parameter group after label alignment against the truth (SPEC 7.7), beside the thesis's
Table 6.2 (SPEC 8.4-C, printed header order QB | Gibbs | EM, with the [A-30] alternative noted)
and the asymptotic floor of every group: the trace of that group's block of the inverse Fisher
information of the mixture at the true parameters, divided by N.

Fisher information: per-sample ``I(psi) = E[s s^T]`` with ``s = grad_psi log p(e | psi)``, the
score in the natural parameters (mu^(1), mu^(2), the 3 unique entries of each Sigma, pi^(1)),
averaged over a large fixed-seed sample from the truth (``fisher_samples``, default 200 000).  In
scenario 3 the two components are identical and I is singular (the model is not identifiable
there): no floor is reported.

Settings the thesis leaves open [NIT] are in :class:`StudyConfig` and written to
``config.json`` and the report.  Figures: 6.2 (one sample per scenario), 6.3 (trajectories of the
mean estimates on scenario 1), 6.4 (EM and QB objective against iteration), and the AIC/BIC plot
of model selection (Fig. 6.5 style, :func:`plot_selection`, used by ``toapos select --plot``).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from toapos.inference import em, gibbs, quasi_bayes  # noqa: E402
from toapos.models.mixture import MixtureParams, default_prior  # noqa: E402

__all__ = [
    "GROUPS",
    "SCENARIOS",
    "THESIS_TABLE_6_2",
    "StudyConfig",
    "align_to_truth",
    "fisher_floor",
    "group_squared_errors",
    "plot_selection",
    "run_study",
    "write_study",
]

_BASE_MEAN = (1.0, 2.0)
_BASE_COV = ((1.0, 0.0), (0.0, 0.25))


def _params(w1, mu2, cov2) -> MixtureParams:
    return MixtureParams(
        jnp.array([w1, 1.0 - w1]),
        jnp.array([_BASE_MEAN, mu2]),
        jnp.array([_BASE_COV, cov2]),
    )


#: Table 8.4-B (thesis Table 6.1, [A-29]); scenario 3's weight is not given: 0.5 [NIT].
SCENARIOS = {
    1: _params(0.5, (-2.0, 1.0), _BASE_COV),
    2: _params(0.99, _BASE_MEAN, ((16.0, 0.0), (0.0, 4.0))),
    3: _params(0.5, _BASE_MEAN, _BASE_COV),
}
SCENARIO_TEXT = {
    1: "well-separated means, equal covariances, equal weights",
    2: "1% outliers with 4x the standard deviation",
    3: "a single Gaussian fitted with a 2-component model (pi = 0.5 [NIT])",
}

#: Parameter groups of Table 6.2 (SPEC 7.7), in the printed row order.
GROUPS = ("mu1", "mu2", "Sigma1", "Sigma2", "pi1", "total")
GROUP_LABELS = {"mu1": "μ̂^(1)", "mu2": "μ̂^(2)", "Sigma1": "Σ̂^(1)", "Sigma2": "Σ̂^(2)",
                "pi1": "π̂^(1)", "total": "ψ̂ (total)"}

#: Table 8.4-C (thesis Table 6.2): (QB, Gibbs as printed, EM as printed).  [A-30]: the prose
#: fits QB | EM | Gibbs, i.e. the last two columns swapped.
THESIS_TABLE_6_2 = {
    1: {"mu1": (0.0732, 0.2257, 0.0048), "mu2": (0.0753, 0.2276, 0.0049),
        "Sigma1": (0.1566, 0.5172, 0.0048), "Sigma2": (0.1575, 0.5102, 0.0051),
        "pi1": (0.0004, 0.0103, 0.0001), "total": (0.4630, 1.4911, 0.0196)},
    2: {"mu1": (0.0008, 0.0087, 0.0052), "mu2": (1.6160, 0.7774, 14.6624),
        "Sigma1": (0.0012, 0.0123, 0.0051), "Sigma2": (10.3177, 15.5936, 43.4677),
        "pi1": (0.0003, 0.0005, 0.0001), "total": (11.9360, 16.3925, 58.1404)},
    3: {"mu1": (0.0035, 0.0325, 0.0129), "mu2": (0.0421, 0.0874, 37.9156),
        "Sigma1": (0.0026, 0.0130, 0.0065), "Sigma2": (0.0157, 0.0302, 53.6914),
        "total": (0.0639, 0.1631, 91.6264)},
}


@dataclass(frozen=True)
class StudyConfig:
    """Every setting of the study; [NIT] marks values not from the thesis.

    Attributes:
        runs: Monte Carlo data sets per scenario (thesis 500).
        size: draws per data set N (thesis 1000).
        methods: fitters run on every data set.
        seed: master seed.
        max_iter: EM/QB iteration cap (thesis 100).
        tol: EM/QB stopping threshold (thesis exp(-6) [A-28]).
        em_init: EM start (thesis random init [A-27]; one start per data set).
        em_restarts: EM starts per data set [NIT: 1, as the thesis describes one start].
        reg_covar_scale: EM covariance floor relative to the data variance [NIT].
        qb_init: QB start [A-18]: ``"em"`` = the same start as EM, or ``"prior"``.
        qb_a_rule: ``"K"`` (a = nu0 - K, as printed) or ``"D"`` [A-17].
        gibbs_iterations: sweeps per chain (thesis 100).
        gibbs_burnin: sweeps discarded [NIT, A-16: the first half].
        gibbs_point: ``"mean"`` of the kept aligned draws [A-16] or ``"last"``.
        gibbs_chains: chains per data set [NIT: 1].
        prior_tau, prior_alpha0: default-prior scalars (SPEC 8.4 [NIT]); nu0 = D + 2,
            m0 = sample mean, Omega0 = (nu0 - D - 1) * sample covariance, per data set.
        scenario3_weight: pi^(1) of scenario 3 [NIT, not given].
        fisher_samples: Monte Carlo size of the Fisher information [NIT].
        label_matching: permutation minimising the total squared error vs the truth [NIT].
        nuts_runs: data sets per scenario also fitted by NUTS (0 = none).
        chunk: data sets per vmapped batch (memory/progress granularity).
    """

    runs: int = 500
    size: int = 1000
    methods: tuple[str, ...] = ("em", "gibbs", "qb")
    seed: int = 0
    max_iter: int = 100
    tol: float = em.THESIS_TOL
    em_init: str = "random"
    em_restarts: int = 1
    reg_covar_scale: float = 1e-6
    qb_init: str = "em"
    qb_a_rule: str = "K"
    gibbs_iterations: int = 100
    gibbs_burnin: int = 50
    gibbs_point: str = "mean"
    gibbs_chains: int = 1
    prior_tau: float = 0.01
    prior_alpha0: float = 1.0
    scenario3_weight: float = 0.5
    fisher_samples: int = 200_000
    label_matching: str = "min total squared error over the K! permutations"
    nuts_runs: int = 0
    chunk: int = 250


@dataclass
class StudyResult:
    """Everything :func:`write_study` needs."""

    config: StudyConfig
    table: list[dict]
    errors: dict = field(repr=False)  # (scenario, method) -> {group: (runs,) squared errors}
    floors: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    examples: dict = field(default_factory=dict, repr=False)


# ----------------------------------------------------------------------------------------------
# Simulation and metric
# ----------------------------------------------------------------------------------------------


def simulate(key: jax.Array, truth: MixtureParams, runs: int, size: int):
    """Draw ``runs`` data sets of ``size`` points: ``(x (runs, size, D), labels (runs, size))``."""
    k_z, k_e = jax.random.split(key)
    labels = jax.random.categorical(k_z, jnp.log(truth.weights), shape=(runs, size))
    chol = jnp.linalg.cholesky(truth.covariances)
    eps = jax.random.normal(k_e, (runs, size, truth.means.shape[1]), dtype=truth.means.dtype)
    x = truth.means[labels] + jnp.einsum("rnij,rnj->rni", chol[labels], eps)
    return x, labels


def _vector(p: MixtureParams, with_pi: bool) -> jax.Array:
    """psi as (mu1, mu2, unique Sigma1, unique Sigma2[, pi1]) for the last axes of ``p``."""
    iu = jnp.triu_indices(p.means.shape[-1])
    parts = [p.means[..., 0, :], p.means[..., 1, :], p.covariances[..., 0, iu[0], iu[1]],
             p.covariances[..., 1, iu[0], iu[1]]]
    if with_pi:
        parts.append(p.weights[..., :1])
    return jnp.concatenate(parts, axis=-1)


@jax.jit
def align_to_truth(est: MixtureParams, truth: MixtureParams) -> MixtureParams:
    """Permute the components of each estimate (leading batch axis) to minimise the total squared
    error against ``truth`` (SPEC 7.7 label matching [NIT]; all K! orders tried)."""
    k = truth.weights.shape[0]
    perms = jnp.asarray(list(itertools.permutations(range(k))))

    def one(p):
        cand = jax.vmap(lambda pm: MixtureParams(p.weights[pm], p.means[pm],
                                                 p.covariances[pm]))(perms)
        err = jnp.sum((_vector(cand, True) - _vector(truth, True)) ** 2, axis=-1)
        best = perms[jnp.argmin(err)]
        return MixtureParams(p.weights[best], p.means[best], p.covariances[best])

    return jax.vmap(one)(est)


def group_squared_errors(est: MixtureParams, truth: MixtureParams, *, include_pi: bool = True,
                         cov_entries: str = "unique") -> dict[str, np.ndarray]:
    """Squared error per group and run (SPEC 7.7), for label-aligned ``est`` (batch axis first).

    Args:
        est: aligned estimates, leading axis ``runs``.
        truth: true parameters.
        include_pi: False for scenario 3 (pi is not identifiable; excluded from the total).
        cov_entries: ``"unique"`` (3 entries per 2x2 covariance, consistent with J(k) = 11) or
            ``"all"`` (all 4) [A-20].

    Returns:
        ``{group: (runs,)}``; ``total`` is the squared norm of the whole parameter vector
        difference, computed directly (not as the sum of the groups), so the thesis's identity
        "total = sum of groups" is a check.
    """
    d = truth.means.shape[-1]
    e = {
        "mu1": jnp.sum((est.means[:, 0] - truth.means[0]) ** 2, -1),
        "mu2": jnp.sum((est.means[:, 1] - truth.means[1]) ** 2, -1),
    }
    iu = np.triu_indices(d)
    mult = np.where(iu[0] == iu[1], 1.0, 2.0 if cov_entries == "all" else 1.0)
    if cov_entries not in ("unique", "all"):
        raise ValueError(f"cov_entries must be 'unique' or 'all', got {cov_entries!r}")
    for k in range(2):
        dc = est.covariances[:, k][:, iu[0], iu[1]] - truth.covariances[k][iu[0], iu[1]]
        e[f"Sigma{k + 1}"] = jnp.sum(mult * dc**2, -1)
    if include_pi:
        e["pi1"] = (est.weights[:, 0] - truth.weights[0]) ** 2
    diff = _vector(est, include_pi) - _vector(truth, include_pi)
    weights = np.concatenate([np.ones(2 * d), mult, mult, np.ones(1 if include_pi else 0)])
    e["total"] = jnp.sum(weights * diff**2, -1)
    return {k: np.asarray(v) for k, v in e.items()}


# ----------------------------------------------------------------------------------------------
# Fisher-information floor
# ----------------------------------------------------------------------------------------------


def _from_vector(v: jax.Array, d: int = 2) -> MixtureParams:
    iu = jnp.triu_indices(d)
    nu = len(iu[0])

    def cov(u):
        c = jnp.zeros((d, d), v.dtype).at[iu].set(u)
        return c + jnp.triu(c, 1).T

    mu = jnp.stack([v[:d], v[d:2 * d]])
    covs = jnp.stack([cov(v[2 * d:2 * d + nu]), cov(v[2 * d + nu:2 * d + 2 * nu])])
    pi1 = v[2 * d + 2 * nu]
    return MixtureParams(jnp.stack([pi1, 1.0 - pi1]), mu, covs)


def fisher_information(key: jax.Array, truth: MixtureParams, num_samples: int) -> np.ndarray:
    """Per-sample Fisher information ``E[s s^T]`` (11 x 11) of psi = (mu1, mu2, vech S1, vech S2,
    pi1) at ``truth``, by Monte Carlo over ``num_samples`` draws (in blocks)."""
    v0 = _vector(truth, True)
    d = truth.means.shape[1]

    def logp(v, x):
        return em.log_likelihood(_from_vector(v, d), x[None])

    score = jax.jit(jax.vmap(jax.grad(logp), in_axes=(None, 0)))
    block = 50_000
    total = np.zeros((v0.shape[0], v0.shape[0]))
    done = 0
    keys = jax.random.split(key, max(1, math.ceil(num_samples / block)))
    for kb in keys:
        m = min(block, num_samples - done)
        x, _ = simulate(kb, truth, 1, block)
        s = np.asarray(score(v0, x[0]))[:m]
        total += s.T @ s
        done += m
    return total / done


def fisher_floor(key: jax.Array, truth: MixtureParams, size: int, num_samples: int,
                 include_pi: bool = True) -> dict[str, float]:
    """Asymptotic MSE floor per group: trace of the group's block of I^{-1} / N.

    Returns NaN for every group when I is numerically singular (non-identifiable truth).  The
    covariance groups are given for the 3 unique entries (``Sigma1``) and all 4 (``Sigma1_all``).
    """
    info = fisher_information(key, truth, num_samples)
    d = truth.means.shape[1]
    nu = d * (d + 1) // 2
    idx = {"mu1": list(range(0, d)), "mu2": list(range(d, 2 * d)),
           "Sigma1": list(range(2 * d, 2 * d + nu)),
           "Sigma2": list(range(2 * d + nu, 2 * d + 2 * nu)),
           "pi1": [2 * d + 2 * nu]}
    eig = np.linalg.eigvalsh(info)
    if eig[0] <= 1e-8 * eig[-1]:
        out = {g: float("nan") for g in (*GROUPS, "Sigma1_all", "Sigma2_all")}
        out["condition"] = float("inf")
        return out
    cov = np.linalg.inv(info) / size
    out = {g: float(np.trace(cov[np.ix_(i, i)])) for g, i in idx.items()}
    iu = np.triu_indices(d)
    mult = np.where(iu[0] == iu[1], 1.0, 2.0)
    for k in (1, 2):
        block = np.diag(cov[np.ix_(idx[f"Sigma{k}"], idx[f"Sigma{k}"])])
        out[f"Sigma{k}_all"] = float(np.sum(mult * block))
    out["total"] = sum(out[g] for g in ("mu1", "mu2", "Sigma1", "Sigma2")) + (
        out["pi1"] if include_pi else 0.0)
    if not include_pi:
        out["pi1"] = float("nan")
    out["condition"] = float(eig[-1] / eig[0])
    return out


# ----------------------------------------------------------------------------------------------
# Batched fitters (vmapped over data sets)
# ----------------------------------------------------------------------------------------------


def _prior(x, cfg: StudyConfig):
    return default_prior(x, 2, alpha0=cfg.prior_alpha0, tau=cfg.prior_tau)


def _start(key, x, cfg: StudyConfig):
    if cfg.em_init == "random":
        return em.init_thesis_random(key, x, 2)
    return em.init_kmeans_plus_plus(key, x, 2)


def _make_batch_fns(cfg: StudyConfig):
    """Jitted, vmapped fitters ``f(keys (R,), xs (R, N, D)) -> (params, info)`` per method."""

    def em_one(key, x):
        keys = jax.random.split(key, cfg.em_restarts)
        reg = em.default_reg_covar(x, cfg.reg_covar_scale)
        runs = jax.vmap(lambda k: em.run_em(x, _start(k, x, cfg), max_iter=cfg.max_iter,
                                            tol=cfg.tol, reg_covar=reg))(keys)
        best, _ = em.select_best(runs)
        return best.params, best.num_iterations

    def qb_one(key, x):
        prior = _prior(x, cfg)
        pen = quasi_bayes.penalty_from_prior(prior, cfg.qb_a_rule)
        keys = jax.random.split(key, cfg.em_restarts)
        if cfg.qb_init == "prior":
            starts = jax.vmap(lambda k: quasi_bayes.init_from_prior(k, prior))(keys)
        else:
            starts = jax.vmap(lambda k: _start(k, x, cfg))(keys)
        runs = jax.vmap(lambda p: quasi_bayes.run_qb(x, p, pen, max_iter=cfg.max_iter,
                                                     tol=cfg.tol))(starts)
        best, _ = em.select_best(runs)
        return best.params, best.num_iterations

    def gibbs_one(key, x):
        prior = _prior(x, cfg)
        kept = cfg.gibbs_iterations - cfg.gibbs_burnin
        keys = jax.random.split(key, cfg.gibbs_chains)
        draws, _, _ = jax.vmap(lambda k: gibbs.run_chain(
            k, x, prior, num_warmup=cfg.gibbs_burnin, num_samples=kept))(keys)
        est, _ = gibbs.point_estimate(draws, jnp.std(x, axis=0), cfg.gibbs_point)
        return est, jnp.asarray(cfg.gibbs_iterations)

    fns = {"em": em_one, "qb": qb_one, "gibbs": gibbs_one}
    return {m: jax.jit(jax.vmap(f)) for m, f in fns.items()}


def _fit_nuts_runs(key, xs, cfg: StudyConfig):
    from toapos.inference.nuts import fit_nuts

    out = []
    for i, kk in enumerate(jax.random.split(key, xs.shape[0])):
        x = np.asarray(xs[i])
        fit = fit_nuts(kk, x, 2, prior=_prior(jnp.asarray(x), cfg), num_warmup=500,
                       num_samples=500, num_chains=1)
        out.append(MixtureParams(jnp.asarray(fit.weights), jnp.asarray(fit.means),
                                 jnp.asarray(fit.covariances)))
    return jax.tree.map(lambda *a: jnp.stack(a), *out)


# ----------------------------------------------------------------------------------------------
# The study
# ----------------------------------------------------------------------------------------------


def _scenarios(cfg: StudyConfig) -> dict[int, MixtureParams]:
    s = dict(SCENARIOS)
    w = cfg.scenario3_weight
    s[3] = s[3]._replace(weights=jnp.array([w, 1.0 - w]))
    return s


def run_study(cfg: StudyConfig, *, quiet: bool = True) -> StudyResult:
    """Run every scenario and method; return the MSE table, per-run errors, floors, timings."""
    from toapos._progress import progress

    methods = tuple(cfg.methods)
    unknown = set(methods) - {"em", "gibbs", "qb"}
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; choose from em, gibbs, qb")
    chunk = max(1, min(cfg.chunk, cfg.runs))
    num_chunks = math.ceil(cfg.runs / chunk)
    fns = _make_batch_fns(cfg)
    root = jax.random.PRNGKey(cfg.seed)
    scen = _scenarios(cfg)
    errors, seconds, floors, examples = {}, {}, {}, {}
    bar = progress(total=len(scen) * (len(methods) * num_chunks + 1), desc="mixtures study",
                   quiet=quiet, unit="batch")
    compiled = set()
    for s, truth in scen.items():
        k_data, k_fit, k_fisher = jax.random.split(jax.random.fold_in(root, s), 3)
        xs, labels = simulate(k_data, truth, cfg.runs, cfg.size)
        examples[s] = (np.asarray(xs[0]), np.asarray(labels[0]))
        include_pi = s != 3
        floors[s] = fisher_floor(k_fisher, truth, cfg.size, cfg.fisher_samples, include_pi)
        bar.update(1)
        for m in methods:
            # EM and QB share their starts (QB's default start is EM's ); Gibbs its own
            k_m = jax.random.fold_in(k_fit, 1) if m == "gibbs" else k_fit
            keys = jax.random.split(k_m, cfg.runs)
            parts = []
            t_total = 0.0
            for c in range(num_chunks):
                lo, hi = c * chunk, min((c + 1) * chunk, cfg.runs)
                pad = chunk - (hi - lo)
                kb = jnp.concatenate([keys[lo:hi], keys[:pad]]) if pad else keys[lo:hi]
                xb = jnp.concatenate([xs[lo:hi], xs[:pad]]) if pad else xs[lo:hi]
                t0 = time.perf_counter()
                params, _ = jax.block_until_ready(fns[m](kb, xb))
                dt = time.perf_counter() - t0
                if m not in compiled:
                    seconds[f"compile+first_batch_{m}"] = dt
                    compiled.add(m)
                t_total += dt
                parts.append(jax.tree.map(lambda a, n=hi - lo: a[:n], params))
                bar.update(1)
            est = jax.tree.map(lambda *a: jnp.concatenate(a), *parts)
            seconds[f"scenario{s}_{m}"] = t_total
            aligned = align_to_truth(est, truth)
            errors[(s, m)] = group_squared_errors(aligned, truth, include_pi=include_pi)
            errors[(s, m, "all")] = group_squared_errors(aligned, truth, include_pi=include_pi,
                                                          cov_entries="all")
        if cfg.nuts_runs > 0:
            r = min(cfg.nuts_runs, cfg.runs)
            t0 = time.perf_counter()
            est = _fit_nuts_runs(jax.random.fold_in(k_fit, 99), xs[:r], cfg)
            seconds[f"scenario{s}_nuts"] = time.perf_counter() - t0
            aligned = align_to_truth(est, truth)
            errors[(s, "nuts")] = group_squared_errors(aligned, truth, include_pi=include_pi)
            errors[(s, "nuts", "all")] = group_squared_errors(aligned, truth,
                                                              include_pi=include_pi,
                                                              cov_entries="all")
    bar.close()
    all_methods = methods + (("nuts",) if cfg.nuts_runs > 0 else ())
    table = _table(errors, floors, all_methods, cfg.runs)
    return StudyResult(cfg, table, errors, floors, seconds, examples)


def _table(errors, floors, methods, runs) -> list[dict]:
    rows = []
    for s in (1, 2, 3):
        if not any((s, m) in errors for m in methods):
            continue
        groups = [g for g in GROUPS if not (s == 3 and g == "pi1")]
        for g in [*groups[:4], "Sigma1_all", "Sigma2_all", *groups[4:]]:
            base = g.replace("_all", "")
            label = GROUP_LABELS[base] + (" (all 4 entries)" if g.endswith("_all") else "")
            row = {"scenario": s, "parameter": label, "group": g}
            for m in methods:
                if (s, m) not in errors:
                    continue
                src = errors[(s, m, "all")] if g.endswith("_all") else errors[(s, m)]
                v = src[base]
                row[m] = float(np.mean(v))
                row[f"{m}_median"] = float(np.median(v))
                row[f"{m}_se"] = float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else \
                    float("nan")
            thesis = THESIS_TABLE_6_2[s].get(g)
            row["thesis_qb"], row["thesis_gibbs_printed"], row["thesis_em_printed"] = (
                thesis if thesis is not None else (float("nan"),) * 3)
            row["floor"] = floors[s].get(g, float("nan"))
            rows.append(row)
    return rows


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------


def plot_scenarios(examples: dict) -> plt.Figure:
    """Fig. 6.2: one sample of each scenario; component 1 blue, component 2 red."""
    fig, axes = plt.subplots(1, len(examples), figsize=(4.2 * len(examples), 3.8), squeeze=False)
    for ax, (s, (x, z)) in zip(axes[0], sorted(examples.items()), strict=True):
        for k, colour in ((0, "tab:blue"), (1, "tab:red")):
            sel = z == k
            ax.scatter(x[sel, 0], x[sel, 1], s=4, alpha=0.6, color=colour,
                       label=f"component {k + 1} ({int(sel.sum())})")
        ax.set_title(f"scenario {s}")
        ax.set_xlabel("e_1")
        ax.set_ylabel("e_2")
        ax.legend(loc="upper right", fontsize=8, markerscale=3)
    fig.tight_layout()
    return fig


def trajectories(x: np.ndarray, truth: MixtureParams, key: jax.Array, cfg: StudyConfig) -> dict:
    """Per-iteration estimates on one data set for EM, QB and Gibbs (Figs. 6.3, 6.4).

    Returns dict with ``em``/``qb``/``gibbs`` -> ``means (iterations + 1, K, D)`` aligned to the
    truth, ``em_objective``, ``qb_objective`` traces, and the EM/QB termination iterations.
    """
    xj = jnp.asarray(x)
    start = _start(key, xj, cfg)
    reg = em.default_reg_covar(xj, cfg.reg_covar_scale)
    prior = _prior(xj, cfg)
    pen = quasi_bayes.penalty_from_prior(prior, cfg.qb_a_rule)
    n = cfg.max_iter
    em_hist, em_obj = em.trajectory(lambda p: em.em_step(p, xj, reg), start, n)
    qb_hist, qb_obj = em.trajectory(lambda p: quasi_bayes.qb_step(p, xj, pen), start, n)
    em_stop = em.run_em(xj, start, max_iter=n, tol=cfg.tol, reg_covar=reg).num_iterations
    qb_stop = quasi_bayes.run_qb(xj, start, pen, max_iter=n, tol=cfg.tol).num_iterations
    draws, _, _ = gibbs.run_chain(key, xj, prior, num_warmup=0,
                                  num_samples=cfg.gibbs_iterations)
    out = {"em_objective": np.asarray(em_obj), "qb_objective": np.asarray(qb_obj),
           "em_stop": int(em_stop), "qb_stop": int(qb_stop)}
    for name, hist in (("em", em_hist), ("qb", qb_hist)):
        final = jax.tree.map(lambda a: a[-1:], hist)
        perm = _perm_to_truth(final, truth)
        out[name] = np.asarray(hist.means)[:, perm]
    aligned = align_to_truth(draws, truth)
    out["gibbs"] = np.asarray(aligned.means)
    return out


def _perm_to_truth(p: MixtureParams, truth: MixtureParams) -> np.ndarray:
    best, err = None, np.inf
    for perm in itertools.permutations(range(truth.weights.shape[0])):
        e = float(jnp.sum((p.means[0][np.array(perm)] - truth.means) ** 2))
        if e < err:
            best, err = list(perm), e
    return np.array(best)


def plot_trajectories(tr: dict, truth: MixtureParams) -> plt.Figure:
    """Fig. 6.3: mu^(k)_d against iteration for QB, EM, Gibbs; truth green; stops dashed."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    styles = {"qb": ("QB", "tab:red", 3.0), "em": ("EM", "black", 1.2),
              "gibbs": ("Gibbs", "tab:blue", 1.2)}
    for k in range(2):
        for d in range(2):
            ax = axes[k, d]
            for name, (label, colour, lw) in styles.items():
                ax.plot(np.arange(tr[name].shape[0]), tr[name][:, k, d], color=colour, lw=lw,
                        label=label, alpha=0.8)
            ax.axhline(float(truth.means[k, d]), color="green", lw=2, label="true value")
            ax.axvline(tr["qb_stop"], color="tab:red", ls="--", lw=1, label="QB stops")
            ax.axvline(tr["em_stop"], color="black", ls="--", lw=1, label="EM stops")
            ax.set_ylabel(f"μ^({k + 1})_{d + 1}")
            ax.set_title(f"component {k + 1}, dimension {d + 1}", fontsize=10)
    for ax in axes[1]:
        ax.set_xlabel("iteration")
    axes[0, 0].legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig


def plot_objectives(tr: dict) -> plt.Figure:
    """Fig. 6.4: EM log-likelihood and QB penalised log-likelihood (6.23) against iteration."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, label, colour, stop in (("em_objective", "EM: log-likelihood (6.11)", "black",
                                      tr["em_stop"]),
                                     ("qb_objective", "QB: penalised log-likelihood (6.23)",
                                      "tab:red", tr["qb_stop"])):
        y = tr[key][: stop + 1]
        ax.plot(np.arange(len(y)), y, color=colour, marker=".", ms=4, label=label)
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective [nats]")
    ax.set_title("scenario 1, first data set, until each method's stopping rule")
    lo = min(tr["em_objective"][min(2, tr["em_stop"])], tr["qb_objective"][min(2, tr["qb_stop"])])
    hi = max(tr["em_objective"].max(), tr["qb_objective"].max())
    ax.set_ylim(lo - 0.05 * (hi - lo + 1), hi + 0.05 * (hi - lo + 1))
    ax.legend()
    fig.tight_layout()
    return fig


def plot_selection(selections, title: str = "") -> plt.Figure:
    """AIC and BIC against k (thesis Fig. 6.5), one panel per group; best k marked.

    Args:
        selections: a :class:`~toapos.inference.selection.Selection` or ``{name: Selection}``.
    """
    if not isinstance(selections, dict):
        selections = {"": selections}
    n = len(selections)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 3.8), squeeze=False)
    for ax, (name, sel) in zip(axes[0], selections.items(), strict=True):
        ks = [r["num_components"] for r in sel.criteria]
        for crit, colour, best in (("aic", "tab:blue", sel.best_aic),
                                   ("bic", "tab:red", sel.best_bic)):
            ax.plot(ks, [r[crit] for r in sel.criteria], marker="o", color=colour,
                    label=f"{crit.upper()} (best k = {best})")
            ax.plot([best], [next(r[crit] for r in sel.criteria if r["num_components"] == best)],
                    marker="*", ms=14, color=colour)
        ax.set_xlabel("number of components k")
        ax.set_ylabel("criterion (lower is better)")
        ax.set_xticks(ks)
        ax.set_title(name if name and name != "all" else title, fontsize=10)
        ax.legend(fontsize=8)
    if title and n > 1:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------


def write_study(result: StudyResult, out_dir: str | Path) -> Path:
    """Write report.md, table_6_2.csv, errors_per_run.csv, config.json and figures into out_dir."""
    import pandas as pd

    from toapos.analysis.report import Report
    from toapos.io import write_json, write_table

    cfg = result.config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frame = pd.DataFrame(result.table)
    write_table(out / "table_6_2.csv", frame)
    per_run = []
    for key, groups in result.errors.items():
        if len(key) != 2:
            continue
        s, m = key
        for i in range(len(next(iter(groups.values())))):
            per_run.append({"scenario": s, "method": m, "run": i,
                            **{g: float(v[i]) for g, v in groups.items()}})
    write_table(out / "errors_per_run.csv", pd.DataFrame(per_run))
    config = {**asdict(cfg), "methods": list(cfg.methods),
              "nit": {
                  "em_pi0": "uniform [NIT]", "em_restarts": cfg.em_restarts,
                  "reg_covar": f"{cfg.reg_covar_scale:g} x mean data variance [NIT]",
                  "prior": f"m0 = sample mean, tau = {cfg.prior_tau}, nu0 = D + 2, Omega0 = "
                           "(nu0 - D - 1) x sample covariance, alpha0 = "
                           f"{cfg.prior_alpha0} (SPEC 8.4 [NIT])",
                  "gibbs": f"{cfg.gibbs_chains} chain(s), {cfg.gibbs_iterations} sweeps, first "
                           f"{cfg.gibbs_burnin} discarded, point estimate = {cfg.gibbs_point} of "
                           "the rest after alignment to the last draw [A-16]; start: prior draw",
                  "qb": f"a = nu0 - {cfg.qb_a_rule} [A-17], c = tau, B = Omega0, m = m0; start: "
                        f"{'same as EM' if cfg.qb_init == 'em' else 'prior draw'} [A-18]",
                  "scenario3_weight": cfg.scenario3_weight,
                  "label_matching": cfg.label_matching,
                  "fisher_information": f"Monte Carlo E[s s^T], {cfg.fisher_samples} draws",
                  "tol": "exp(-6) [A-28]" if cfg.tol == em.THESIS_TOL else cfg.tol},
              "seconds": result.seconds,
              "fisher_condition": {
                  s: (f["condition"] if np.isfinite(f["condition"]) else "singular")
                  for s, f in result.floors.items()}}
    write_json(out / "config.json", config)

    rep = Report(out, "Gaussian-mixture simulation study (thesis Section 6.2.1)")
    methods = [m for m in ("em", "gibbs", "qb", "nuts") if any(m in r for r in result.table)]
    rep.text(
        f"{cfg.runs} Monte Carlo data sets of N = {cfg.size} draws per scenario from the "
        "2-component, 2-D mixtures of Table 8.4-B; "
        f"{', '.join(m.upper() for m in methods)} on every data set"
        + (f" (NUTS on the first {cfg.nuts_runs})" if cfg.nuts_runs else "")
        + ". MSE = mean over runs of the squared error summed over the scalar parameters of each "
        "group, after permuting the estimated components to minimise the total squared error "
        "against the truth (SPEC 7.7). Covariances over their 3 unique entries (consistent with "
        "J(2) = 11) and, in the extra rows, all 4 entries [A-20]. In scenario 3, π is not "
        "identifiable and excluded from the total."
    )
    rep.heading("Settings (values not from the thesis are [NIT])")
    rep.table([{"setting": k, "value": v} for k, v in config["nit"].items()])
    rep.heading("Table 6.2: ours beside the thesis's and the asymptotic floor")
    rep.text(
        "Thesis columns in the **printed** header order QB | Gibbs | EM. [A-30]: the thesis's "
        "prose (Gibbs best in scenario 1; QB and EM fine in scenario 3) only fits the order "
        "QB | EM | Gibbs, i.e. the two last thesis columns swapped. *floor* = trace of the "
        "group's block of the inverse Fisher information at the truth, divided by N (not "
        "available in scenario 3, where the information matrix is singular). ± is one Monte "
        "Carlo standard error of our MSE."
    )
    show = []
    for r in result.table:
        row = {"scen.": r["scenario"], "parameter": r["parameter"]}
        for m in methods:
            if m in r:
                se = r[m + "_se"]
                row[m.upper()] = f"{r[m]:.4f}" + (f" ± {se:.4f}" if np.isfinite(se) else "")
        row["thesis QB"] = r["thesis_qb"]
        row["thesis Gibbs (printed)"] = r["thesis_gibbs_printed"]
        row["thesis EM (printed)"] = r["thesis_em_printed"]
        row["floor"] = r["floor"]
        show.append(row)
    rep.table(show, floatfmt=".4f")
    rep.text(
        "The MSE of a method that sometimes stops in a poor local optimum (EM and QB from the "
        "thesis's single random start [A-27] with the loose exp(-6) threshold [A-28]; Gibbs "
        "after only 100 sweeps from a prior draw) is dominated by those runs. The median squared "
        "error per run shows the typical run; *failed* = share of runs whose total squared "
        "error exceeds 10 x the floor's total (1 in scenario 3, which has no floor)."
    )
    med = []
    fails = {}
    for key, gr in result.errors.items():
        if len(key) == 2:
            floor = result.floors[key[0]].get("total", float("nan"))
            limit = 10.0 * floor if np.isfinite(floor) else 1.0
            fails[key] = float(np.mean(gr["total"] > limit))
    for r in result.table:
        if r["group"].endswith("_all"):
            continue
        row = {"scen.": r["scenario"], "parameter": r["parameter"]}
        for m in methods:
            if f"{m}_median" in r:
                row[f"{m.upper()} median"] = r[f"{m}_median"]
        if r["group"] == "total":
            for m in methods:
                if (r["scenario"], m) in fails:
                    row[f"{m.upper()} failed"] = f"{100 * fails[(r['scenario'], m)]:.1f}%"
        med.append(row)
    cols = list(dict.fromkeys(c for r in med for c in r))
    rep.table(med, columns=cols, floatfmt=".4f")
    checks = []
    for key, g in result.errors.items():
        if len(key) == 2:
            parts = sum(v for k, v in g.items() if k != "total")
            checks.append(float(np.max(np.abs(parts - g["total"]))))
    rep.text(f"Identity check: ψ̂ (total) = sum of the group rows, per run, max abs deviation "
             f"{max(checks):.2e} over every scenario and method.")
    rep.heading("Timing")
    rep.table([{"stage": k, "seconds": v} for k, v in result.seconds.items()], floatfmt=".2f")
    rep.heading("Figures")
    rep.figure(plot_scenarios(result.examples), "fig_6_2_scenarios",
               "Fig. 6.2: one sample of each scenario (component 1 blue, component 2 red)")
    scen = _scenarios(cfg)
    x1 = result.examples[1][0]
    tr = trajectories(x1, scen[1], jax.random.PRNGKey(cfg.seed + 1), cfg)
    rep.figure(plot_trajectories(tr, scen[1]), "fig_6_3_trajectories",
               "Fig. 6.3: estimates of μ^(k)_d against iteration on the first scenario-1 data "
               "set; truth green; dashed: QB (red) and EM (black) termination")
    rep.figure(plot_objectives(tr), "fig_6_4_objectives",
               "Fig. 6.4: EM log-likelihood and QB penalised log-likelihood against iteration "
               "(both never decrease)")
    return rep.write()
