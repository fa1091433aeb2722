"""Synthetic drives with persistent NLOS links: the test bed of NLOS-aware tracking.

A device drives along a route through a hexagonal network (every site a station) and reports
every ``period_s``: the TOA to every station within ``max_range_m`` (the nearest ``max_links``),
the TOF (round trip) to the nearest station, and the TDOA of every other measured station against
the nearest.  Each link (device, station) has its own propagation state, a two-state Markov
chain over the epochs [T-3]:

    P(LOS -> NLOS) = p_enter,   P(NLOS -> LOS) = p_exit      (per epoch; NLOS share
                                                              p_enter / (p_enter + p_exit))

so NLOS persists for ``1 / p_exit`` epochs on average -- unlike the campaign simulator, whose
states are independent over time given the position.  Errors of one direction of a link:

    LOS:  e = n,                     n ~ N(0, sigma_los^2)
    NLOS: e = b + X + n,             X ~ Exponential(mean lambda)      (a shift plus a tail)

The downlink and the uplink of a link share its state and draw their own errors; the TOA is
``r + e_dl``, the TOF ``2 r + e_dl + e_ul``, a TDOA ``r_j - r_s + e_dl,j - e_dl,s`` (eq. 5.2).

Routes: ``"random"`` (a smooth random drive: constant speed, heading a random walk, reflected at
the edge of the network) or ``"baselines"`` (straight legs from station to station along the
serving-neighbour lines, the symmetry axes that make two-station fixes ambiguous).

NumPy only; one :class:`numpy.random.Generator` per stream from ``SeedSequence(seed)`` (route,
states, downlink, uplink), so the same seed gives the same drive, and ``nlos=False`` the same
drive and LOS noise without NLOS.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np

from toapos.models.geometry import hex_sites, point_on_polyline, polyline_arclength

__all__ = ["NlosDrive", "NlosDriveConfig", "simulate_nlos_drive"]


@dataclass(frozen=True)
class NlosDriveConfig:
    """Settings of :func:`simulate_nlos_drive` (none from the thesis; [T-3]).

    Attributes:
        num_rings: rings of the hexagonal network around the centre site (1: 7 sites).
        isd_m: inter-site distance [m].
        duration_s, period_s: drive length and report period [s].
        speed_mps: constant speed [m/s].
        route: ``"random"`` or ``"baselines"``.
        heading_sd_deg: random-walk step of the heading per second (random route) [deg].
        max_links: TOA rows per epoch (the nearest stations).
        sigma_los_m: LOS error sd of one direction of a link [m].
        nlos_shift_m, nlos_scale_m: b and lambda of the NLOS excess [m].
        p_enter, p_exit: per-epoch LOS -> NLOS and NLOS -> LOS probabilities.
        nlos: False gives every link LOS (the same route and LOS noise).
    """

    num_rings: int = 1
    isd_m: float = 500.0
    duration_s: float = 600.0
    period_s: float = 1.0
    speed_mps: float = 10.0
    route: str = "random"
    heading_sd_deg: float = 6.0
    max_links: int = 5
    sigma_los_m: float = 5.0
    nlos_shift_m: float = 10.0
    nlos_scale_m: float = 40.0
    p_enter: float = 0.02
    p_exit: float = 0.08
    nlos: bool = True

    def __post_init__(self):
        if self.route not in ("random", "baselines"):
            raise ValueError(f"route must be 'random' or 'baselines', got {self.route!r}")
        for name in ("isd_m", "duration_s", "period_s", "speed_mps", "sigma_los_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("p_enter", "p_exit"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.max_links < 2:
            raise ValueError(f"max_links must be at least 2, got {self.max_links}")

    @property
    def num_epochs(self) -> int:
        return int(round(self.duration_s / self.period_s)) + 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class NlosDrive(NamedTuple):
    """A simulated drive (every array NumPy, float64).

    Attributes:
        time_s: ``(T,)``; position: ``(T, 2)`` truth [m]; velocity: ``(T, 2)`` [m/s].
        stations: ``(S, 2)`` [m].
        heard: ``(T, S)`` bool, the station is measured at that epoch (the nearest max_links).
        serving: ``(T,)`` index of the nearest station (the TOF and TDOA reference).
        nlos: ``(T, S)`` bool, the link's state.
        e_dl, e_ul: ``(T, S)`` downlink / uplink errors [m].
        ranges: ``(T, S)`` true ranges [m].
    """

    time_s: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    stations: np.ndarray
    heard: np.ndarray
    serving: np.ndarray
    nlos: np.ndarray
    e_dl: np.ndarray
    e_ul: np.ndarray
    ranges: np.ndarray


def _random_route(rng, config, stations, t):
    """Constant speed, heading a Gaussian random walk, reflected inside the network's disc."""
    radius = np.max(np.linalg.norm(stations, axis=1)) + 0.3 * config.isd_m
    pos = np.zeros((len(t), 2))
    vel = np.zeros((len(t), 2))
    p = rng.uniform(-0.3, 0.3, 2) * config.isd_m
    h = rng.uniform(0, 2 * np.pi)
    dt = config.period_s
    steps = rng.standard_normal(len(t)) * np.deg2rad(config.heading_sd_deg) * np.sqrt(dt)
    for k in range(len(t)):
        v = config.speed_mps * np.array([np.cos(h), np.sin(h)])
        pos[k], vel[k] = p, v
        nxt = p + v * dt
        if np.linalg.norm(nxt) > radius:  # turn back towards the centre
            h = np.arctan2(-p[1], -p[0]) + rng.uniform(-0.5, 0.5)
            v = config.speed_mps * np.array([np.cos(h), np.sin(h)])
            nxt = p + v * dt
        p = nxt
        h = h + steps[k]
    return pos, vel


def _baseline_route(rng, config, stations, t):
    """Legs from station to neighbouring station (distance isd), offset 30 m off the sites."""
    near = np.linalg.norm(stations[:, None] - stations[None], axis=-1)
    adj = (near > 0.5 * config.isd_m) & (near < 1.5 * config.isd_m)
    total = config.speed_mps * (t[-1] - t[0])
    cur = int(rng.integers(len(stations)))
    verts = [stations[cur]]
    length = 0.0
    prev = -1
    while length < total + config.isd_m:
        options = [j for j in np.flatnonzero(adj[cur]) if j != prev] or list(np.flatnonzero(
            adj[cur]))
        nxt = int(rng.choice(options))
        verts.append(stations[nxt])
        length += near[cur, nxt]
        prev, cur = cur, nxt
    verts = np.array(verts)
    # stay 30 m beside the line so the device never sits on a station
    d = np.diff(verts, axis=0)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1, keepdims=True)
    verts = verts + 30.0 * np.r_[normal[:1], normal]
    cum = polyline_arclength(verts)
    s = config.speed_mps * (t - t[0]) + 0.1 * config.isd_m
    pos, tangent = point_on_polyline(verts, cum, s)
    return pos, config.speed_mps * tangent


def simulate_nlos_drive(config: NlosDriveConfig, seed: int) -> NlosDrive:
    """Simulate one drive (module docstring).

    Args:
        config: :class:`NlosDriveConfig`.
        seed: seed of every random stream.

    Returns:
        :class:`NlosDrive`.
    """
    rng_route, rng_state, rng_dl, rng_ul = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4))
    stations = hex_sites(config.num_rings, config.isd_m)
    S = len(stations)
    t = np.arange(config.num_epochs) * config.period_s
    route = _random_route if config.route == "random" else _baseline_route
    pos, vel = route(rng_route, config, stations, t)
    ranges = np.linalg.norm(pos[:, None] - stations[None], axis=-1)
    order = np.argsort(ranges, axis=1)
    heard = np.zeros_like(ranges, bool)
    np.put_along_axis(heard, order[:, : min(config.max_links, S)], True, axis=1)
    serving = order[:, 0]
    # per-link two-state chains, started from the stationary law
    share = config.p_enter / max(config.p_enter + config.p_exit, 1e-300)
    u = rng_state.uniform(size=(len(t), S))
    state = np.zeros((len(t), S), bool)
    state[0] = u[0] < share
    for k in range(1, len(t)):
        state[k] = np.where(state[k - 1], u[k] >= config.p_exit, u[k] < config.p_enter)
    state &= config.nlos

    def errors(rng):
        n = rng.standard_normal((len(t), S)) * config.sigma_los_m
        x = rng.exponential(config.nlos_scale_m, size=(len(t), S))
        return np.where(state, config.nlos_shift_m + x + n, n)

    return NlosDrive(t, pos, vel, stations, heard, serving, state, errors(rng_dl),
                     errors(rng_ul), ranges)
