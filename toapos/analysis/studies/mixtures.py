"""The thesis's Gaussian-mixture simulation study: ``toapos study mixtures`` (Section 6.2.1).

Three scenarios of 2-component, 2-D mixtures (thesis Table 6.1, [A-29]); for each, ``runs`` (500)
data sets of ``size`` (1000) draws; EM (Algorithm 5), Gibbs (Algorithm 6) and QB (Algorithm 7) on
every data set, each ``vmap``ped over the data sets; the MSE per parameter group after label
alignment against the truth, beside the thesis's Table 6.2 (printed header order QB | Gibbs | EM,
and the [A-30] reading QB | EM | Gibbs) and the asymptotic floor of every group: the trace of
that group's block of the inverse Fisher information of the mixture at the true parameters,
divided by N.

Starts.  The thesis's random start [A-27] draws both means in [0, max x]; in scenario 1
(mu^(2) = (-2, 1)) about a quarter of such runs stall at the merged saddle.  The study draws the
same start with a sign [S-1] and keeps the best of ``num_starts`` (4) of them, EM and QB each
with their own draws; Gibbs keeps the best of ``gibbs_chains`` (8) chains from prior draws [S-2].
``StudyConfig(start="thesis", num_starts=1, gibbs_chains=1)`` is the literal single-start study.

Fisher information: per-sample ``I(psi) = E[s s^T]`` with ``s = grad_psi log p(e | psi)``, the
score in the natural parameters (mu^(1), mu^(2), the 3 unique entries of each Sigma, pi^(1)),
averaged over a large fixed-seed sample from the truth (``fisher_samples``, default 200 000).  In
scenario 3 the two components are identical and I is singular (the model is not identifiable
there): no floor is reported.

Contract: :func:`run` (config -> :class:`MixturesResult`, no I/O) and :func:`write` (result ->
report.md, tables, config.json, figures 6.2-6.4 from :mod:`toapos.analysis.plots`).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from toapos.inference import em, gibbs, quasi_bayes
from toapos.models.mixture import MixtureParams, default_prior

__all__ = [
    "GROUPS",
    "SCENARIOS",
    "THESIS_TABLE_6_2",
    "MixturesResult",
    "StudyConfig",
    "align_to_truth",
    "fisher_floor",
    "group_squared_errors",
    "run",
    "settings",
    "signed_random_start",
    "simulate",
    "stalled",
    "write",
]

_BASE_MEAN = (1.0, 2.0)
_BASE_COV = ((1.0, 0.0), (0.0, 0.25))


def _params(w1, mu2, cov2) -> MixtureParams:
    return MixtureParams(
        jnp.array([w1, 1.0 - w1]),
        jnp.array([_BASE_MEAN, mu2]),
        jnp.array([_BASE_COV, cov2]),
    )


#: Thesis Table 6.1 [A-29]; scenario 3's weight is not given: 0.5 [N-29].
SCENARIOS = {
    1: _params(0.5, (-2.0, 1.0), _BASE_COV),
    2: _params(0.99, _BASE_MEAN, ((16.0, 0.0), (0.0, 4.0))),
    3: _params(0.5, _BASE_MEAN, _BASE_COV),
}
SCENARIO_TEXT = {
    1: "well-separated means, equal covariances, equal weights",
    2: "1% outliers with 4x the standard deviation",
    3: "a single Gaussian fitted with a 2-component model (pi = 0.5 [N-29])",
}

#: Parameter groups of Table 6.2, in the printed row order.
GROUPS = ("mu1", "mu2", "Sigma1", "Sigma2", "pi1", "total")
GROUP_LABELS = {"mu1": "μ̂^(1)", "mu2": "μ̂^(2)", "Sigma1": "Σ̂^(1)", "Sigma2": "Σ̂^(2)",
                "pi1": "π̂^(1)", "total": "ψ̂ (total)"}

#: Thesis Table 6.2: (QB, Gibbs as printed, EM as printed).  [A-30]: the prose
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
    """Every setting of the study; [N-n] marks values not from the thesis, [S-n] the study's own
    documented choices (docs/assumptions.md, "S · The studies' own choices").

    Attributes:
        runs: Monte Carlo data sets per scenario (thesis 500).
        size: draws per data set N (thesis 1000).
        methods: fitters run on every data set.
        seed: master seed.
        max_iter: EM/QB iteration cap (thesis 100).
        tol: EM/QB stopping threshold (thesis exp(-6) [A-28]).
        start: EM/QB start.  ``"signed"`` [S-1]: the thesis's random start with a sign,
            ``mu_0^(k) = u_k * max_n |x_n|`` per dimension, ``u_k ~ U(-1, 1)^D``,
            ``Sigma_0 = max |x| I``, uniform ``pi_0``; ``"thesis"``: the literal reading [A-27],
            ``u_k ~ U(0, 1)^D`` times ``max_n x_n``.
        num_starts: starts per data set for EM and for QB (each its own draws), the best final
            objective kept [S-2].  One signed start stalls at the merged saddle in ~11 % of the
            scenario-1 data sets (measured on 200 sets; the literal start: ~24 %); with
            independent starts all of them stall with probability ~0.11^n, so 4 starts leave
            ~1.5e-4 per data set (< 0.1 expected stalled sets in 500) at 4x the cost of one.
            ``start="thesis", num_starts=1, gibbs_chains=1`` is the literal single-start study.
        reg_covar_scale: EM covariance floor relative to the data variance [N-25].
        qb_init: QB start [A-18]: ``"random"`` = the ``start`` rule with QB's own draws, or
            ``"prior"`` (draws from the priors (6.22)).
        qb_a_rule: ``"K"`` (a = nu0 - K, as printed) or ``"D"`` [A-17].
        gibbs_iterations: sweeps per chain (thesis 100).
        gibbs_burnin: sweeps discarded [N-26, A-16: the first half].
        gibbs_point: ``"mean"`` of the kept aligned draws [A-16] or ``"last"``.
        gibbs_chains: chains per data set, each from its own prior draw (Algorithm 6); the chain
            with the highest mean log joint density over its kept sweeps gives the estimate
            [S-2].  One 100-sweep chain from a prior draw stalls in ~33 % of the scenario-1 sets
            (measured on 200); 8 chains leave ~0.33^8 ~ 1.4e-4 per set, and a Gibbs sweep costs
            a tenth of an EM iteration over the starts.
        prior_tau, prior_alpha0: default-prior scalars [N-24]; nu0 = D + 2,
            m0 = sample mean, Omega0 = (nu0 - D - 1) * sample covariance, per data set.
        scenario3_weight: pi^(1) of scenario 3 [N-29, not given].
        fisher_samples: Monte Carlo size of the Fisher information [N-30].
        label_matching: permutation minimising the total squared error vs the truth [N-28].
        stall_separation: a scenario-1 fit counts as *stalled* at the merged saddle when its two
            estimated means are closer than this fraction of the true separation [S-3].
        nuts_runs: data sets per scenario also fitted by NUTS (0 = none).
        chunk: data sets per vmapped batch (memory/progress granularity).
    """

    runs: int = 500
    size: int = 1000
    methods: tuple[str, ...] = ("em", "gibbs", "qb")
    seed: int = 0
    max_iter: int = 100
    tol: float = em.THESIS_TOL
    start: str = "signed"
    num_starts: int = 4
    reg_covar_scale: float = 1e-6
    qb_init: str = "random"
    qb_a_rule: str = "K"
    gibbs_iterations: int = 100
    gibbs_burnin: int = 50
    gibbs_point: str = "mean"
    gibbs_chains: int = 8
    prior_tau: float = 0.01
    prior_alpha0: float = 1.0
    scenario3_weight: float = 0.5
    fisher_samples: int = 200_000
    label_matching: str = "min total squared error over the K! permutations"
    stall_separation: float = 0.5
    nuts_runs: int = 0
    chunk: int = 250

    def check(self) -> None:
        """Raise ValueError naming the first bad setting."""
        if self.runs < 1 or self.size < 12:
            raise ValueError(f"runs >= 1 and size >= 12 (J(2) = 11) needed, got runs="
                             f"{self.runs}, size={self.size}")
        bad = set(self.methods) - {"em", "gibbs", "qb"}
        if bad or not self.methods:
            raise ValueError(f"methods must be a non-empty subset of em, gibbs, qb, got "
                             f"{list(self.methods)}")
        if self.start not in ("signed", "thesis"):
            raise ValueError(f"start must be 'signed' or 'thesis', got {self.start!r}")
        if self.qb_init not in ("random", "prior"):
            raise ValueError(f"qb_init must be 'random' or 'prior', got {self.qb_init!r}")
        if self.num_starts < 1 or self.gibbs_chains < 1:
            raise ValueError(f"num_starts and gibbs_chains must be >= 1, got {self.num_starts}, "
                             f"{self.gibbs_chains}")
        if not 0 <= self.gibbs_burnin < self.gibbs_iterations:
            raise ValueError(f"gibbs_burnin must be in [0, gibbs_iterations), got "
                             f"{self.gibbs_burnin} of {self.gibbs_iterations}")


@dataclass
class MixturesResult:
    """What :func:`run` computes and :func:`write` writes (no I/O in between).

    Attributes:
        config: the settings.
        table: one row per (scenario, parameter group): mean, median and Monte Carlo standard
            error of the squared error per method, the thesis's Table 6.2 in the printed order
            and in the [A-30] reading, and the Fisher floor.
        shares: one row per (scenario, method): share of stalled (scenario 1) and failed runs.
        errors: ``(scenario, method[, "all"]) -> {group: (runs,) squared errors}``.
        floors: scenario -> floor per group (and the information matrix's condition number).
        seconds: wall time per stage.
        examples: scenario -> (one data set (N, D), its labels (N,)) for Fig. 6.2.
        trajectories: per-iteration estimates on the first scenario-1 data set (Figs. 6.3, 6.4).
    """

    config: StudyConfig
    table: list[dict]
    shares: list[dict]
    errors: dict = field(repr=False)
    floors: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    examples: dict = field(default_factory=dict, repr=False)
    trajectories: dict = field(default_factory=dict, repr=False)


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
    error against ``truth`` ([N-28]; all K! orders tried)."""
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
    """Squared error per group and run (Table 6.2), for label-aligned ``est`` (batch axis first).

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


def signed_random_start(key: jax.Array, x: jax.Array, num_components: int) -> MixtureParams:
    """The thesis's random start with a sign [S-1] (Section 6.2.1, [A-27]).

    ``mu_0^(k) = u_k * max_n |x_n|`` per dimension with ``u_k ~ U(-1, 1)^D``;
    ``Sigma_0^(k) = max_{n,d} |x_nd| I``; ``pi_0`` uniform [A-27].  The literal reading
    (:func:`toapos.inference.em.init_thesis_random`, ``u_k ~ U(0, 1)^D`` times ``max_n x_n``)
    can only start means in the positive orthant of the largest point, while scenario 1 has
    mu^(2) = (-2, 1).

    Args:
        key: PRNG key.
        x: ``(N, D)`` data.
        num_components: K.

    Returns:
        :class:`MixtureParams` with ``(K,)``, ``(K, D)``, ``(K, D, D)`` leaves.
    """
    d = x.shape[1]
    u = jax.random.uniform(key, (num_components, d), dtype=x.dtype, minval=-1.0, maxval=1.0)
    means = u * jnp.max(jnp.abs(x), axis=0)
    scale = jnp.max(jnp.abs(x))
    covs = jnp.broadcast_to(scale * jnp.eye(d, dtype=x.dtype), (num_components, d, d))
    weights = jnp.full((num_components,), 1.0 / num_components, dtype=x.dtype)
    return MixtureParams(weights, means, covs)


def _start(key, x, cfg: StudyConfig):
    if cfg.start == "signed":
        return signed_random_start(key, x, 2)
    return em.init_thesis_random(key, x, 2)


def _make_batch_fns(cfg: StudyConfig):
    """Jitted, vmapped fitters ``f(keys (R,), xs (R, N, D)) -> (params, iterations)``.

    EM (Algorithm 5) and QB (Algorithm 7) run from ``num_starts`` starts each and keep the
    highest final objective (log-likelihood (6.11), resp. penalised log-likelihood (6.23));
    Gibbs (Algorithm 6) runs ``gibbs_chains`` chains from prior draws and keeps the chain with
    the highest mean log joint density over its kept sweeps [S-2].
    """

    def em_one(key, x):
        keys = jax.random.split(key, cfg.num_starts)
        reg = em.default_reg_covar(x, cfg.reg_covar_scale)
        runs = jax.vmap(lambda k: em.run_em(x, _start(k, x, cfg), max_iter=cfg.max_iter,
                                            tol=cfg.tol, reg_covar=reg))(keys)
        best, _ = em.select_best(runs)
        return best.params, best.num_iterations

    def qb_one(key, x):
        prior = _prior(x, cfg)
        pen = quasi_bayes.penalty_from_prior(prior, cfg.qb_a_rule)
        keys = jax.random.split(key, cfg.num_starts)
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
        draws, log_joint, _ = jax.vmap(lambda k: gibbs.run_chain(
            k, x, prior, num_warmup=cfg.gibbs_burnin, num_samples=kept))(keys)
        score = jnp.mean(log_joint[:, cfg.gibbs_burnin:], axis=1)
        best = jnp.argmax(jnp.where(jnp.isfinite(score), score, -jnp.inf))
        chain = jax.tree.map(lambda a: a[best][None], draws)
        est, _ = gibbs.point_estimate(chain, jnp.std(x, axis=0), cfg.gibbs_point)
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


#: Per-method key streams: EM, Gibbs and QB each draw their own starts (QB: [S-2]).
_METHOD_STREAM = {"em": 0, "gibbs": 1, "qb": 2}


def stalled(est: MixtureParams, truth: MixtureParams, fraction: float) -> np.ndarray:
    """Runs stuck at the merged saddle [S-3]: estimated means closer than ``fraction`` of the
    true separation ``||mu^(1) - mu^(2)||`` (both components then cover the pooled data).

    Args:
        est: estimates with a leading ``runs`` axis.
        truth: true parameters (separated means; scenario 1).

    Returns:
        ``(runs,)`` bool.
    """
    sep = float(jnp.linalg.norm(truth.means[0] - truth.means[1]))
    got = np.asarray(jnp.linalg.norm(est.means[:, 0] - est.means[:, 1], axis=-1))
    return got < fraction * sep


def run(cfg: StudyConfig, *, quiet: bool = True) -> MixturesResult:
    """Run every scenario and method; return the MSE table, per-run errors, floors, figures' data.

    Per scenario (thesis Table 6.1): ``runs`` data sets of ``size`` draws; EM (Algorithm 5), QB
    (Algorithm 7) and Gibbs (Algorithm 6) on each, vmapped; label alignment against the truth;
    squared errors per parameter group (Table 6.2); the Fisher floor [N-30].  No I/O.
    """
    from toapos._progress import progress

    cfg.check()
    methods = tuple(cfg.methods)
    chunk = max(1, min(cfg.chunk, cfg.runs))
    num_chunks = math.ceil(cfg.runs / chunk)
    fns = _make_batch_fns(cfg)
    root = jax.random.PRNGKey(cfg.seed)
    scen = _scenarios(cfg)
    errors, seconds, floors, examples, stall, first_keys = {}, {}, {}, {}, {}, {}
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
            keys = jax.random.split(jax.random.fold_in(k_fit, _METHOD_STREAM[m]), cfg.runs)
            first_keys.setdefault(s, {})[m] = keys[0]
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
            if s == 1:
                stall[(s, m)] = stalled(aligned, truth, cfg.stall_separation)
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
            if s == 1:
                stall[(s, "nuts")] = stalled(aligned, truth, cfg.stall_separation)
    bar.close()
    all_methods = methods + (("nuts",) if cfg.nuts_runs > 0 else ())
    table = _table(errors, floors, all_methods)
    shares = _shares(errors, floors, stall, all_methods)
    t0 = time.perf_counter()
    # the figures' keys: those of the first scenario-1 data set (a method not run gets its own)
    k1 = jax.random.split(jax.random.fold_in(root, 1), 3)[1]
    fig_keys = {m: first_keys.get(1, {}).get(m, jax.random.split(jax.random.fold_in(k1, i),
                                                                   cfg.runs)[0])
                for m, i in _METHOD_STREAM.items()}
    tr = trajectories(examples[1][0], scen[1], fig_keys, cfg)
    seconds["figure_trajectories"] = time.perf_counter() - t0
    return MixturesResult(cfg, table, shares, errors, floors, seconds, examples, tr)


def _table(errors, floors, methods) -> list[dict]:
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
            qb, gibbs_printed, em_printed = thesis if thesis is not None else (float("nan"),) * 3
            row["thesis_qb"] = qb
            row["thesis_gibbs_printed"], row["thesis_em_printed"] = gibbs_printed, em_printed
            # the prose fits QB | EM | Gibbs, i.e. the two last printed columns swapped
            row["thesis_em_a30"], row["thesis_gibbs_a30"] = gibbs_printed, em_printed
            row["floor"] = floors[s].get(g, float("nan"))
            rows.append(row)
    return rows


def _shares(errors, floors, stall, methods) -> list[dict]:
    """Per (scenario, method): share of stalled runs (scenario 1, [S-3]) and of failed runs
    (total squared error above 10 x the floor's total; above 1 in scenario 3, which has none)."""
    rows = []
    for s in (1, 2, 3):
        floor = floors.get(s, {}).get("total", float("nan"))
        limit = 10.0 * floor if np.isfinite(floor) else 1.0
        for m in methods:
            if (s, m) not in errors:
                continue
            total = errors[(s, m)]["total"]
            rows.append({"scenario": s, "method": m, "runs": int(len(total)),
                         "stalled_share": float(np.mean(stall[(s, m)])) if (s, m) in stall
                         else float("nan"),
                         "failed_share": float(np.mean(total > limit)),
                         "failed_limit": limit})
    return rows


def trajectories(x: np.ndarray, truth: MixtureParams, keys: dict, cfg: StudyConfig) -> dict:
    """Per-iteration estimates on one data set for EM, QB and Gibbs (Figs. 6.3, 6.4).

    Each method is traced from the start (EM, QB) or chain (Gibbs) that the study keeps on this
    data set under ``cfg`` (best of ``num_starts`` / ``gibbs_chains``, [S-2]).

    Args:
        x: ``(N, D)`` data set.
        truth: its true parameters (for the label alignment).
        keys: ``{"em", "gibbs", "qb"} -> key`` the study used on this data set.
        cfg: the study's settings.

    Returns:
        dict with ``em``/``qb``/``gibbs`` -> ``means (iterations + 1, K, D)`` aligned to the
        truth, ``em_objective``, ``qb_objective`` traces, and the EM/QB termination iterations.
    """
    em_hist, em_obj, em_stop, qb_hist, qb_obj, qb_stop, draws = _trace(
        keys["em"], keys["gibbs"], keys["qb"], jnp.asarray(x), cfg)
    out = {"em_objective": np.asarray(em_obj), "qb_objective": np.asarray(qb_obj),
           "em_stop": int(em_stop), "qb_stop": int(qb_stop)}
    for name, hist in (("em", em_hist), ("qb", qb_hist)):
        final = jax.tree.map(lambda a: a[-1:], hist)
        perm = _perm_to_truth(final, truth)
        out[name] = np.asarray(hist.means)[:, perm]
    out["gibbs"] = np.asarray(align_to_truth(draws, truth).means)
    return out


@partial(jax.jit, static_argnames=("cfg",))
def _trace(k_em, k_gibbs, k_qb, xj, cfg: StudyConfig):
    """The compiled part of :func:`trajectories`: histories of the kept start / chain."""
    reg = em.default_reg_covar(xj, cfg.reg_covar_scale)
    prior = _prior(xj, cfg)
    pen = quasi_bayes.penalty_from_prior(prior, cfg.qb_a_rule)
    n = cfg.max_iter

    def best_start(k, step_run, init):
        starts = jax.vmap(init)(jax.random.split(k, cfg.num_starts))
        runs = jax.vmap(step_run)(starts)
        _, idx = em.select_best(runs)
        return jax.tree.map(lambda a: a[idx], starts), runs.num_iterations[idx]

    def em_run(p):
        return em.run_em(xj, p, max_iter=n, tol=cfg.tol, reg_covar=reg)

    def qb_run(p):
        return quasi_bayes.run_qb(xj, p, pen, max_iter=n, tol=cfg.tol)

    qb_init = ((lambda k: quasi_bayes.init_from_prior(k, prior)) if cfg.qb_init == "prior"
               else (lambda k: _start(k, xj, cfg)))
    em_start, em_stop = best_start(k_em, em_run, lambda k: _start(k, xj, cfg))
    qb_start, qb_stop = best_start(k_qb, qb_run, qb_init)
    em_hist, em_obj = em.trajectory(lambda p: em.em_step(p, xj, reg), em_start, n)
    qb_hist, qb_obj = em.trajectory(lambda p: quasi_bayes.qb_step(p, xj, pen), qb_start, n)
    keys = jax.random.split(k_gibbs, cfg.gibbs_chains)
    draws, log_joint, _ = jax.vmap(lambda k: gibbs.run_chain(
        k, xj, prior, num_warmup=0, num_samples=cfg.gibbs_iterations))(keys)
    best = jnp.argmax(jnp.mean(log_joint[:, cfg.gibbs_burnin:], axis=1))
    chain = jax.tree.map(lambda a: a[best], draws)
    return em_hist, em_obj, em_stop, qb_hist, qb_obj, qb_stop, chain


def _perm_to_truth(p: MixtureParams, truth: MixtureParams) -> np.ndarray:
    best, err = None, np.inf
    for perm in itertools.permutations(range(truth.weights.shape[0])):
        e = float(jnp.sum((p.means[0][np.array(perm)] - truth.means) ** 2))
        if e < err:
            best, err = list(perm), e
    return np.array(best)


# ----------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------


def settings(cfg: StudyConfig) -> dict:
    """Every setting, with what the thesis leaves open spelled out (for config.json/report)."""
    start = ("signed: u ~ U(-1, 1)^D x max|x| per dimension [S-1]" if cfg.start == "signed"
             else "thesis: u ~ U(0, 1)^D x max x per dimension [A-27]")
    return {
        **asdict(cfg), "methods": list(cfg.methods),
        "not_from_thesis": {
            "em_start": f"{start}; Sigma0 = max|x| I; pi0 uniform [A-27]",
            "em_qb_starts": f"best final objective of {cfg.num_starts} start(s) per data set, "
                            "EM and QB each with their own draws [S-2]",
            "reg_covar": f"{cfg.reg_covar_scale:g} x mean data variance [N-25]",
            "prior": f"m0 = sample mean, tau = {cfg.prior_tau}, nu0 = D + 2, Omega0 = "
                     "(nu0 - D - 1) x sample covariance, alpha0 = "
                     f"{cfg.prior_alpha0} [N-24]",
            "gibbs": f"{cfg.gibbs_chains} chain(s) of {cfg.gibbs_iterations} sweeps, each from a "
                     f"prior draw (Algorithm 6); first {cfg.gibbs_burnin} discarded; the chain "
                     "with the highest mean log joint over the kept sweeps is used [S-2]; point "
                     f"estimate = {cfg.gibbs_point} of its kept draws after alignment to the "
                     "last draw [A-16]",
            "qb": f"a = nu0 - {cfg.qb_a_rule} [A-17], c = tau, B = Omega0, m = m0; start: "
                  + (start if cfg.qb_init == "random" else "prior draws (6.22)") + " [A-18]",
            "scenario3_weight": f"{cfg.scenario3_weight} [N-29]",
            "label_matching": cfg.label_matching + " [N-28]",
            "stalled": f"scenario 1: estimated means closer than {cfg.stall_separation:g} x the "
                       "true separation [S-3]",
            "fisher_information": f"Monte Carlo E[s s^T], {cfg.fisher_samples} draws [N-30]",
            "tol": "exp(-6) [A-28]" if cfg.tol == em.THESIS_TOL else f"{cfg.tol:g}",
        },
    }


def write(result: MixturesResult, out_dir: str | Path) -> Path:
    """Write report.md, table_6_2.csv, shares.csv, errors_per_run.csv, config.json and the
    figures (6.2, 6.3, 6.4) into ``out_dir``; returns the path of report.md."""
    import pandas as pd

    from toapos.analysis import plots
    from toapos.analysis.report import Report
    from toapos.io import write_json, write_table

    cfg = result.config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_table(out / "table_6_2.csv", pd.DataFrame(result.table))
    write_table(out / "shares.csv", pd.DataFrame(result.shares))
    per_run = []
    for key, groups in result.errors.items():
        if len(key) != 2:
            continue
        s, m = key
        for i in range(len(next(iter(groups.values())))):
            per_run.append({"scenario": s, "method": m, "run": i,
                            **{g: float(v[i]) for g, v in groups.items()}})
    write_table(out / "errors_per_run.csv", pd.DataFrame(per_run))
    config = settings(cfg)
    config["seconds"] = result.seconds
    config["fisher_condition"] = {
        s: (f["condition"] if np.isfinite(f["condition"]) else "singular")
        for s, f in result.floors.items()}
    write_json(out / "config.json", config)

    rep = Report(out, "Gaussian-mixture simulation study (thesis Section 6.2.1, Table 6.2)")
    methods = [m for m in ("em", "gibbs", "qb", "nuts") if any(m in r for r in result.table)]
    rep.text(
        f"{cfg.runs} Monte Carlo data sets of N = {cfg.size} draws per scenario from the "
        "2-component, 2-D mixtures of thesis Table 6.1 [A-29]; "
        f"{', '.join(m.upper() for m in methods)} on every data set"
        + (f" (NUTS on the first {cfg.nuts_runs})" if cfg.nuts_runs else "")
        + ". MSE = mean over runs of the squared error summed over the scalar parameters of each "
        "group, after permuting the estimated components to minimise the total squared error "
        "against the truth. Covariances over their 3 unique entries (consistent with "
        "J(2) = 11, eq. 6.32) and, in the extra rows, all 4 entries [A-20]. In scenario 3, π is "
        "not identifiable and excluded from the total."
    )
    rep.heading("Headline numbers and the assumptions that drive them")
    rep.table(_headlines(result), floatfmt=".4g")
    rep.heading("Settings (values not from the thesis are tagged)")
    rep.table([{"setting": k, "value": v} for k, v in config["not_from_thesis"].items()])
    rep.heading("Table 6.2: ours beside the thesis's and the asymptotic floor")
    rep.text(
        "Thesis columns in the **printed** header order QB | Gibbs | EM, and beside them the "
        "[A-30] reading: the thesis's prose (Gibbs best in scenario 1; QB and EM fine in "
        "scenario 3) only fits the order QB | EM | Gibbs, i.e. the two last printed columns "
        "swapped. *floor* = trace of the group's block of the inverse Fisher information at the "
        "truth, divided by N (not available in scenario 3, where the information matrix is "
        "singular). ± is one Monte Carlo standard error of our MSE."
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
        row["thesis EM [A-30]"] = r["thesis_em_a30"]
        row["thesis Gibbs [A-30]"] = r["thesis_gibbs_a30"]
        row["floor"] = r["floor"]
        show.append(row)
    rep.table(show, floatfmt=".4f")
    rep.heading("Medians, stalled and failed runs")
    rep.text(
        "A mean squared error is dominated by the few runs that end in a poor local optimum. The "
        "median per run shows the typical run. *stalled* (scenario 1) = the two estimated means "
        f"closer than {cfg.stall_separation:g} x the true separation, i.e. the merged saddle "
        "where both components cover the pooled data [S-3]; *failed* = total squared error above "
        "10 x the floor's total (above 1 in scenario 3, which has no floor)."
    )
    med = []
    for r in result.table:
        if r["group"].endswith("_all"):
            continue
        row = {"scen.": r["scenario"], "parameter": r["parameter"]}
        for m in methods:
            if f"{m}_median" in r:
                row[f"{m.upper()} median"] = r[f"{m}_median"]
        med.append(row)
    rep.table(med, floatfmt=".4f")
    rep.table([{"scen.": r["scenario"], "method": r["method"].upper(),
                "stalled": (f"{100 * r['stalled_share']:.1f}%"
                            if np.isfinite(r["stalled_share"]) else "–"),
                "failed": f"{100 * r['failed_share']:.1f}%",
                "failed if total >": r["failed_limit"]} for r in result.shares],
              floatfmt=".4g")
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
    rep.figure(plots.plot_mixture_samples(result.examples), "fig_6_2_scenarios",
               "Fig. 6.2: one sample of each scenario (component 1 blue, component 2 red)")
    truth = _scenarios(cfg)[1]
    rep.figure(plots.plot_estimate_trajectories(result.trajectories, np.asarray(truth.means)),
               "fig_6_3_trajectories",
               "Fig. 6.3: estimates of μ^(k)_d against iteration on the first scenario-1 data "
               "set, from the start (chain) the study keeps; truth green; dashed: QB (red) and "
               "EM (black) termination")
    rep.figure(plots.plot_objective_traces(result.trajectories), "fig_6_4_objectives",
               "Fig. 6.4: EM log-likelihood and QB penalised log-likelihood against iteration "
               "(both never decrease)")
    return rep.write()


def _headlines(result: MixturesResult) -> list[dict]:
    """One row per headline number with the documented assumptions that drive it."""
    cfg = result.config
    tab = {(r["scenario"], r["group"]): r for r in result.table}
    share = {(r["scenario"], r["method"]): r for r in result.shares}
    start = "[S-1] signed start" if cfg.start == "signed" else "[A-27] literal start"
    rows = []
    for m in ("em", "qb", "gibbs"):
        r = tab.get((1, "total"))
        if r is None or m not in r:
            continue
        drive = (f"{start}, [S-2] best of {cfg.num_starts} starts, [A-28] exp(-6) stop"
                 if m != "gibbs" else
                 f"[S-2] best of {cfg.gibbs_chains} prior-draw chains, [A-16] point estimate, "
                 "100 sweeps (thesis)")
        rows.append({"number": f"scenario 1, total MSE of ψ, {m.upper()}",
                     "ours (mean / median)": f"{r[m]:.4f} / {r[m + '_median']:.4f}",
                     "thesis": f"{r['thesis_qb']:.4f}" if m == "qb" else
                     f"{r['thesis_' + m + '_printed']:.4f} printed, "
                     f"{r['thesis_' + m + '_a30']:.4f} [A-30]",
                     "floor": r["floor"], "driven by": drive + "; [A-29] μ^(2) = (-2, 1)"})
        sh = share.get((1, m))
        if sh is not None:
            rows.append({"number": f"scenario 1, stalled share, {m.upper()}",
                         "ours (mean / median)": f"{100 * sh['stalled_share']:.1f}%",
                         "thesis": "not reported", "floor": float("nan"),
                         "driven by": f"{start}, [S-2], [S-3] definition"})
    for s, what in ((2, "[N-24] priors (tau, nu0, Omega0), [A-17] a = nu0 - "
                        f"{cfg.qb_a_rule}, [A-18] QB start"),
                    (3, f"[A-16] Gibbs point estimate, [N-29] pi = {cfg.scenario3_weight}, "
                        "[N-28] label matching; no floor (singular information)")):
        r = tab.get((s, "total"))
        if r is None:
            continue
        best = min((m for m in ("em", "qb", "gibbs") if m in r), key=lambda m: r[m])
        rows.append({"number": f"scenario {s}, total MSE of ψ, best method",
                     "ours (mean / median)": f"{best.upper()} {r[best]:.4f} / "
                                             f"{r[best + '_median']:.4f}",
                     "thesis": "QB best (either column order [A-30])" if s == 2 else
                     "QB 0.0639; EM/Gibbs 0.1631 / 91.63 (order [A-30])",
                     "floor": r["floor"], "driven by": what})
    return rows
