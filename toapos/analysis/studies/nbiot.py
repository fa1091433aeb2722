"""The Chapter 4 study: NB-IoT OTDOA with NPRS over EPA/ETU channels (SPEC.md 5, 8.2).

Two levels, as system simulators do (the thesis used a proprietary one):

1. **Link level.** For each channel (EPA, ETU) and each per-sample SINR on a grid, simulate
   positioning occasions with :mod:`toapos.models.nprs`: N_NPRS = 40 subframes of the cell's
   NPRS through Rayleigh taps of the profile (block fading over the occasion [NIT]) and white
   noise, magnitude-averaged correlation and the first-tap estimator (4.3) with zeta = 0.5.
   The result is an empirical table of TOA errors [m] per (channel, SINR).
2. **System level.** 16 three-sector sites (4 x 4 rhombus, ISD 577 m, radio-distance
   wrap-around), a link budget for every cell, hearability, the K strongest cells with the
   strongest as reference, RSTDs (4.4)-(4.5) whose TOA errors are drawn from the link table at
   each link's SINR, and the estimators of SPEC 5.8: damped Gauss-Newton (3.7) on the WNLS cost
   with the correlated R for snapshots, and an EKF with the CV model (3.22) and innovation
   gating (4.7) for tracking under the five reporting cases of SPEC 5.7.

Every value the thesis leaves open is a field of :class:`NbiotConfig` (recorded in config.json
and report.md); the TDOA convention is the field log's, value = r_j - r_ref [A-7].
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from toapos._progress import progress
from toapos.analysis.report import Report
from toapos.constants import SPEED_OF_LIGHT
from toapos.models import channel as chan
from toapos.models import measurements as mm
from toapos.models import nprs
from toapos.models.geometry import rhombic_sites, wrapped_images

__all__ = [
    "NbiotConfig",
    "CASES",
    "THESIS_TABLE_4_3",
    "THESIS_STATIC_P90",
    "link_table",
    "Network",
    "make_network",
    "cell_sinr",
    "select_cells",
    "static_errors",
    "dynamic_errors",
    "run_study",
]


@dataclass(frozen=True)
class ReportingCase:
    """One RSTD reporting policy of SPEC.md 5.7.

    Attributes:
        case: case number 1..5.
        period_s: reporting period T_rep [s] (the EKF's T).
        num_rstd: RSTDs per report for periodic cases; the base number for on-demand ones.
        on_demand: ``None`` (periodic), ``"more"`` (case 4) or ``"fewer"`` (case 5).
        budget_max: cap on RSTDs per rolling minute (on-demand cases) [A-9].
    """

    case: int
    period_s: float
    num_rstd: int
    on_demand: str | None = None
    budget_max: int | None = None


#: The five cases of SPEC 5.7 (Table 4.3); cases 4 and 5 use a 4 s period [A-9].
CASES = (
    ReportingCase(1, 2.0, 2),
    ReportingCase(2, 3.0, 3),
    ReportingCase(3, 4.0, 5),
    ReportingCase(4, 4.0, 5, "more", 85),
    ReportingCase(5, 4.0, 2, "fewer", 45),
)

#: Thesis Table 4.3 (SPEC 8.2-D): (channel, case) -> mean, p67, p90 at 3/10/30 km/h and the
#: printed budget; rows taken as cases 1..5 in printed order [A-22].
THESIS_TABLE_4_3 = {
    ("EPA", 1): ((13, 15, 19), (14, 15, 17), (25, 29, 36), "60"),
    ("EPA", 2): ((14, 15, 18), (14, 14, 18), (26, 27, 35), "60"),
    ("EPA", 3): ((16, 15, 20), (16, 15, 18), (33, 31, 41), "75"),
    ("EPA", 4): ((12, 13, 16), (11, 13, 15), (22, 26, 32), "75-85"),
    ("EPA", 5): ((15, 19, 19), (14, 16, 18), (29, 34, 38), "35-45"),
    ("ETU", 1): ((99, 105, 135), (111, 116, 137), (178, 193, 238), "60"),
    ("ETU", 2): ((104, 111, 131), (115, 118, 145), (180, 195, 244), "75"),
    ("ETU", 3): ((87, 95, 117), (101, 103, 124), (160, 162, 213), "60"),
    ("ETU", 4): ((71, 80, 97), (80, 94, 110), (127, 142, 183), "75-85"),
    ("ETU", 5): ((100, 118, 118), (113, 128, 129), (188, 230, 223), "35-45"),
}

#: Thesis statement S4.1: static 90th-percentile error with 4 cells [m].
THESIS_STATIC_P90 = {"EPA": 76.0, "ETU": 495.0}


@dataclass(frozen=True)
class NbiotConfig:
    """Every setting of the study.  Fields marked [NIT] are not from the thesis (SPEC 5.5, 9.3).

    Attributes (thesis values): isd_m 577, 4 x 4 sites x 3 cells, num_nprs 40, period 160 ms,
    zeta 0.5, speeds 3/10/30 km/h, 50 Monte Carlo runs per curve.
    """

    isd_m: float = 577.0
    lattice: int = 4
    sector_azimuths_deg: tuple[float, ...] = (30.0, 150.0, 270.0)  # [NIT]
    tx_power_dbm: float = 46.0 - 10.0 * np.log10(100.0)  # 46 dBm in 20 MHz, one PRB [NIT]
    path_loss_a_db: float = 128.1  # 3GPP macro, d in km [NIT]
    path_loss_b_db: float = 37.6
    min_distance_m: float = 35.0  # [NIT]
    shadowing_db: float = 8.0  # log-normal, per site and run [NIT]
    antenna_slope_db: float = 12.0  # -min(12 (phi/70)^2, 20) dB [NIT]
    antenna_beamwidth_deg: float = 70.0
    antenna_backoff_db: float = 20.0
    noise_figure_db: float = 9.0  # [NIT]
    bandwidth_hz: float = 180e3
    vshift_reuse: int = 6  # NPRS collide only within the same v-shift (PCI mod 6) [NIT]
    detect_sinr_db: float = -13.0  # hearability per sample (3GPP RSTD Es/Iot floor) [NIT]
    num_nprs: int = 40
    nprs_period_ms: float = 160.0
    zeta: float = 0.5
    snr_grid_db: tuple[float, ...] = tuple(float(x) for x in np.arange(-13.0, 32.0, 3.0))
    link_occasions: int = 150  # occasions per (channel, SINR) of the link table [NIT]
    channels: tuple[str, ...] = ("EPA", "ETU")
    static_cells: tuple[int, ...] = (3, 4, 5, 6)
    runs: int = 50
    static_positions_per_run: int = 20  # a run = one shadowing draw with these positions [NIT]
    speeds_kmh: tuple[float, ...] = (3.0, 10.0, 30.0)
    duration_s: float = 600.0  # [NIT]
    turn_every_m: float = 200.0  # trajectory: random heading change every 200 m [NIT]
    max_turn_deg: float = 90.0
    ekf_sigma_w: float = 0.5  # m/s^2 [NIT]
    ekf_p0_std: tuple[float, float] = (500.0, 10.0)  # position [m], velocity [m/s] [NIT]
    gate_probability: float = 0.9973  # |nu_j| <= 3 sqrt(S_jj) per component (SPEC 4.7) [NIT]
    gate_after_s: float = 60.0  # no gating during the first minute of tracking [NIT]
    gate_max_misses: int = 2  # track-loss guard: accept a report after 2 fully rejected [NIT]
    ekf_iterations: int = 10  # iterated EKF (SPEC 4.4): 10 passes, tol 1e-3 m [NIT]
    extra_sinr_db: float = -3.0  # case 4: extra RSTDs from cells above this SINR
    strong_sinr_db: float = 0.0  # case 5: a third RSTD only if its cell is above this
    max_rstd: int = 8
    lost_after_m: float = 200.0  # a run ending farther off than this counts as lost [NIT]
    sigma_floor_m: float = 5.0  # floor of the per-link sigma used in R [NIT]
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# Link level
# ---------------------------------------------------------------------------------------------


def link_table(key, config: NbiotConfig, *, quiet: bool = True) -> dict[str, np.ndarray]:
    """Empirical TOA errors [m] of the NPRS receiver per channel and per-sample SINR.

    Each occasion draws a true delay uniform in [0.5, 12] us, Rayleigh taps of the profile
    (constant over the occasion), noise at the SINR, and a reference cell id; the error is
    (tau_hat - tau) c with the receiver's calibrated first-tap estimate.

    Returns:
        ``{channel: (num_snr, link_occasions)}`` errors [m].
    """
    ref = jnp.asarray(nprs.nprs_occasion(1, config.num_nprs))
    offset = nprs.first_tap_offset(ref, zeta=config.zeta)
    out = {}
    batch = 25
    for name in config.channels:
        profile = chan.PROFILES[name]

        @jax.jit
        def run(keys, snr, profile=profile):
            def one(k):
                kd, kt, kn = jax.random.split(k, 3)
                delay = jax.random.uniform(kd, minval=0.5e-6, maxval=12e-6)
                taps = chan.draw_taps(kt, profile)
                tau = nprs.estimate_toa(kn, ref, delay, taps, jnp.asarray(profile.delays_s), snr,
                                        zeta=config.zeta, offset_s=offset)
                return (tau - delay) * SPEED_OF_LIGHT

            return jax.lax.map(one, keys)

        rows = []
        grid = config.snr_grid_db
        for i in progress(range(len(grid)), desc=f"link level {name}", quiet=quiet):
            keys = jax.random.split(jax.random.fold_in(jax.random.fold_in(key, i), len(name)),
                                    config.link_occasions)
            errs = [np.asarray(run(keys[j:j + batch], grid[i]))
                    for j in range(0, config.link_occasions, batch)]
            rows.append(np.concatenate(errs))
        out[name] = np.stack(rows)
    return out


def _table_index(config: NbiotConfig, sinr_db: np.ndarray) -> np.ndarray:
    grid = np.asarray(config.snr_grid_db)
    return np.abs(np.asarray(sinr_db)[..., None] - grid).argmin(axis=-1)


def _robust_sigma(errors: np.ndarray) -> np.ndarray:
    """Per-SINR spread of the link errors: 1.4826 x MAD (outliers are what gating is for)."""
    med = np.median(errors, axis=-1, keepdims=True)
    return 1.4826 * np.median(np.abs(errors - med), axis=-1)


# ---------------------------------------------------------------------------------------------
# System level
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Network:
    """Sites and cells of the study.

    Attributes:
        sites: ``(num_sites, 2)`` [m]; wrap: ``(2, 2)`` torus wrap vectors [m].
        cell_site: ``(num_cells,)`` site index of each cell; cell_azimuth: ``(num_cells,)`` [deg].
        cell_vshift: ``(num_cells,)`` NPRS frequency shift (cell id mod reuse).
    """

    sites: np.ndarray
    wrap: np.ndarray
    cell_site: np.ndarray
    cell_azimuth: np.ndarray
    cell_vshift: np.ndarray


def make_network(config: NbiotConfig) -> Network:
    """16 macro sites with 3 cells each on a rhombic torus (SPEC 5.5, Table 8.2-C)."""
    sites, wrap = rhombic_sites(config.lattice, config.isd_m)
    nsec = len(config.sector_azimuths_deg)
    cell_site = np.repeat(np.arange(len(sites)), nsec)
    cell_az = np.tile(np.asarray(config.sector_azimuths_deg), len(sites))
    cell_id = np.arange(len(cell_site))
    return Network(sites, wrap, cell_site, cell_az, cell_id % config.vshift_reuse)


def cell_sinr(config: NbiotConfig, net: Network, positions: np.ndarray,
              shadowing_db: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample SINR of every cell and the site images heard, at each position.

    Received power = P_tx - PL(d) - shadowing(site) + antenna gain(angle off the sector
    azimuth); noise = -174 dBm/Hz + 10 log10(B) + NF; interference = the cells with the same
    v-shift (their NPRS collide) [NIT].

    Args:
        positions: ``(..., 2)`` [m]; shadowing_db: ``(num_sites,)`` per-site shadowing [dB].

    Returns:
        ``(sinr_db (..., num_cells), images (..., num_sites, 2))``.
    """
    images = wrapped_images(positions, net.sites, net.wrap)
    d = images[..., net.cell_site, :] - np.asarray(positions)[..., None, :]  # site -> UE is -d
    dist = np.maximum(np.linalg.norm(d, axis=-1), config.min_distance_m)
    pl = config.path_loss_a_db + config.path_loss_b_db * np.log10(dist / 1000.0)
    bearing = np.degrees(np.arctan2(-d[..., 1], -d[..., 0]))
    off = (bearing - net.cell_azimuth + 180.0) % 360.0 - 180.0
    gain = -np.minimum(config.antenna_slope_db * (off / config.antenna_beamwidth_deg) ** 2,
                       config.antenna_backoff_db)
    rx_dbm = config.tx_power_dbm - pl - shadowing_db[net.cell_site] + gain
    noise_mw = 10.0 ** ((-174.0 + 10 * np.log10(config.bandwidth_hz) + config.noise_figure_db)
                        / 10.0)
    rx_mw = 10.0 ** (rx_dbm / 10.0)
    same = net.cell_vshift[:, None] == net.cell_vshift[None, :]
    interf = rx_mw @ same.astype(float).T - rx_mw  # sum over same-v-shift cells, minus self
    sinr = 10.0 * np.log10(rx_mw / (noise_mw + interf))
    return sinr, images


def select_cells(net: Network, sinr_db: np.ndarray, num_cells: int,
                 detect_db: float) -> np.ndarray:
    """The ``num_cells`` strongest heard cells, unique sites first (SPEC 5.6, 5.8).

    The reference is the strongest cell.  Cells of a site already chosen carry no extra
    geometry, so they are taken only when too few unique sites are heard.

    Args:
        sinr_db: ``(num_cells_total,)`` SINR of every cell at one position.

    Returns:
        ``(n,)`` cell indices, strongest first, ``n <= num_cells`` (fewer when fewer are heard).
    """
    order = np.argsort(-sinr_db)
    heard = order[sinr_db[order] >= detect_db]
    chosen, sites = [], set()
    for c in heard:
        if net.cell_site[c] not in sites:
            chosen.append(c)
            sites.add(net.cell_site[c])
        if len(chosen) == num_cells:
            return np.asarray(chosen)
    for c in heard:  # fill with same-site cells ("not always achievable", SPEC 5.5)
        if c not in chosen:
            chosen.append(c)
        if len(chosen) == num_cells:
            break
    return np.asarray(chosen, dtype=int)


def _tdoa_spec(m_max: int):
    """A function (station, ref, mask) -> MeasurementSpec of ``m_max`` TDOA rows (traceable)."""
    kind = jnp.full(m_max, mm.TDOA, dtype=jnp.int32)
    none = -jnp.ones(m_max, jnp.int32)

    def spec_of(st, rf, mk):
        return mm.MeasurementSpec(kind, st, rf, mk, none, none, jnp.zeros(m_max),
                                  jnp.full(m_max, 3.5), jnp.ones(m_max))

    return spec_of


def _report(config, net, table, sigma_tab, rng, pos, sinr, images, cells, m_max):
    """One RSTD report: padded (y, spec arrays, R) for the chosen cells; ref = cells[0]."""
    y = np.zeros(m_max)
    st = np.zeros((m_max, 2))
    ref = np.zeros((m_max, 2))
    mask = np.zeros(m_max, bool)
    cov = np.eye(m_max)
    if len(cells) < 2:
        return y, st, ref, mask, cov
    idx = _table_index(config, sinr[cells])
    draws = table[idx, rng.integers(0, table.shape[1], size=len(cells))]
    site_pos = images[net.cell_site[cells]]
    r = np.linalg.norm(site_pos - pos, axis=-1)
    toa = r + draws
    n = len(cells) - 1
    y[:n] = toa[1:] - toa[0]
    st[:n] = site_pos[1:]
    ref[:n] = site_pos[0]
    mask[:n] = True
    sig = np.maximum(sigma_tab[idx], config.sigma_floor_m)
    cov[:n, :n] = np.diag(sig[1:] ** 2) + sig[0] ** 2  # R = diag(s_j^2) + s_ref^2 11^T
    return y, st, ref, mask, cov


def static_errors(config: NbiotConfig, tables: dict, *, quiet: bool = True) -> dict:
    """Static snapshots: damped GN (3.7) on WNLS (3.2c), init at the serving site (SPEC 5.8).

    Returns:
        ``{(channel, num_cells): dict(errors (n,), heard (n,))}`` horizontal errors [m] and the
        number of cells actually used per snapshot.
    """
    from toapos.inference.snapshot import damped_gauss_newton
    from toapos.models.noise import GaussianNoise

    net = make_network(config)
    rng = np.random.default_rng([config.seed, 41])
    m_max = max(config.static_cells) - 1
    n_pos = config.runs * config.static_positions_per_run
    # positions uniform over the torus (its rhombus), shadowing per run
    positions = rng.uniform(size=(n_pos, 2)) @ net.wrap
    shadow = rng.normal(0.0, config.shadowing_db, size=(config.runs, len(net.sites)))
    run_of = np.repeat(np.arange(config.runs), config.static_positions_per_run)
    spec_of = _tdoa_spec(m_max)
    solve = jax.jit(jax.vmap(
        lambda y, st, rf, mk, cov, t0: damped_gauss_newton(y, spec_of(st, rf, mk),
                                                           GaussianNoise(cov), t0)))
    out = {}
    sinr_all, images_all = [], []
    for r in range(config.runs):
        sel = run_of == r
        s, im = cell_sinr(config, net, positions[sel], shadow[r])
        sinr_all.append(s)
        images_all.append(im)
    sinr_all = np.concatenate(sinr_all)
    images_all = np.concatenate(images_all)
    jobs = [(c, k) for c in config.channels for k in config.static_cells]
    for ch, k in progress(jobs, desc="static", quiet=quiet):
        table = tables[ch]
        sigma_tab = _robust_sigma(table)
        batch = [_report(config, net, table, sigma_tab, rng, positions[i], sinr_all[i],
                         images_all[i], select_cells(net, sinr_all[i], k, config.detect_sinr_db),
                         m_max) + (images_all[i][net.cell_site[np.argmax(sinr_all[i])]],)
                 for i in range(n_pos)]
        y, st, rf, mk, cov, t0 = (np.stack(a) for a in zip(*batch, strict=True))
        res = solve(*(jnp.asarray(a) for a in (y, st, rf, mk, cov, t0)))
        err = np.linalg.norm(np.asarray(res.theta) - positions, axis=-1)
        out[(ch, k)] = {"errors": err, "heard": mk.sum(axis=1) + 1,
                        "converged": np.asarray(res.converged)}
    return out


def trajectory(rng, config: NbiotConfig, speed_kmh: float, period_s: float,
               net: Network) -> np.ndarray:
    """Asset-tracking path [NIT]: random start on the torus, constant speed, a random heading
    change of up to +-max_turn_deg every turn_every_m metres.  Returns ``(T, 2)`` [m] at the
    report times 0, T_rep, 2 T_rep, ... (unwrapped coordinates)."""
    v = speed_kmh / 3.6
    times = np.arange(0.0, config.duration_s, period_s)
    start = rng.uniform(size=2) @ net.wrap
    heading = rng.uniform(0, 2 * np.pi)
    dist = v * times
    seg = np.floor(dist / config.turn_every_m).astype(int)
    turns = np.cumsum(np.radians(rng.uniform(-config.max_turn_deg, config.max_turn_deg,
                                             size=seg.max() + 2)))
    headings = heading + np.concatenate([[0.0], turns])
    pos = np.zeros((len(times), 2))
    p = start.copy()
    last = 0.0
    for i, d in enumerate(dist):
        # integrate along the piecewise-constant heading
        while last < d:
            s = int(np.floor(last / config.turn_every_m))
            nxt = min((s + 1) * config.turn_every_m, d)
            h = headings[s]
            p = p + (nxt - last) * np.array([np.cos(h), np.sin(h)])
            last = nxt
        pos[i] = p
    return pos


def _num_rstd(case: ReportingCase, config: NbiotConfig, sinr_sorted: np.ndarray,
              used_last_minute: int) -> int:
    """RSTDs in this report under ``case`` (SPEC 5.7 [A-9])."""
    if case.on_demand is None:
        n = case.num_rstd
    elif case.on_demand == "more":
        extra = int(np.sum(sinr_sorted[case.num_rstd + 1:] >= config.extra_sinr_db))
        n = case.num_rstd + extra
    else:  # "fewer": a third RSTD only when its cell is strong
        strong = len(sinr_sorted) > 3 and sinr_sorted[3] >= config.strong_sinr_db
        n = 3 if strong else 2
    if case.budget_max is not None:
        n = min(n, case.budget_max - used_last_minute)
    return int(max(min(n, config.max_rstd), 0))


def dynamic_errors(config: NbiotConfig, tables: dict, *, quiet: bool = True,
                   cases: tuple[ReportingCase, ...] = CASES) -> dict:
    """EKF-CV tracking of RSTD reports under each case, speed and channel (SPEC 5.8).

    Returns:
        ``{(channel, case, speed): dict(errors (runs, T), budget (runs,), times (T,))}``.
    """
    from toapos.inference.kalman import extended_kalman_filter
    from toapos.models.dynamics import constant_velocity

    net = make_network(config)
    m_max = config.max_rstd
    spec_of = _tdoa_spec(m_max)

    def h(state, sp):
        return mm.predict(state, spec_of(*sp))

    def filt(x0, p0, dyn, cov, y, st, rf, mk, *, w):
        """IEKF, gated from step ``w`` on: gating a filter that has not converged yet rejects
        the good measurements and loses lock; after ``gate_max_misses`` fully rejected reports
        the next one is taken whole (track-loss guard) [NIT]."""
        res = extended_kalman_filter(
            x0, p0, dyn, h, cov, y, (st, rf, mk), mk, num_iter=config.ekf_iterations,
            gate_probability=config.gate_probability, gate="component",
            gate_steps=jnp.arange(y.shape[0]) >= w, gate_max_misses=config.gate_max_misses)
        return res.filtered_means

    filters: dict[int, object] = {}  # one compiled filter per warm-up length (shape)
    out = {}
    jobs = [(ch, c, v) for ch in config.channels for c in cases for v in config.speeds_kmh]
    for ch, case, speed in progress(jobs, desc="tracking", quiet=quiet):
        table = tables[ch]
        sigma_tab = _robust_sigma(table)
        rng = np.random.default_rng([config.seed, 7, case.case, int(speed * 10),
                                     config.channels.index(ch)])
        per_run, truths, starts, budgets = [], [], [], []
        for _ in range(config.runs):
            pos = trajectory(rng, config, speed, case.period_s, net)
            shadow = rng.normal(0.0, config.shadowing_db, size=len(net.sites))
            sinr, images = cell_sinr(config, net, pos, shadow)
            steps, history = [], []
            for t in range(len(pos)):
                window = int(round(60.0 / case.period_s))
                used = int(sum(history[-(window - 1):])) if window > 1 else 0
                ss = np.sort(sinr[t])[::-1]
                n = _num_rstd(case, config, ss, used)
                cells = select_cells(net, sinr[t], n + 1, config.detect_sinr_db) if n else []
                rep = _report(config, net, table, sigma_tab, rng, pos[t], sinr[t], images[t],
                              np.asarray(cells, dtype=int), m_max)
                history.append(int(rep[3].sum()))
                steps.append(rep)
            serving = images[0][net.cell_site[np.argmax(sinr[0])]]
            starts.append(np.concatenate([serving, np.zeros(2)]))
            per_run.append([np.stack(a) for a in zip(*steps, strict=True)])
            truths.append(pos)
            budgets.append(np.sum(history) / (len(pos) * case.period_s / 60.0))
        y, st, rf, mk, cov = (np.stack([r[i] for r in per_run]) for i in range(5))
        warm_steps = max(1, min(y.shape[1] - 1, int(round(config.gate_after_s / case.period_s))))
        if warm_steps not in filters:
            filters[warm_steps] = jax.jit(jax.vmap(partial(filt, w=warm_steps),
                                                   in_axes=(0, None, None, 0, 0, 0, 0, 0)))
        run_filter = filters[warm_steps]
        dyn = constant_velocity(case.period_s, config.ekf_sigma_w)
        sp, sv = config.ekf_p0_std
        p0 = jnp.diag(jnp.asarray([sp**2, sp**2, sv**2, sv**2]))
        res = run_filter(jnp.asarray(np.stack(starts)), p0, dyn, jnp.asarray(cov), jnp.asarray(y),
                         jnp.asarray(st), jnp.asarray(rf), jnp.asarray(mk))
        est = np.asarray(res)[..., :2]
        out[(ch, case.case, speed)] = {
            "errors": np.linalg.norm(est - np.stack(truths), axis=-1),
            "budget": np.asarray(budgets),
            "times": np.arange(y.shape[1]) * case.period_s,
        }
    return out


# ---------------------------------------------------------------------------------------------
# Figures and report
# ---------------------------------------------------------------------------------------------


def _cdf(ax, values, **kw):
    v = np.sort(np.asarray(values))
    ax.plot(v, np.arange(1, v.size + 1) / v.size, **kw)


def _figures(report: Report, config, tables, static, dynamic, example_path):
    import matplotlib.pyplot as plt

    net = make_network(config)
    # Fig. 4.2: layout and one trajectory
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    corners = np.array([[0, 0], net.wrap[0], net.wrap[0] + net.wrap[1], net.wrap[1], [0, 0]])
    ax.plot(corners[:, 0], corners[:, 1], "k--", lw=0.8, label="wrap-around torus")
    ax.plot(net.sites[:, 0], net.sites[:, 1], "o", color="red", label="sites (3 cells each)")
    for s in net.sites:
        for az in config.sector_azimuths_deg:
            a = np.radians(az)
            ax.plot([s[0], s[0] + 120 * np.cos(a)], [s[1], s[1] + 120 * np.sin(a)], "r-", lw=0.6)
    ax.plot(example_path[:, 0], example_path[:, 1], "b-", lw=1.2, label="UE trajectory (10 km/h)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("16 sites, ISD 577 m, with radio-distance wrap-around")
    report.figure(fig, "nbiot_layout", "Fig. 4.2: sites (red, sector azimuths as ticks) and an "
                  "example trajectory (unwrapped; the radio distance wraps on the torus).")
    # link level
    fig, ax = plt.subplots(figsize=(6.5, 4))
    grid = np.asarray(config.snr_grid_db)
    for ch, col in zip(config.channels, ("tab:green", "tab:red"), strict=False):
        e = tables[ch]
        ax.plot(grid, np.mean(e, axis=1), "-", color=col, label=f"{ch} mean")
        ax.plot(grid, np.percentile(np.abs(e), 90, axis=1), "--", color=col, label=f"{ch} |e| p90")
        ax.plot(grid, _robust_sigma(e), ":", color=col, label=f"{ch} robust sd")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("per-sample SINR [dB]")
    ax.set_ylabel("TOA error [m]")
    ax.set_title(f"NPRS first-tap TOA errors, N_NPRS = {config.num_nprs}")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    report.figure(fig, "nbiot_link_level", "Link level: TOA error of the first-tap receiver "
                  "(4.3) against SINR; mean (bias), 90th percentile of |error|, robust sd.")
    # Fig. 4.3: static CDFs
    fig, axes = plt.subplots(1, len(config.channels), figsize=(11, 4), sharey=True)
    for ax, ch in zip(np.atleast_1d(axes), config.channels, strict=True):
        for k in config.static_cells:
            d = static[(ch, k)]
            _cdf(ax, np.where(d["converged"], d["errors"], np.inf),
                 label=f"{k} cells ({100 * np.mean(~d['converged']):.0f}% failed)")
        ax.set_xscale("log")
        ax.set_xlim(1.0, 1e4)
        ax.set_xlabel("horizontal error [m]")
        ax.set_title(f"static, {ch}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    np.atleast_1d(axes)[0].set_ylabel("CDF")
    report.figure(fig, "nbiot_static_cdf", "Fig. 4.3: CDFs of the static horizontal error "
                  "(damped Gauss-Newton, WNLS with correlated R) by the number of measured cells; "
                  "snapshots the estimator reports as failed count as infinite errors.")
    # Fig. 4.4: case 1 at the top speed
    vmax = max(config.speeds_kmh)
    fig, axes = plt.subplots(1, len(config.channels), figsize=(11, 3.8), sharey=False)
    for ax, ch in zip(np.atleast_1d(axes), config.channels, strict=True):
        d = dynamic[(ch, 1, vmax)]
        e = d["errors"]
        ax.fill_between(d["times"], e.min(axis=0), e.max(axis=0), alpha=0.3, label="min-max")
        ax.plot(d["times"], e.mean(axis=0), "b-", lw=1, label="mean")
        ax.set_yscale("log")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("horizontal error [m]")
        ax.set_title(f"EKF, case 1, {vmax:g} km/h, {ch} ({config.runs} runs)")
        ax.legend(fontsize=8)
    report.figure(fig, "nbiot_ekf_time", "Fig. 4.4: EKF error over time for case 1 at "
                  f"{vmax:g} km/h: min-max over the runs (band) and mean (line).")
    # Fig. 4.5 (cases 2, 3) and 4.6 (cases 3, 4, 5 at the top speed)
    for name, cases, speeds, caption in (
        ("nbiot_cases_2_3", (2, 3), config.speeds_kmh,
         "Fig. 4.5: CDFs of the EKF error, case 2 (solid) against case 3 (dashed), per speed."),
        ("nbiot_cases_3_4_5", (3, 4, 5), (vmax,),
         f"Fig. 4.6: CDFs of the EKF error at {vmax:g} km/h, cases 3, 4 (on demand, more) and "
         "5 (on demand, fewer)."),
    ):
        fig, axes = plt.subplots(1, len(config.channels), figsize=(11, 4), sharey=True)
        styles = ["-", "--", ":"]
        for ax, ch in zip(np.atleast_1d(axes), config.channels, strict=True):
            for si, v in enumerate(speeds):
                for ci, c in enumerate(cases):
                    _cdf(ax, dynamic[(ch, c, v)]["errors"].ravel(),
                         ls=styles[ci], color=f"C{si}", label=f"case {c}, {v:g} km/h")
            ax.set_xscale("log")
            ax.set_xlabel("horizontal error [m]")
            ax.set_title(f"EKF, {ch}")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        np.atleast_1d(axes)[0].set_ylabel("CDF")
        report.figure(fig, name, caption)


def run_study(out_dir, config: NbiotConfig = NbiotConfig(), *, quiet: bool = False) -> Path:
    """Run the whole Chapter 4 study into ``out_dir``; returns the path of report.md."""
    import pandas as pd

    from toapos.io import write_json, write_table

    out = Path(out_dir)
    t0 = time.perf_counter()
    key = jax.random.PRNGKey(config.seed)
    tables = link_table(key, config, quiet=quiet)
    t_link = time.perf_counter() - t0
    static = static_errors(config, tables, quiet=quiet)
    t_static = time.perf_counter() - t0 - t_link
    dynamic = dynamic_errors(config, tables, quiet=quiet)
    t_dyn = time.perf_counter() - t0 - t_link - t_static

    rows = []
    for (ch, k), d in static.items():
        # a snapshot the estimator reports as failed counts as an infinite error: percentiles
        # above the success rate are then honestly infinite, never a confident wrong number
        ok = d["converged"]
        e = np.where(ok, d["errors"], np.inf)
        q = lambda p, e=e: float(np.quantile(e, p / 100.0, method="inverted_cdf"))  # noqa: E731
        rows.append({"channel": ch, "cells": k, "p50_m": q(50), "p67_m": q(67), "p90_m": q(90),
                     "mean_converged_m": float(d["errors"][ok].mean()) if ok.any() else np.nan,
                     "failed_share": float(np.mean(~ok)),
                     "share_fewer_cells_heard": float(np.mean(d["heard"] < k)),
                     "thesis_p90_m": THESIS_STATIC_P90[ch] if k == 4 else float("nan")})
    static_df = pd.DataFrame(rows)
    drows = []
    for (ch, c, v), d in dynamic.items():
        e = d["errors"].ravel()
        th = THESIS_TABLE_4_3.get((ch, c))
        vi = config.speeds_kmh.index(v) if th and len(config.speeds_kmh) == 3 else None
        drows.append({
            "channel": ch, "case": c, "speed_kmh": v, "mean_m": e.mean(),
            "median_m": np.median(e),
            "p67_m": np.percentile(e, 67), "p90_m": np.percentile(e, 90),
            "lost_runs": float(np.mean(d["errors"][:, -1] > config.lost_after_m)),
            "budget_per_min": float(np.mean(d["budget"])),
            "thesis_mean_m": th[0][vi] if vi is not None else float("nan"),
            "thesis_p67_m": th[1][vi] if vi is not None else float("nan"),
            "thesis_p90_m": th[2][vi] if vi is not None else float("nan"),
            "thesis_budget": th[3] if th else "",
        })
    dyn_df = pd.DataFrame(drows)
    write_table(out / "static.csv", static_df)
    write_table(out / "tracking.csv", dyn_df)
    cfg = config.to_dict()
    cfg["cases"] = [asdict(c) for c in CASES]
    write_json(out / "config.json", cfg)

    report = Report(out, "NB-IoT OTDOA study (thesis Chapter 4)")
    report.text(
        f"NPRS with N_NPRS = {config.num_nprs} subframes every {config.nprs_period_ms:g} ms over "
        f"EPA/ETU channels; {config.lattice ** 2} sites x {len(config.sector_azimuths_deg)} cells,"
        f" ISD {config.isd_m:g} m with wrap-around; {config.runs} Monte Carlo runs per curve. "
        "Link level: the NPRS receiver of `toapos.models.nprs` (first-tap threshold 0.5, "
        "magnitude-averaged correlation); system level: link budget, hearability, the K "
        "strongest cells, RSTDs with TOA errors drawn from the link-level table at each link's "
        "SINR, damped Gauss-Newton snapshots and EKF-CV tracking with gating."
    )
    example = trajectory(np.random.default_rng(config.seed), config, 10.0, 4.0,
                         make_network(config))
    _figures(report, config, tables, static, dynamic, example)
    report.heading("Static positioning")
    report.text("Horizontal errors of damped Gauss-Newton initialised at the serving site. "
                "`failed_share`: snapshots the estimator reports as not converged (they count as "
                "infinite errors in the percentiles); `share_fewer_cells_heard`: snapshots where "
                "fewer cells than asked were heard (failure mode S4.2). The thesis reports 76 m "
                "(EPA) and 495 m (ETU) as 90th percentiles with 4 cells (S4.1).")
    report.table(static_df, floatfmt=".3g")
    report.heading("Tracking under reporting budgets (Table 4.3)")
    report.text("Pooled per-epoch horizontal errors of the EKF [A-10]; `budget_per_min` is the "
                "measured number of RSTDs per minute; `lost_runs` is the share of runs whose "
                f"final error exceeds {config.lost_after_m:g} m: an EKF that has locked onto a "
                "wrong position (gating then rejects the good reports), which drives the means "
                "of some EPA rows far above their medians. Thesis rows are taken as cases 1..5 in "
                "printed order [A-22]; compare by case definition, and expect orders of "
                "magnitude, not digits: the thesis's system simulator is not public.")
    report.table(dyn_df, floatfmt=".3g")
    report.heading("Configuration")
    report.text("Every setting, [NIT] marks values the thesis does not give "
                "(also in `config.json`):")
    report.text("```\n" + json.dumps(cfg, indent=1, default=float) + "\n```")
    report.text(f"Wall time: link level {t_link:.1f} s, static {t_static:.1f} s, "
                f"tracking {t_dyn:.1f} s.")
    return report.write()


def quick_config(**overrides) -> NbiotConfig:
    """A small configuration for tests and the demo (minutes become seconds)."""
    base = NbiotConfig(num_nprs=10, link_occasions=25, runs=4, static_positions_per_run=10,
                       duration_s=120.0, snr_grid_db=tuple(float(x) for x in range(-13, 32, 6)))
    return replace(base, **overrides)

