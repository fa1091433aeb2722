"""A Bayes reference for the two-station trackers: a particle filter under the TRUE error law.

The built-in campaign (:mod:`toapos.models.campaign`) draws every link's error from a known law:
a propagation state per (epoch, link) -- NLOS with the position-dependent probability
:func:`~toapos.models.campaign.nlos_probability`, else multipath with ``p_mp``, else LOS -- shared
by the link's downlink and uplink, then a Gaussian (LOS, multipath) or a shifted exponential
convolved with a Gaussian (NLOS) per direction.  For one (TOF, TDOA) pair, with ``e_s`` the
serving downlink, ``u_s`` the serving uplink and ``e_n`` the neighbour downlink error,

    TOF error  = e_s + u_s,    TDOA error = e_n - e_s,

and the pair's exact density is one integral over the shared ``e_s`` (evaluated on a grid):

    p(a, b) = sum_c pi_s(c) int f_dl^c(e) f_ul^c(a - e) f_n(b + e) de,   f_n = sum_c pi_n(c) f_dl^c.

A bootstrap particle filter with this likelihood and the trackers' CV model (5.10f-g) is then the
filter that knows everything the data generator knows (the NLOS probabilities of every position
included); with enough particles its MMSE estimate has the smallest mean squared error any
filter with that motion model can reach on the same pairs (not necessarily the smallest 95th
percentile: where the mirror ambiguity leaves two modes the mean lies between them, as the bank's
online MMSE does, while the bank's delayed state selection picks one).  The benchmarks compare
the bank's percentiles against it: a filtering target that this reference misses is at the limit
of the data, not of the method.  It is a benchmark tool
(NumPy, float64), not part of the toolkit: it needs the generator's parameters, which a field
log never has.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from toapos.models.campaign import CampaignConfig, LinkErrorModel, nlos_probability

GRID_STEP_M = 0.5
"""Integration step over the shared serving downlink error [m]."""


def _component_pdfs(model: LinkErrorModel, e: np.ndarray) -> np.ndarray:
    """``(3, ...)`` densities of the LOS, multipath and NLOS one-way errors at ``e`` [1/m]."""
    return np.stack([
        stats.norm.pdf(e, 0.0, model.los_sd_m),
        stats.norm.pdf(e, model.multipath_mean_m, model.multipath_sd_m),
        stats.exponnorm.pdf(e, model.nlos_scale_m / model.nlos_sd_m, loc=model.nlos_shift_m,
                            scale=model.nlos_sd_m),
    ])


def _tabulated(model: LinkErrorModel, lo: float, hi: float, step: float):
    """The three densities on a fine table, for fast interpolation at many points."""
    x = np.arange(lo, hi + step, step)
    return x, _component_pdfs(model, x)


def _interp(table, e: np.ndarray) -> np.ndarray:
    x, f = table
    return np.stack([np.interp(e, x, fc, left=0.0, right=0.0) for fc in f])


def state_probabilities(p_nlos: np.ndarray, p_mp: float) -> np.ndarray:
    """``(..., 3)`` P(LOS), P(multipath), P(NLOS) of a link with NLOS probability ``p_nlos``."""
    p = np.asarray(p_nlos, float)
    return np.stack([(1 - p) * (1 - p_mp), (1 - p) * p_mp, p], axis=-1)


class PairDensity:
    """Exact density of the (TOF error, TDOA error) pair of one serving and one neighbour link."""

    def __init__(self, config: CampaignConfig, step: float = GRID_STEP_M):
        dl, ul = config.downlink, config.uplink
        reach = 40.0 * max(dl.nlos_scale_m, ul.nlos_scale_m)
        self.grid = np.arange(-40.0, reach, step)  # support of the shared serving downlink error
        self.step = step
        self.f_dl_grid = _component_pdfs(dl, self.grid)  # (3, G)
        fine = 0.05
        self.dl = _tabulated(dl, -400.0, 2.0 * reach + 400.0, fine)
        self.ul = _tabulated(ul, -400.0, 2.0 * reach + 400.0, fine)
        self.p_mp = config.multipath_probability

    def __call__(self, a: np.ndarray, b: np.ndarray, p_s: np.ndarray, p_n: np.ndarray):
        """Density ``(N,)`` at TOF errors ``a (N,)`` and TDOA errors ``b (N,)`` [1/m^2]."""
        pis = state_probabilities(p_s, self.p_mp)  # (N, 3)
        pin = state_probabilities(p_n, self.p_mp)
        fu = _interp(self.ul, np.asarray(a, float)[:, None] - self.grid[None])  # (3, N, G)
        fn = np.einsum("nc,cng->ng", pin,
                       _interp(self.dl, np.asarray(b, float)[:, None] + self.grid[None]))
        return np.einsum("nc,cg,cng,ng->n", pis, self.f_dl_grid, fu, fn) * self.step


def particle_filter(config: CampaignConfig, stations: dict, times: np.ndarray, pairs: list,
                    start: np.ndarray, F: np.ndarray, Q: np.ndarray, *,
                    num_particles: int = 4000, start_sd_m: float = 20.0,
                    start_vel_sd: float = 1.0, seed: int = 0) -> np.ndarray:
    """MMSE positions ``(T, 2)`` of a bootstrap particle filter under the true error law.

    Args:
        config: the campaign's configuration (its error laws and NLOS probabilities).
        stations: ``{station id: (x, y)}`` [m], the campaign's stations in their table order.
        times: ``(T,)`` epoch times [s] (for the record; ``F``, ``Q`` carry the steps).
        pairs: per epoch ``None`` (prediction only) or ``(serving, neighbour, tof, tdoa)``.
        start: ``(2,)`` the true first position (the reference starts there, ``start_sd_m``
            around it: it is meant as a best case).
        F, Q: ``(T, 4, 4)`` CV matrices, step k predicting from epoch k to k + 1.
        num_particles, start_sd_m, start_vel_sd, seed: the filter's settings.
    """
    rng = np.random.default_rng(seed)
    density = PairDensity(config)
    ids = list(stations)
    xy = np.array([stations[i] for i in ids], float)
    x = np.zeros((num_particles, 4))
    x[:, :2] = np.asarray(start, float) + start_sd_m * rng.standard_normal((num_particles, 2))
    x[:, 2:] = start_vel_sd * rng.standard_normal((num_particles, 2))
    est = np.empty((len(times), 2))
    for k, pair in enumerate(pairs):
        if pair is not None:
            s, n, tof, tdoa = pair
            ranges = np.linalg.norm(x[:, None, :2] - xy[None], axis=-1)  # (N, S)
            p = nlos_probability(config, x[:, :2], ranges)
            i_s, i_n = ids.index(s), ids.index(n)
            lik = density(tof - 2.0 * ranges[:, i_s], tdoa - (ranges[:, i_n] - ranges[:, i_s]),
                          p[:, i_s], p[:, i_n])
            w = lik / lik.sum() if lik.sum() > 0 else np.full(len(lik), 1.0 / len(lik))
            est[k] = w @ x[:, :2]
            u = (rng.random() + np.arange(num_particles)) / num_particles  # systematic
            x = x[np.minimum(np.searchsorted(np.cumsum(w), u), num_particles - 1)]
        else:
            est[k] = x[:, :2].mean(axis=0)
        vals, vecs = np.linalg.eigh(Q[k])
        root = vecs * np.sqrt(np.clip(vals, 0.0, None))
        x = x @ F[k].T + rng.standard_normal((num_particles, 4)) @ root.T
    return est
