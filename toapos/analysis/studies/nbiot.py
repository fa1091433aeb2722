"""The Chapter 4 study: NB-IoT OTDOA with NPRS over EPA/ETU channels, ``toapos study nbiot``.

Two levels, as system simulators do (the thesis used a proprietary one):

1. **Link level.** For each channel (EPA, ETU), each UE speed (0 for the static snapshots) and
   each per-sample SINR on a grid, simulate positioning occasions with the band-limited NPRS
   receiver of :mod:`toapos.models.nprs`: N_NPRS = 40 subframes of the cell's NPRS through
   Rayleigh taps of the profile -- block fading for a static UE, Clarke/Jakes time-varying
   fading at f_D = v f_c / c for a moving one [S-8] -- and white noise; coherently averaged
   correlation [A-6] (which loses signal, not gains diversity, when the channel changes within
   the occasion), the first-tap estimator (4.3) with zeta = 0.5, and the peak-to-noise-floor
   detection test [S-7].  Each occasion gives a TOA error, a detection flag and the occasion's
   channel gain: an empirical link table per (channel, speed, SINR).
2. **System level.** 16 three-sector sites (4 x 4 rhombus, ISD 577 m, radio-distance
   wrap-around), a link budget for every cell, and per report and cell one occasion drawn from
   the link table at the cell's mean SINR.  The occasion's gain enters the SINR that ranks the
   cells [S-6] (a cell in a deep fade is not among the strongest); a cell is heard when that
   SINR reaches the hearability floor and the occasion passed the detection test.  The K
   strongest heard cells, unique sites first, with the strongest as reference, give the RSTDs
   (4.4)-(4.5); R = diag(s_j^2) + s_ref^2 11^T [A-8] with s the whole spread (standard
   deviation) of the detected link errors at the cell's occasion SINR [S-9].  Estimators (thesis
   Sec. 4.3.3): damped Gauss-Newton (3.7) on the WNLS cost for snapshots, a failed one
   reporting its serving cell's site [N-21]; the EKF of Algorithm 2 with the CV model (3.22),
   the process noise of the trajectory's turns [S-12] and the velocity prior of the speed class
   [N-46], started at the first report's snapshot fix [N-49], chi-square gating of the whole
   innovation from the first report, and a re-start from the snapshot fix of the report after
   repeated rejections [S-10] or when the fixes of two-RSTD reports keep disagreeing with the
   track [N-48], report after report or pooled over the last minute [N-63]; a two-RSTD fix is
   the crossing of its two hyperbolas (closed form) that the reference cell favours [N-47].
   Beyond the thesis, two pieces of information a positioning server has: the serving cell's
   coverage model, a pseudo-measurement applied when the filtered position leaves it [N-54]
   (per serving-power class and the place of the second-strongest cell [N-69]), and three-cell
   reports without three collinear sites [N-55].
3. **Bound** (thesis Ch. 7.2, future work): the CRLB of NB-IoT OTDOA for the network geometry
   and the SINRs of the chosen cells -- per cell the delay bound of the NPRS at the occasion's
   SINR, combined over the RSTDs with the common-reference R [S-11] -- against the static errors.

Every value the thesis leaves open is a field of :class:`NbiotConfig` (recorded in config.json
and report.md); the TDOA convention is the field log's, value = r_j - r_ref [A-7].
Contract: :func:`run` (config -> :class:`NbiotResult`, no I/O) and :func:`write`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from functools import cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from toapos._progress import progress
from toapos.analysis.bounds import crlb_rmse
from toapos.constants import SPEED_OF_LIGHT
from toapos.inference.kalman import condition_on, gate_thresholds, predict
from toapos.models import channel as chan
from toapos.models import measurements as mm
from toapos.models import nprs
from toapos.models.geometry import rhombic_sites, wrapped_images

__all__ = [
    "CASES",
    "CoverageModel",
    "THESIS_STATIC_P90",
    "THESIS_TABLE_4_3",
    "MEAN_RATIO_TARGET",
    "LOST_TARGET",
    "LinkTable",
    "Network",
    "NbiotConfig",
    "NbiotResult",
    "ReportingCase",
    "build_reports",
    "cell_power_dbm",
    "cell_sinr",
    "coverage_inflation",
    "coverage_model",
    "coverage_prior",
    "crlb_static",
    "draw_links",
    "dynamic_errors",
    "link_sigma",
    "link_table",
    "make_network",
    "neighbour_class",
    "prefer_non_collinear",
    "process_noise_sigma",
    "quick_config",
    "run",
    "select_cells",
    "sector_offsets",
    "select_cells_batch",
    "static_errors",
    "toa_crlb_m",
    "track_lazily",
    "track_with_restarts",
    "tracking_gain_rows",
    "write",
]


@dataclass(frozen=True)
class ReportingCase:
    """One RSTD reporting policy of thesis Table 4.3 [A-9].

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


#: The five cases of thesis Table 4.3; cases 4 and 5 use a 4 s period [A-9].
CASES = (
    ReportingCase(1, 2.0, 2),
    ReportingCase(2, 3.0, 3),
    ReportingCase(3, 4.0, 5),
    ReportingCase(4, 4.0, 5, "more", 85),
    ReportingCase(5, 4.0, 2, "fewer", 45),
)

#: Thesis Table 4.3: (channel, case) -> mean, p67, p90 at 3/10/30 km/h and the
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

#: The project's acceptance target for Table 4.3 (not the thesis's): per row, the mean over the
#: thesis's mean within these bounds, and at most ``LOST_TARGET`` of the runs lost [N-23].
MEAN_RATIO_TARGET = {"EPA": (0.0, 2.0), "ETU": (0.6, 1.5)}
LOST_TARGET = 0.02


@dataclass(frozen=True)
class NbiotConfig:
    """Every setting of the study.  [N-n] = not from the thesis (docs/assumptions.md, N-15 to
    N-23); [S-n] = the study's own documented choices (docs/assumptions.md,
    "S · The studies' own choices").

    Attributes (thesis values): isd_m 577, 4 x 4 sites x 3 cells, num_nprs 40, period 160 ms,
    zeta 0.5, speeds 3/10/30 km/h, 50 Monte Carlo runs per curve.
    """

    isd_m: float = 577.0
    lattice: int = 4
    sector_azimuths_deg: tuple[float, ...] = (30.0, 150.0, 270.0)  # [N-18]
    tx_power_dbm: float = 46.0 - 10.0 * np.log10(100.0)  # 46 dBm in 20 MHz, one PRB [N-19]
    path_loss_a_db: float = 128.1  # 3GPP macro, d in km [N-19]
    path_loss_b_db: float = 37.6
    min_distance_m: float = 35.0  # [N-19]
    shadowing_db: float = 8.0  # log-normal, per site and run [N-19]
    antenna_slope_db: float = 12.0  # -min(12 (phi/70)^2, 20) dB [N-19]
    antenna_beamwidth_deg: float = 70.0
    antenna_backoff_db: float = 20.0
    noise_figure_db: float = 9.0  # [N-19]
    bandwidth_hz: float = 180e3
    vshift_reuse: int = 6  # NPRS collide only within the same v-shift (PCI mod 6) [N-19]
    detect_sinr_db: float = -13.0  # hearability of the occasion's SINR (3GPP RSTD floor) [N-19]
    num_nprs: int = 40
    nprs_period_ms: float = 160.0
    zeta: float = 0.5
    averaging: str = "coherent"  # the subframes' correlations: "coherent" or "magnitude" [A-6]
    band_edge_hz: float = nprs.BAND_EDGE_HZ  # receiver channel filter [S-5]
    detect_sigmas: float = 4.5  # detection test margin [S-7]
    carrier_hz: float = chan.CARRIER_HZ  # Doppler f_D = v f_c / c [S-8]
    snr_grid_db: tuple[float, ...] = tuple(float(x) for x in np.arange(-22.0, 32.0, 3.0))
    link_occasions: int = 150  # occasions per (channel, speed, SINR) of the link table [N-20]
    sigma_neighbours: int = 60  # detected occasions nearest in SINR behind each s [S-9]
    channels: tuple[str, ...] = ("EPA", "ETU")
    static_cells: tuple[int, ...] = (3, 4, 5, 6)
    runs: int = 50
    static_positions_per_run: int = 20  # a run = one shadowing draw with these positions [N-21]
    speeds_kmh: tuple[float, ...] = (3.0, 10.0, 30.0)
    duration_s: float = 600.0  # [N-22]
    turn_every_m: float = 200.0  # trajectory: random heading change every 200 m [N-22]
    max_turn_deg: float = 90.0
    ekf_sigma_w: float | None = None  # m/s^2; None: matched to the trajectory's turns [S-12]
    # position [m], velocity [m/s] (None: v / sqrt(2) of the speed class [N-46]) [N-23]
    ekf_p0_std: tuple[float, float | None] = (500.0, None)
    gate_probability: float = 0.99  # chi2_{m, p} on the whole innovation [N-5, S-10]
    restart_after: int = 3  # consecutive rejected reports before a re-start [S-10]
    start_at_fix: bool = True  # the EKF starts at the first report's snapshot fix [N-49]
    crossing_fixes: bool = True  # two-RSTD fixes: the crossing the reference cell favours [N-47]
    crossing_witness: bool = True  # re-start when those fixes keep disagreeing [N-48]
    # the witnesses' pooled offset from the track over this memory [s] (0: off) [N-63]
    witness_memory_s: float = 60.0
    restart_std: tuple[float, float | None] = (100.0, None)  # P at a re-start [S-10, N-46]
    restart_range_isd: float = 2.0  # re-start when farther than this x ISD from the ref site [S-10]
    coverage_constraint: bool = True  # the serving cell's coverage as a constraint [N-54]
    coverage_probability: float = 0.95  # left alone inside this region (0: every report) [N-54]
    # the pseudo-measurement's covariance x this (None: max(1, coverage_metres / (v T_rep))) [N-54]
    coverage_inflation: float | None = None
    coverage_metres: float = 50.0 / 3.0  # one full-weight coverage update per this path [N-54]
    coverage_bins: int = 8  # serving-power classes of the coverage model [N-54]
    coverage_max_rstd: int = 3  # only reports with at most this many RSTDs [N-54]
    # coverage per (power class, second-strongest cell's place) with >= this many of the
    # model's positions (0: the serving cell's power class only) [N-69]
    coverage_neighbour_min: int = 30
    avoid_collinear: bool = True  # three-cell reports: no third site on the first two's line [N-55]
    extra_sinr_db: float = -3.0  # case 4: extra RSTDs from cells above this SINR [A-9]
    strong_sinr_db: float = 0.0  # case 5: a third RSTD only if its cell is above this [A-9]
    max_rstd: int = 8
    lost_after_m: float = 200.0  # lost: median error of the final minute above this [N-23]
    sigma_floor_m: float = 5.0  # floor of the per-link sigma used in R [N-20]
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        """Raise ValueError naming the first bad setting."""
        if self.runs < 1 or self.link_occasions < 2 or self.num_nprs < 1:
            raise ValueError(f"runs, link_occasions and num_nprs must be positive, got "
                             f"{self.runs}, {self.link_occasions}, {self.num_nprs}")
        bad = set(self.channels) - set(chan.PROFILES)
        if bad or not self.channels:
            raise ValueError(f"channels must be a non-empty subset of {sorted(chan.PROFILES)}, "
                             f"got {list(self.channels)}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must be in (0, 1), got {self.gate_probability}")
        if self.restart_after < 1:
            raise ValueError(f"restart_after must be >= 1, got {self.restart_after}")
        if min(self.static_cells) < 3 or max(self.static_cells) > self.max_rstd + 1:
            raise ValueError(f"static_cells must lie in 3..{self.max_rstd + 1}, got "
                             f"{list(self.static_cells)}")
        nprs._check_averaging(self.averaging)
        for name in ("ekf_p0_std", "restart_std"):
            pos, vel = getattr(self, name)
            if not pos > 0 or (vel is not None and not vel > 0):
                raise ValueError(f"{name} must be (position > 0, velocity > 0 or None), got "
                                 f"{getattr(self, name)}")
        if self.ekf_sigma_w is not None and not self.ekf_sigma_w > 0:
            raise ValueError(f"ekf_sigma_w must be positive or None, got {self.ekf_sigma_w}")
        if not 0.0 <= self.coverage_probability < 1.0:
            raise ValueError(f"coverage_probability must be in [0, 1), got "
                             f"{self.coverage_probability}")
        if (self.coverage_inflation is not None and not self.coverage_inflation > 0) or (
                self.coverage_bins < 1 or not self.coverage_metres > 0):
            raise ValueError(f"coverage_inflation (or None), coverage_metres must be positive "
                             f"and coverage_bins >= 1, got {self.coverage_inflation}, "
                             f"{self.coverage_metres}, {self.coverage_bins}")
        if self.coverage_neighbour_min < 0:
            raise ValueError(f"coverage_neighbour_min must be >= 0 (0: off), got "
                             f"{self.coverage_neighbour_min}")
        if not self.witness_memory_s >= 0:
            raise ValueError(f"witness_memory_s must be >= 0 (0: off), got "
                             f"{self.witness_memory_s}")
        if any(v <= 0 for v in self.speeds_kmh):
            raise ValueError(f"speeds_kmh must be positive, got {list(self.speeds_kmh)}")


# ---------------------------------------------------------------------------------------------
# Link level
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkTable:
    """Empirical occasions of the NPRS receiver per (channel, speed) and per-sample SINR.

    Attributes:
        snr_db: ``(G,)`` the SINR grid [dB] (mean SINR of the link).
        errors_m: ``(G, O)`` TOA errors [m] (tau_hat - tau) c.
        detected: ``(G, O)`` the detection test passed [S-7].
        gain_db: ``(G, O)`` channel power gain of the occasion [dB] (mean 0 dB in linear terms).
        sigma_m: ``(G,)`` spread of the detected errors at occasion SINR = the grid point [S-9].
    """

    snr_db: np.ndarray
    errors_m: np.ndarray
    detected: np.ndarray
    gain_db: np.ndarray
    sigma_m: np.ndarray


def link_sigma(snr_db: np.ndarray, occasion_snr_db: np.ndarray, errors_m: np.ndarray,
               detected: np.ndarray, neighbours: int) -> np.ndarray:
    """Spread of the link errors per occasion SINR [S-9]: for each grid point, the standard
    deviation of the ``neighbours`` detected errors whose occasion SINR (mean SINR + gain) is
    nearest to it -- the whole spread, tails included, not a robust core.

    Args:
        snr_db: ``(G,)`` grid; occasion_snr_db, errors_m, detected: ``(G, O)``.

    Returns:
        ``(G,)`` [m] (NaN when fewer than two occasions were detected).
    """
    s = occasion_snr_db[detected]
    e = errors_m[detected]
    out = np.full(len(snr_db), np.nan)
    if e.size < 2:
        return out
    k = int(min(max(neighbours, 2), e.size))
    for i, g in enumerate(snr_db):
        near = np.argpartition(np.abs(s - g), k - 1)[:k]
        out[i] = np.std(e[near], ddof=1)
    return out


def link_table(key, config: NbiotConfig, *, quiet: bool = True) -> dict:
    """Simulate the link tables of every channel at speed 0 (static) and every UE speed.

    Each occasion draws a true delay uniform in [0.5, 12] us, Rayleigh taps of the profile (block
    fading at speed 0, Clarke/Jakes over the N_NPRS subframes otherwise [S-8]), noise at the
    SINR, and runs the fast receiver (:func:`toapos.models.nprs.receive_occasion`).

    Returns:
        ``{(channel, speed_kmh): LinkTable}``.
    """
    ref = jnp.asarray(nprs.nprs_occasion(1, config.num_nprs))
    rx = nprs.make_receiver(ref, zeta=config.zeta, band_edge_hz=config.band_edge_hz,
                            detect_sigmas=config.detect_sigmas, averaging=config.averaging)
    grid = np.asarray(config.snr_grid_db)
    out = {}
    speeds = (0.0, *config.speeds_kmh)
    jobs = [(c, v) for c in config.channels for v in speeds]
    for ci, (name, speed) in enumerate(progress(jobs, desc="link level", quiet=quiet)):
        profile = chan.PROFILES[name]
        factor = jnp.asarray(chan.jakes_factor(config.num_nprs,
                                               chan.doppler_hz(speed, config.carrier_hz)))
        out[(name, speed)] = _link_rows(jax.random.fold_in(key, ci), rx, profile, factor,
                                        grid, config)
    return out


def _link_rows(key, rx, profile, factor, grid, config) -> LinkTable:
    delays = jnp.asarray(profile.delays_s)

    @jax.jit
    def rows(keys, snr):
        def one(k):
            kd, kt, kn = jax.random.split(k, 3)
            delay = jax.random.uniform(kd, minval=0.5e-6, maxval=12e-6)
            taps = chan.draw_taps_doppler(kt, profile, factor)
            occ = nprs.receive_occasion(kn, rx, delay, taps, delays, snr)
            return (occ.toa_s - delay) * SPEED_OF_LIGHT, occ.detected, occ.gain

        return jax.vmap(one)(keys)

    errs, dets, gains = [], [], []
    for i, snr in enumerate(grid):
        keys = jax.random.split(jax.random.fold_in(key, i), config.link_occasions)
        e, d, g = rows(keys, snr)
        errs.append(np.asarray(e))
        dets.append(np.asarray(d))
        gains.append(np.asarray(g))
    errors, detected = np.stack(errs), np.stack(dets)
    gain_db = 10.0 * np.log10(np.maximum(np.stack(gains), 1e-30))
    sigma = link_sigma(grid, grid[:, None] + gain_db, errors, detected, config.sigma_neighbours)
    return LinkTable(grid, errors, detected, gain_db, sigma)


def _grid_index(grid: np.ndarray, sinr_db: np.ndarray) -> np.ndarray:
    """Nearest grid point of each SINR (clamped to the grid)."""
    return np.abs(np.asarray(sinr_db)[..., None] - np.asarray(grid)).argmin(axis=-1)


def draw_links(rng: np.random.Generator, table: LinkTable, sinr_db: np.ndarray):
    """One occasion per link: the link-table row at the link's mean SINR, a random occasion.

    Args:
        sinr_db: ``(..., num_cells)`` mean SINR of every cell [dB].

    Returns:
        ``(errors_m, occasion_sinr_db, detected)``, each shaped like ``sinr_db``: the occasion's
        TOA error [m], its SINR = mean SINR + the occasion's gain [dB] [S-6], its detection flag.
    """
    row = _grid_index(table.snr_db, sinr_db)
    col = rng.integers(0, table.errors_m.shape[1], size=row.shape)
    return (table.errors_m[row, col], np.asarray(sinr_db) + table.gain_db[row, col],
            table.detected[row, col])


def link_sigma_at(table: LinkTable, occasion_sinr_db: np.ndarray, floor_m: float) -> np.ndarray:
    """R's per-link sigma [m] at the occasion SINR (nearest grid point, floored) [S-9]."""
    return np.maximum(table.sigma_m[_grid_index(table.snr_db, occasion_sinr_db)], floor_m)


def toa_crlb_m(rx: nprs.Receiver, snr_db) -> np.ndarray:
    """CRLB of the TOA [m] of one path through the NPRS occasion at per-sample SNR ``snr_db``
    [S-11]: ``J = 2 SNR sum_s sum_f (2 pi f)^2 |U_s(f)|^2 / n`` (the Fisher information of a
    delay in white noise with an unknown phase per subframe, whose centroid term vanishes for the
    symmetric NPRS spectrum; Parseval on the zero-padded subframe), ``sigma = c / sqrt(J)``."""
    f = np.asarray(rx.freqs)
    u2 = np.abs(np.asarray(rx.spectra)) ** 2
    beta = float(np.sum((2.0 * np.pi * f[None, :]) ** 2 * u2) / float(rx.n))
    snr = 10.0 ** (np.asarray(snr_db, dtype=float) / 10.0)
    return SPEED_OF_LIGHT / np.sqrt(2.0 * snr * beta)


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
    """16 macro sites with 3 cells each on a rhombic torus (thesis Sec. 4.3.1) [N-18]."""
    sites, wrap = rhombic_sites(config.lattice, config.isd_m)
    nsec = len(config.sector_azimuths_deg)
    cell_site = np.repeat(np.arange(len(sites)), nsec)
    cell_az = np.tile(np.asarray(config.sector_azimuths_deg), len(sites))
    cell_id = np.arange(len(cell_site))
    return Network(sites, wrap, cell_site, cell_az, cell_id % config.vshift_reuse)


def cell_power_dbm(config: NbiotConfig, net: Network, positions: np.ndarray,
                   shadowing_db: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean received power of every cell and the site images heard, at each position [N-19].

    Received power = P_tx - PL(d) - shadowing(site) + antenna gain(angle off the sector
    azimuth) [dBm] (no fast fading: the long-term power a UE camps on, [N-54]).

    Args:
        positions: ``(..., 2)`` [m]; shadowing_db: ``(num_sites,)`` or ``(..., num_sites)``
            per-site shadowing [dB].

    Returns:
        ``(rx_dbm (..., num_cells), images (..., num_sites, 2))``.
    """
    images = wrapped_images(positions, net.sites, net.wrap)
    d = images[..., net.cell_site, :] - np.asarray(positions)[..., None, :]  # site -> UE is -d
    dist = np.maximum(np.linalg.norm(d, axis=-1), config.min_distance_m)
    pl = config.path_loss_a_db + config.path_loss_b_db * np.log10(dist / 1000.0)
    bearing = np.degrees(np.arctan2(-d[..., 1], -d[..., 0]))
    off = (bearing - net.cell_azimuth + 180.0) % 360.0 - 180.0
    gain = -np.minimum(config.antenna_slope_db * (off / config.antenna_beamwidth_deg) ** 2,
                       config.antenna_backoff_db)
    rx_dbm = config.tx_power_dbm - pl - np.asarray(shadowing_db)[..., net.cell_site] + gain
    return rx_dbm, images


def cell_sinr(config: NbiotConfig, net: Network, positions: np.ndarray,
              shadowing_db: np.ndarray, *, power: bool = False):
    """Per-sample mean SINR of every cell and the site images heard, at each position.

    Received power = P_tx - PL(d) - shadowing(site) + antenna gain(angle off the sector
    azimuth) (:func:`cell_power_dbm`); noise = -174 dBm/Hz + 10 log10(B) + NF; interference =
    the cells with the same v-shift (their NPRS collide) [N-19].

    Args:
        positions: ``(..., 2)`` [m]; shadowing_db: ``(num_sites,)`` or ``(..., num_sites)``
            per-site shadowing [dB].
        power: also return the received powers.

    Returns:
        ``(sinr_db (..., num_cells), images (..., num_sites, 2))``, and ``rx_dbm`` like
        ``sinr_db`` last when ``power``.
    """
    rx_dbm, images = cell_power_dbm(config, net, positions, shadowing_db)
    noise_mw = 10.0 ** ((-174.0 + 10 * np.log10(config.bandwidth_hz) + config.noise_figure_db)
                        / 10.0)
    rx_mw = 10.0 ** (rx_dbm / 10.0)
    same = net.cell_vshift[:, None] == net.cell_vshift[None, :]
    interf = rx_mw @ same.astype(float).T - rx_mw  # sum over same-v-shift cells, minus self
    sinr = 10.0 * np.log10(rx_mw / (noise_mw + interf))
    return (sinr, images, rx_dbm) if power else (sinr, images)


def select_cells(net: Network, sinr_db: np.ndarray, num_cells: int,
                 detect_db: float, heard: np.ndarray | None = None) -> np.ndarray:
    """The ``num_cells`` strongest heard cells, unique sites first (Sec. 4.3.2) [N-19].

    The reference is the strongest cell.  Cells of a site already chosen carry no extra
    geometry, so they are taken only when too few unique sites are heard.  (One position; the
    study uses :func:`select_cells_batch`, which this function checks.)

    Args:
        sinr_db: ``(num_cells_total,)`` SINR of every cell at one position (the occasion's).
        heard: ``(num_cells_total,)`` bool, cells whose occasion passed detection (default all).

    Returns:
        ``(n,)`` cell indices, strongest first, ``n <= num_cells`` (fewer when fewer are heard).
    """
    order = np.argsort(-sinr_db, kind="stable")
    ok = sinr_db[order] >= detect_db
    if heard is not None:
        ok &= heard[order]
    heard_order = order[ok]
    chosen, sites = [], set()
    for c in heard_order:
        if net.cell_site[c] not in sites:
            chosen.append(c)
            sites.add(net.cell_site[c])
        if len(chosen) == num_cells:
            return np.asarray(chosen)
    for c in heard_order:  # fill with same-site cells ("not always achievable", Sec. 4.3.1)
        if c not in chosen:
            chosen.append(c)
        if len(chosen) == num_cells:
            break
    return np.asarray(chosen, dtype=int)


def select_cells_batch(net: Network, sinr_db: np.ndarray, heard: np.ndarray,
                       num_cells: np.ndarray, k_max: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`select_cells` for a batch of positions at once.

    Args:
        sinr_db: ``(N, C)`` SINR of every cell [dB]; heard: ``(N, C)`` bool (hearable cells).
        num_cells: ``(N,)`` or scalar, cells wanted per position; k_max: static width.

    Returns:
        ``(cells (N, k_max) int, valid (N, k_max) bool)``; the valid ones are what
        :func:`select_cells` returns, in the same order.
    """
    n, c = sinr_db.shape
    order = np.argsort(-np.where(heard, sinr_db, -np.inf), axis=1, kind="stable")
    s_heard = np.take_along_axis(heard, order, axis=1)
    s_site = net.cell_site[order]
    onehot = (s_site[..., None] == np.arange(len(net.sites))) & s_heard[..., None]
    first = np.any(onehot & (np.cumsum(onehot, axis=1) == 1), axis=-1)
    pos = np.arange(c)[None, :]
    rank = np.where(s_heard, np.where(first, pos, c + pos), 3 * c + pos)
    pick = np.argsort(rank, axis=1, kind="stable")[:, :k_max]
    cells = np.take_along_axis(order, pick, axis=1)
    want = np.minimum(np.broadcast_to(np.asarray(num_cells), (n,)), s_heard.sum(axis=1))
    valid = np.arange(k_max)[None, :] < want[:, None]
    return cells, valid


@dataclass(frozen=True)
class CoverageModel:
    """Where a UE is, given its serving cell and that cell's received power [N-54].

    The positioning server's coverage model of a cell (as cell-ID and E-CID positioning use
    it), learned once from the link budget [N-19] over uniform positions and shadowing draws,
    never from a run's own shadowing.  By the symmetry of the wrapped lattice every cell has the
    same model in its sector frame.

    Attributes:
        edges_dbm: ``(B - 1,)`` inner edges of the serving-power bins [dBm] (quantiles).
        mean_m: ``(B, 2)`` mean offset of the UE from the serving site in the sector frame
            (along the sector azimuth, across it to the left) [m].
        cov_m2: ``(B, 2, 2)`` covariance of that offset [m^2].
        neighbour: ``{(bin, along, across, azimuth): (mean (2,), cov (2, 2))}`` the same per
            power class and :func:`neighbour_class` of the second-strongest cell, for the
            classes with enough positions, or None [N-69].
    """

    edges_dbm: np.ndarray
    mean_m: np.ndarray
    cov_m2: np.ndarray
    neighbour: dict | None = None


def neighbour_class(net: Network, images: np.ndarray, cell: np.ndarray,
                    neighbour: np.ndarray) -> np.ndarray:
    """Where the second-strongest cell is, seen from the serving cell [N-69]: its site's offset
    in the serving cell's sector frame (rounded to 10 m) and its azimuth relative to the serving
    cell's, as an ``(..., 3)`` int array (the same for every cell by the lattice's symmetry)."""
    site = np.take_along_axis(images, net.cell_site[neighbour][..., None, None], axis=-2)[..., 0, :]
    off = np.round(sector_offsets(net, images, cell, site) / 10.0).astype(int)
    az = np.round((net.cell_azimuth[neighbour] - net.cell_azimuth[cell]) % 360.0).astype(int)
    return np.concatenate([off, az[..., None]], axis=-1)


def sector_offsets(net: Network, images: np.ndarray, cell: np.ndarray,
                   positions: np.ndarray) -> np.ndarray:
    """Offsets of positions from their cell's site image in the cell's sector frame [N-54].

    Args:
        images: ``(..., num_sites, 2)`` [m]; cell: ``(...)`` int; positions: ``(..., 2)`` [m].

    Returns:
        ``(..., 2)`` (along the azimuth, across it to the left) [m].
    """
    site = np.take_along_axis(images, net.cell_site[cell][..., None, None], axis=-2)[..., 0, :]
    v = np.asarray(positions) - site
    az = np.radians(net.cell_azimuth[cell])
    c, s = np.cos(az), np.sin(az)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)


def coverage_model(config: NbiotConfig, *, bins: int | None = None,
                   draws: int = 200, positions_per_draw: int = 200,
                   neighbour_min: int = 0) -> CoverageModel:
    """The serving-cell coverage model [N-54] by Monte Carlo over the link budget [N-19].

    ``draws`` shadowing draws (per site, as in a run) times ``positions_per_draw`` positions
    uniform on the torus; the serving cell is the one received strongest on average
    (:func:`cell_power_dbm`, no fast fading); its power is binned at its quantiles into
    ``bins`` classes (``config.coverage_bins`` by default), and per class the mean and
    covariance of the UE's offset in the sector frame (:func:`sector_offsets`) are kept.  With
    ``neighbour_min > 0`` also per (power class, :func:`neighbour_class` of the second-strongest
    cell) with at least that many positions [N-69].
    """
    bins = int(config.coverage_bins if bins is None else bins)
    net = make_network(config)
    rng = np.random.default_rng([config.seed, 54])
    pos = rng.uniform(size=(draws, positions_per_draw, 2)) @ net.wrap
    shadow = rng.normal(0.0, config.shadowing_db, size=(draws, 1, len(net.sites)))
    rx, images = cell_power_dbm(config, net, pos, shadow)
    cell = rx.argmax(axis=-1)
    power = rx.max(axis=-1).ravel()
    off = sector_offsets(net, images, cell, pos).reshape(-1, 2)
    edges = np.quantile(power, np.arange(1, bins) / bins)
    which = np.searchsorted(edges, power)
    mean = np.stack([off[which == b].mean(axis=0) for b in range(bins)])
    cov = np.stack([np.cov(off[which == b].T) for b in range(bins)])
    classes = None
    if neighbour_min > 0:  # [N-69]
        nb = np.argsort(-rx, axis=-1)[..., 1]
        key = np.concatenate([which.reshape(-1, 1),
                              neighbour_class(net, images, cell, nb).reshape(-1, 3)], axis=1)
        uniq, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        classes = {}
        for j in np.flatnonzero(count >= neighbour_min):
            o = off[inv.ravel() == j]
            classes[tuple(int(v) for v in uniq[j])] = (o.mean(axis=0), np.cov(o.T))
    return CoverageModel(edges, mean, cov, classes)


def coverage_prior(model: CoverageModel, net: Network, images: np.ndarray, cell: np.ndarray,
                   power_dbm: np.ndarray, neighbour: np.ndarray | None = None,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The coverage model of each report's serving cell in the network's frame [N-54].

    Args:
        images: ``(..., num_sites, 2)`` [m]; cell: ``(...)`` serving cell; power_dbm: ``(...)``
            its mean received power [dBm]; neighbour: ``(...)`` the second-strongest cell
            (by mean power), or None [N-69].

    Returns:
        ``(mean (..., 2) [m], cov (..., 2, 2) [m^2])``: site + rot(az) mean_b and
        rot(az) cov_b rot(az)^T of the power bin b -- of the (bin, neighbour class) when the
        model has that class and ``neighbour`` is given.
    """
    b = np.searchsorted(model.edges_dbm, power_dbm)
    m_b, c_b = model.mean_m[b], model.cov_m2[b]
    if neighbour is not None and model.neighbour:
        key = np.concatenate([np.asarray(b)[..., None],
                              neighbour_class(net, images, cell, neighbour)], axis=-1)
        flat = key.reshape(-1, 4)
        m_b, c_b = m_b.reshape(-1, 2).copy(), c_b.reshape(-1, 2, 2).copy()
        known = np.asarray(list(model.neighbour), dtype=flat.dtype).reshape(-1, 4)
        # one row-unique over the model's classes and the reports: the class of each report
        _, inv = np.unique(np.concatenate([known, flat]), axis=0, return_inverse=True)
        inv = inv.ravel()
        slot = np.full(inv.max() + 1, -1)
        slot[inv[:len(known)]] = np.arange(len(known))
        idx = slot[inv[len(known):]]
        hit = idx >= 0
        stats = list(model.neighbour.values())
        m_b[hit] = np.stack([m for m, _ in stats])[idx[hit]]
        c_b[hit] = np.stack([c for _, c in stats])[idx[hit]]
        m_b, c_b = m_b.reshape(*key.shape[:-1], 2), c_b.reshape(*key.shape[:-1], 2, 2)
    site = np.take_along_axis(images, net.cell_site[cell][..., None, None], axis=-2)[..., 0, :]
    az = np.radians(net.cell_azimuth[cell])
    c, s = np.cos(az), np.sin(az)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # sector -> network
    mean = site + np.einsum("...ij,...j->...i", rot, m_b)
    cov = rot @ c_b @ np.swapaxes(rot, -1, -2)
    return mean, cov


def _collinear(a: np.ndarray, b: np.ndarray, c: np.ndarray, tol_deg: float) -> np.ndarray:
    """Whether the points a, b, c (``(..., 2)``) lie within ``tol_deg`` of one line: the sine
    of the angle at a between b and c is at most sin(tol_deg) in magnitude."""
    u, w = b - a, c - a
    cross = u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]
    scale = np.linalg.norm(u, axis=-1) * np.linalg.norm(w, axis=-1)
    return np.abs(cross) <= np.sin(np.radians(tol_deg)) * np.maximum(scale, 1e-12)


def prefer_non_collinear(net: Network, images: np.ndarray, cells: np.ndarray,
                         valid: np.ndarray, heard: np.ndarray,
                         tol_deg: float = 5.0) -> np.ndarray:
    """Three-cell reports: swap a third site collinear with the first two for the strongest
    heard one that is not [N-55].

    Three sites on one line (a row or diagonal of the lattice) give two RSTD hyperbolas that
    are symmetric about that line: the position is determined only up to its mirror image.
    For every report with exactly three valid cells whose sites lie within ``tol_deg`` of a
    line, the third cell becomes the first heard cell of a further site, in the ranked order of
    :func:`select_cells_batch`, that is not collinear with the first two; the report keeps its
    sites when there is none.  Reports with more or fewer cells are unchanged.

    Args:
        images: ``(N, num_sites, 2)`` site images heard [m]; cells, valid: ``(N, K)`` from
            :func:`select_cells_batch` (its ranked order, K > 3 to leave a choice);
            heard: ``(N, num_cells)`` bool.

    Returns:
        ``(N, K)`` cells, the same as ``cells`` except for the swapped third cells.
    """
    cells = np.array(cells)
    n, k = cells.shape
    rows = np.nonzero(valid.sum(axis=1) == 3)[0]
    if k <= 3 or rows.size == 0:
        return cells
    site = net.cell_site[cells[rows]]  # (r, K)
    pts = images[rows[:, None], site]  # (r, K, 2)
    line = _collinear(pts[:, :1], pts[:, 1:2], pts, tol_deg)  # (r, K)
    bad = line[:, 2]
    new_site = (site != site[:, :1]) & (site != site[:, 1:2])
    first = np.ones_like(new_site)  # the first cell of its site in the ranked order
    for j in range(1, k):
        first[:, j] = ~np.any(site[:, :j] == site[:, j:j + 1], axis=1)
    ok = heard[rows[:, None], cells[rows]] & new_site & first & ~line
    ok[:, :3] = False
    has = ok.any(axis=1) & bad
    j = ok.argmax(axis=1)
    r, jj = rows[has], j[has]
    cells[r, 2], cells[r, jj] = cells[r, jj], cells[r, 2]
    return cells


def _tdoa_spec(m_max: int):
    """A function (station, ref, mask) -> MeasurementSpec of ``m_max`` TDOA rows (traceable)."""
    kind = jnp.full(m_max, mm.TDOA, dtype=jnp.int32)
    none = -jnp.ones(m_max, jnp.int32)

    def spec_of(st, rf, mk):
        return mm.MeasurementSpec(kind, st, rf, mk, none, none, jnp.zeros(m_max),
                                  jnp.full(m_max, 3.5), jnp.ones(m_max))

    return spec_of


def build_reports(net: Network, positions: np.ndarray, images: np.ndarray, cells: np.ndarray,
                  valid: np.ndarray, errors_m: np.ndarray, sigma_m: np.ndarray, m_max: int):
    """RSTD reports (4.4)-(4.5) of a batch of positions; the reference is ``cells[:, 0]``.

    Args:
        positions: ``(N, 2)`` [m]; images: ``(N, num_sites, 2)`` site images heard [m].
        cells, valid: ``(N, K)`` from :func:`select_cells_batch`.
        errors_m: ``(N, num_cells)`` TOA error of every cell's occasion [m].
        sigma_m: ``(N, num_cells)`` per-link sigma of R [m] [S-9].
        m_max: padded number of RSTD rows.

    Returns:
        ``(y (N, m), station (N, m, 2), ref (N, m, 2), mask (N, m), R (N, m, m))`` with
        ``y_j = (r_j + e_j) - (r_ref + e_ref)`` and ``R = diag(s_j^2) + s_ref^2 11^T`` on the
        valid rows [A-8] (identity on padding); fewer than two valid cells give no rows.
    """
    n, k = cells.shape
    idx = np.arange(n)[:, None]
    site_pos = images[idx, net.cell_site[cells]]  # (N, K, 2)
    r = np.linalg.norm(site_pos - positions[:, None, :], axis=-1)
    toa = r + errors_m[idx, cells]
    sig = sigma_m[idx, cells]
    num = np.maximum(valid.sum(axis=1) - 1, 0)
    mask = np.arange(m_max)[None, :] < num[:, None]
    take = np.minimum(np.arange(1, m_max + 1), k - 1)
    y = np.where(mask, toa[:, take] - toa[:, :1], 0.0)
    st = np.where(mask[..., None], site_pos[:, take], 0.0)
    ref = np.where(mask[..., None], site_pos[:, :1], 0.0)
    s = np.where(mask, sig[:, take], 0.0)
    both = mask[:, :, None] & mask[:, None, :]
    cov = np.where(both, s[:, :, None] ** 2 * np.eye(m_max) + sig[:, :1, None] ** 2, 0.0)
    cov = np.where(both, cov, np.eye(m_max))
    return y, st, ref, mask, cov


def static_errors(config: NbiotConfig, tables: dict, *, quiet: bool = True) -> dict:
    """Static snapshots: damped GN (3.7) on WNLS (3.2c), init at the serving site [N-21],
    and the OTDOA CRLB of every snapshot [S-11].

    A snapshot the estimator reports as failed (not converged: too few rows, collinear sites,
    the iteration limit, a runaway estimate) falls back to the serving (reference) cell's site,
    the cell-ID fix a positioning server reports when OTDOA fails [N-21].

    Returns:
        ``{(channel, num_cells): dict(errors, heard, converged, crlb, serving_m)}``, each
        ``(n,)``: horizontal errors [m] of the reported fix (GN, or the fallback when not
        converged), the number of cells used, the estimator's convergence flag, sqrt(tr CRLB)
        [m] of the cells used at their occasion SINRs, and the distance of the UE from its
        serving cell's site [m] (the fallback's error).
    """
    net = make_network(config)
    rng = np.random.default_rng([config.seed, 41])
    m_max = max(config.static_cells) - 1
    n_pos = config.runs * config.static_positions_per_run
    # positions uniform over the torus (its rhombus), shadowing per run
    positions = rng.uniform(size=(n_pos, 2)) @ net.wrap
    shadow = rng.normal(0.0, config.shadowing_db, size=(config.runs, len(net.sites)))
    run_of = np.repeat(np.arange(config.runs), config.static_positions_per_run)
    bound = _crlb_batch(m_max)
    sinr, images = cell_sinr(config, net, positions, shadow[run_of])
    rx = _static_receiver(config)
    out = {}
    for ch in progress(config.channels, desc="static", quiet=quiet):
        table = tables[(ch, 0.0)]
        err, occ_sinr, det = draw_links(rng, table, sinr)
        heard = det & (occ_sinr >= config.detect_sinr_db)
        sig = link_sigma_at(table, occ_sinr, config.sigma_floor_m)
        bound_sig = toa_crlb_m(rx, occ_sinr)
        for k in config.static_cells:
            cells, valid = select_cells_batch(net, occ_sinr, heard, k, k)
            y, st, rf, mk, cov = build_reports(net, positions, images, cells, valid, err, sig,
                                               m_max)
            t0 = images[np.arange(n_pos), net.cell_site[cells[:, 0]]]
            theta, ok = _gauss_newton_batch(y, st, rf, mk, cov, t0, m_max)
            _, _, _, _, cov_b = build_reports(net, positions, images, cells, valid,
                                              np.zeros_like(err), bound_sig, m_max)
            crlb = np.asarray(bound(*(jnp.asarray(a) for a in (positions, st, rf, mk, cov_b))))
            fix = np.where(ok[:, None], theta, t0)  # cell-ID fallback [N-21]
            e = np.linalg.norm(fix - positions, axis=-1)
            out[(ch, k)] = {"errors": e, "heard": mk.sum(axis=1) + 1, "converged": ok,
                            "crlb": crlb, "serving_m": np.linalg.norm(t0 - positions, axis=-1)}
    return out


def _static_receiver(config: NbiotConfig) -> nprs.Receiver:
    ref = jnp.asarray(nprs.nprs_occasion(1, config.num_nprs))
    return nprs.make_receiver(ref, zeta=config.zeta, band_edge_hz=config.band_edge_hz,
                              detect_sigmas=config.detect_sigmas, averaging=config.averaging)


def crlb_static(static: dict) -> list[dict]:
    """Per (channel, cells): percentiles of the static errors beside those of the CRLB [S-11]."""
    rows = []
    for (ch, k), d in static.items():
        ok = d["converged"]
        e = d["errors"]
        b = d["crlb"]
        q = lambda v, p: float(np.quantile(v, p / 100.0, method="inverted_cdf"))  # noqa: E731
        rows.append({"channel": ch, "cells": k, "crlb_p50_m": q(b, 50), "crlb_p90_m": q(b, 90),
                     "error_p50_m": q(e, 50), "error_p90_m": q(e, 90),
                     "median_error_over_crlb": float(np.median(d["errors"][ok] / b[ok]))
                     if ok.any() else float("nan")})
    return rows


# ---------------------------------------------------------------------------------------------
# Tracking
# ---------------------------------------------------------------------------------------------


def trajectory(rng, config: NbiotConfig, speed_kmh: float, period_s: float,
               net: Network) -> np.ndarray:
    """Asset-tracking path [N-22]: random start on the torus, constant speed, a random heading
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


def process_noise_sigma(config: NbiotConfig, speed_kmh: float) -> float:
    """sigma_w [m/s^2] of the EKF's CV model (3.22) at ``speed_kmh`` [S-12].

    ``config.ekf_sigma_w`` when set; otherwise matched to the trajectory [N-22]: a turn by
    phi ~ U(-a, a) every L metres at speed v changes the velocity by |dv|^2 = 2 v^2 (1 - cos phi),
    at v / L turns per second, so the velocity diffuses with, per axis,
    ``q = E|dv|^2 / 2 * v / L = v^3 (1 - sin(a) / a) / L`` [m^2/s^3] -- the white-acceleration
    density of the CV model, ``sigma_w = sqrt(q)`` (1.03 m/s^2 at 30 km/h, 0.032 at 3 km/h).
    """
    if config.ekf_sigma_w is not None:
        return float(config.ekf_sigma_w)
    v = speed_kmh / 3.6
    a = np.radians(config.max_turn_deg)
    mean_cos = np.sin(a) / a if a > 0 else 1.0
    return float(np.sqrt(v**3 * (1.0 - mean_cos) / config.turn_every_m))


def velocity_std(config: NbiotConfig, speed_kmh: float, configured: float | None) -> float:
    """Per-axis sd [m/s] of the velocity in the EKF's start and re-start covariances [N-46].

    ``configured`` (``ekf_p0_std[1]`` / ``restart_std[1]``) when set; otherwise that of the
    path's velocity [N-22]: speed v in a uniform heading, so E[v v^T] = v^2 / 2 I and the sd
    per axis is v / sqrt(2) (the speed class the EKF is told, as for sigma_w [S-12]).
    """
    if configured is not None:
        return float(configured)
    return float(speed_kmh / 3.6 / np.sqrt(2.0))


def coverage_inflation(config: NbiotConfig, speed_kmh: float, period_s: float) -> float:
    """Factor on the coverage pseudo-measurement's covariance [N-54].

    ``config.coverage_inflation`` when set; otherwise ``max(1, coverage_metres / (v T_rep))``:
    the coverage model's error moves with the UE, so the reports of one stretch of path share
    it; a slow or often-reporting UE would count it many times over the same metres.  The
    inflation keeps the weight per metre travelled at most that of one full update per
    ``coverage_metres`` (1 at 30 km/h with a 2 s period: 16.7 m per report).
    """
    if config.coverage_inflation is not None:
        return float(config.coverage_inflation)
    return float(max(1.0, config.coverage_metres / (speed_kmh / 3.6 * period_s)))


def _num_rstd(case: ReportingCase, config: NbiotConfig, sinr_sorted: np.ndarray,
              used_last_minute) -> np.ndarray:
    """RSTDs in this report under ``case`` [A-9], for one or a batch of UEs.

    Args:
        sinr_sorted: ``(..., num_cells)`` heard cells' SINRs, strongest first (-inf = unheard).
        used_last_minute: ``(...)`` RSTDs already sent in the rolling minute.
    """
    ss = np.asarray(sinr_sorted, float)
    if case.on_demand is None:
        n = np.full(ss.shape[:-1], case.num_rstd)
    elif case.on_demand == "more":
        extra = np.sum(ss[..., case.num_rstd + 1:] >= config.extra_sinr_db, axis=-1)
        n = case.num_rstd + extra
    else:  # "fewer": a third RSTD only when its cell is strong
        strong = (ss[..., 3] >= config.strong_sinr_db) if ss.shape[-1] > 3 else False
        n = np.where(strong, 3, 2)
    if case.budget_max is not None:
        n = np.minimum(n, case.budget_max - np.asarray(used_last_minute))
    out = np.maximum(np.minimum(n, config.max_rstd), 0).astype(int)
    return out if out.ndim else int(out)


def _restart_gate_table(m_max: int, probability: float) -> np.ndarray:
    return gate_thresholds(m_max, probability, "vector")


@partial(jax.jit, static_argnames=("h", "restart_after", "start_at_fix"))
def track_with_restarts(x0, P0, dynamics, R, emissions, specs, masks, fixes, fix_state,
                        thresholds, restart_cov, anchors=None, max_range=jnp.inf,
                        candidates=None, fix_cov=None, witness=None, coverage_mean=None,
                        coverage_cov=None, coverage_threshold=jnp.inf, coverage_max_rows=jnp.inf,
                        witness_decay=0.0, *, h,
                        restart_after: int, start_at_fix: bool = False):
    """EKF (Algorithm 2, eqs. 3.19-3.20) with chi-square gating of the whole innovation from the
    first step and re-starts from snapshot fixes [S-10].

    At each report: the innovation ``nu = y - h(x_{k|k-1})`` with ``S = H P H^T + R`` over the
    observed rows; the update is made when ``nu^T S^-1 nu <= chi2_{m, p}`` (``thresholds[m]``),
    else the report is rejected [N-5].  After ``restart_after`` consecutive rejected
    reports, the next rejected report whose snapshot fix is available (``fix_state == 1``)
    re-starts the filter there: position = the fix, velocity 0, covariance ``restart_cov`` (the
    fix carries that report's information, so it is not used again).  A report whose predicted
    position lies farther than ``max_range`` from its ``anchor`` (the reference cell's site: the
    strongest cell is near the UE) re-starts the filter the same way, accepted or not: a filter
    that has run away along a hyperbola's asymptote passes any gate.  A re-start at a report
    without a fix (``fix_state == 2``: fewer than two RSTDs, or the snapshot failed) keeps the
    position (the anchor's, when the position is implausible), sets the velocity to 0 and the
    covariance to ``P0``: a filter that only coasts would follow its last velocity
    indefinitely, and the wide covariance lets the next reports in.  A report
    past the limit whose fix has not been computed (``fix_state == 0``) is *requested*, so the
    caller can compute exactly the fixes needed and run again (the result does not depend on fixes
    never requested).

    Witness fixes [N-48]: a report flagged ``witness`` carries a fix computed for every such
    report (the two-RSTD intersection of :func:`two_rstd_fixes`, ``fix_state == 1``) with its
    covariance ``fix_cov``; the fix is tested against the predicted position,
    ``(z - x)^T (P_xx + C_fix)^-1 (z - x) <= chi2_{2, p}`` (``thresholds[2]``, the innovation
    gate's probability).  After ``restart_after`` consecutive witnesses that fail the test, the
    next failing one re-starts the filter at its fix, accepted or not: two RSTDs fit both
    intersections of their hyperbolas, so a filter on the wrong one passes the innovation gate
    indefinitely while the fixes, which pick the intersection by the reference cell, disagree.

    Pooled witnesses [N-63]: with ``witness_decay`` = lambda > 0, each witness with exactly one
    crossing adds its offset z - x with the information C_fix^-1 to a pool that decays by lambda
    per report, a = sum lambda^k C^-1 (z - x), B = sum lambda^k C^-1 (a witness with two
    crossings is not pooled: it cannot say which one the UE is on); once the decayed count of
    witnesses reaches ``restart_after``, a pooled witness whose pooled offset B^-1 a fails
    ``(B^-1 a)^T (B^-1 + P_xx)^-1 (B^-1 a) <= chi2_{2, p}`` re-starts the filter at its fix (a
    re-start empties the pool): single ETU fixes are too wide to contradict a track hundreds of
    metres off, a minute of them is not.

    With ``start_at_fix`` the filter starts as it re-starts [N-49]: at the first report's
    snapshot fix (requested like any other when not computed; ``x0`` / ``P0`` are kept when the
    first report has no fix), so the first EKF update is not linearised at a cell site hundreds
    of metres off.

    Serving-cell coverage [N-54]: with ``coverage_mean`` / ``coverage_cov`` (the coverage model
    of each report's serving cell, :func:`coverage_prior`), after the report's update the
    filtered position x is tested against it, ``(z - x)^T C^-1 (z - x) > coverage_threshold``;
    outside that region the position is conditioned on the pseudo-measurement
    ``z = [I 0] x + e``, ``e ~ N(0, C)`` (3.16, linear H), in reports with at most
    ``coverage_max_rows`` RSTDs and not at a re-start; inside it is left alone (an inequality
    constraint: the coverage model's error is the same for every report of a cell's dwell, so
    applying it everywhere would count it many times).

    Args:
        x0: ``(4,)``; P0: ``(4, 4)``; dynamics: CV model.
        R: ``(T, m, m)``; emissions: ``(T, m)``; specs: pytree with leading axis T; masks:
            ``(T, m)``; fixes: ``(T, 2)`` [m]; fix_state: ``(T,)`` int (0 unknown, 1 available,
            2 unavailable); thresholds: ``(m + 1,)`` chi-square table; restart_cov: ``(4, 4)``.
        anchors: ``(T, 2)`` [m] or None; max_range: ``()`` [m] plausibility radius.
        fix_cov: ``(T, 2, 2)`` [m^2] or None; witness: ``(T,)`` bool or None (no witnesses).
        coverage_mean: ``(T, 2)`` [m] or None (no coverage constraint); coverage_cov:
            ``(T, 2, 2)`` [m^2]; coverage_threshold: ``()`` squared Mahalanobis radius of the
            region left alone (0: condition on the coverage at every report);
            coverage_max_rows: ``()`` only reports with at most this many RSTDs.
        witness_decay: ``()`` lambda of the witness pool (0: no pooling) [N-63].
        h: ``h(state, spec) -> (m,)`` (static); restart_after, start_at_fix: static.

    Returns:
        ``(filtered_means (T, 4), accepted (T,), restarted (T,), requested (T,))``; accepted =
        the report updated the filter, restarted = the filter re-started there.
    """
    def step(carry, inputs):
        mean, cov, misses, fix_misses, w_info, w_sum, w_count = carry
        y, spec, mask, R_k, fix, state, anchor, cands, C_fix, wit, first, z_c, C_c = inputs
        ok = wit & ~jnp.any(jnp.isnan(cands), axis=-1)
        dz = jnp.where(ok[:, None], jnp.nan_to_num(cands) - mean[:2], 0.0)
        S_fix = jnp.where(ok[:, None, None], cov[:2, :2] + C_fix, jnp.eye(2, dtype=cov.dtype))
        d2_fix = jnp.einsum("ki,ki->k", dz, jnp.linalg.solve(S_fix, dz[..., None])[..., 0])
        disagree = jnp.any(ok) & jnp.all(~ok | (d2_fix > thresholds[2]))
        # the witnesses' evidence pooled over their recent past [N-63]: the crossing of each
        # witness whose hyperbolas cross once (two crossings cannot say which one the UE is
        # on), information-weighted, decaying by witness_decay per report; its mean offset
        # tested against the pooled covariance + P_xx
        one = jnp.argmax(ok)  # the only crossing, when there is one
        wit_ok = jnp.sum(ok) == 1
        C_one = jnp.where(wit_ok, C_fix[one], jnp.eye(2, dtype=cov.dtype))
        info = jnp.linalg.solve(C_one, jnp.eye(2, dtype=cov.dtype))
        w_info = witness_decay * w_info + jnp.where(wit_ok, info, 0.0)
        w_sum = witness_decay * w_sum + jnp.where(wit_ok, info @ dz[one], 0.0)
        w_count = witness_decay * w_count + wit_ok
        pooled = w_count >= restart_after
        B = jnp.where(pooled, w_info, jnp.eye(2, dtype=cov.dtype))
        offset = jnp.linalg.solve(B, w_sum)
        S_pool = jnp.linalg.solve(B, jnp.eye(2, dtype=cov.dtype)) + cov[:2, :2]
        d2_pool = offset @ jnp.linalg.solve(S_pool, offset)
        off_track = pooled & wit_ok & (d2_pool > thresholds[2])
        switch = (disagree & (fix_misses >= restart_after)) | off_track
        H = jax.jacfwd(h)(mean, spec)
        nu = jnp.where(mask, y - h(mean, spec), 0.0)
        H_m = jnp.where(mask[:, None], H, 0.0)
        both = mask[:, None] & mask[None, :]
        R_m = jnp.where(both, R_k, jnp.eye(R_k.shape[0], dtype=R_k.dtype))
        S = H_m @ cov @ H_m.T + R_m
        d2 = nu @ jnp.linalg.solve(S, nu)
        m = jnp.sum(mask)
        observed = m > 0
        accept = observed & (d2 <= thresholds[m])
        far = jnp.linalg.norm(mean[:2] - anchor) > max_range
        limit = observed & ((~accept & (misses >= restart_after)) | far)
        start = first & observed
        restart = ((limit | start) & (state == 1)) | switch
        fallback = limit & (state == 2) & ~switch  # no fix: the initial prior at the anchor
        requested = (limit | start) & (state == 0) & ~switch
        u_mean, u_cov, _, _ = condition_on(mean, cov, H, R_k, nu, mask & accept)
        zero_v = jnp.zeros(2, fix.dtype)
        # without a fix: from the anchor when the position is implausible, else from where it is
        fallback_pos = jnp.where(far, anchor, mean[:2])
        f_mean = jnp.where(restart, jnp.concatenate([fix, zero_v]),
                           jnp.where(fallback, jnp.concatenate([fallback_pos, zero_v]),
                                     jnp.where(accept, u_mean, mean)))
        f_cov = jnp.where(restart, restart_cov,
                          jnp.where(fallback, P0, jnp.where(accept, u_cov, cov)))
        if coverage_mean is not None:  # [N-54]
            dz_c = z_c - f_mean[:2]
            d2_c = dz_c @ jnp.linalg.solve(C_c, dz_c)
            out = jnp.broadcast_to((d2_c > coverage_threshold) & ~(restart | fallback)
                                   & (m <= coverage_max_rows), (2,))
            f_mean, f_cov, _, _ = condition_on(f_mean, f_cov, jnp.eye(2, 4, dtype=f_cov.dtype),
                                               C_c, dz_c, out)
        restart = restart | fallback
        misses = jnp.where(accept | restart, 0, jnp.where(observed, misses + 1, misses))
        fix_misses = jnp.where(restart | (wit & ~disagree), 0,
                               jnp.where(disagree, fix_misses + 1, fix_misses))
        accept = accept & ~restart
        p_mean, p_cov = predict(f_mean, f_cov, dynamics.F, dynamics.Q)
        keep = ~restart
        w_info, w_sum, w_count = (jnp.where(keep, w_info, 0.0), jnp.where(keep, w_sum, 0.0),
                                  jnp.where(keep, w_count, 0.0))
        return ((p_mean, p_cov, misses, fix_misses, w_info, w_sum, w_count),
                (f_mean, accept, restart, requested))

    zero = jnp.zeros((), jnp.int32)
    dt = jnp.asarray(P0).dtype
    init = (jnp.asarray(x0), jnp.asarray(P0), zero, zero, jnp.zeros((2, 2), dt), jnp.zeros(2, dt),
            jnp.zeros((), dt))
    T = fixes.shape[0]
    if anchors is None:
        anchors = jnp.zeros_like(fixes)
    if witness is None:
        candidates = jnp.full((T, 1, 2), jnp.nan, fixes.dtype)
        fix_cov = jnp.broadcast_to(jnp.eye(2, dtype=fixes.dtype), (T, 1, 2, 2))
        witness = jnp.zeros(T, bool)
    first = (jnp.arange(T) == 0) & start_at_fix
    if coverage_mean is None:
        z_c, C_c = jnp.zeros_like(fixes), jnp.broadcast_to(jnp.eye(2, dtype=fixes.dtype),
                                                             (T, 2, 2))
    else:
        z_c, C_c = coverage_mean, coverage_cov
    _, outs = lax.scan(step, init, (emissions, specs, masks, R, fixes, fix_state, anchors,
                                    candidates, fix_cov, witness, first, z_c, C_c))
    return outs


def track_lazily(run_filter, fixes_for, shape: tuple[int, ...], candidates=None, fixes=None,
                 fix_state=None):
    """Run a tracker that asks for snapshot fixes, computing only the fixes it may use [S-10].

    ``run_filter(fixes (*shape, 2), fix_state (*shape,))`` returns
    ``(means, accepted, restarted, requested)`` (:func:`track_with_restarts`, batched);
    ``fixes_for(index)`` returns ``(theta (n, 2), available (n,))`` for the reports at the
    ``np.nonzero`` index.  Each run asks for the fixes of the requested reports and, with
    ``candidates`` (``(*shape,)`` bool, e.g. reports with at least two RSTDs), of every rejected
    candidate report (only a rejected report can re-start the filter, so this prefetch saves
    re-runs); the tracker is run again until no requested fix is missing.  The result equals one
    run with every fix computed beforehand.  ``fixes`` / ``fix_state`` (``(*shape, 2)``,
    ``(*shape,)``) are fixes known from the start (state 1 or 2; 0 = to be computed on request).

    Returns:
        ``(outputs of the last run, fix_state)``.
    """
    fixes = np.zeros((*shape, 2)) if fixes is None else np.array(fixes, float)
    state = np.zeros(shape, np.int32) if fix_state is None else np.array(fix_state, np.int32)
    while True:
        out = run_filter(fixes, state)
        requested = np.asarray(out[3]) & (state == 0)
        if not requested.any():
            return out, state
        ask = requested
        if candidates is not None:
            ask = ask | (~np.asarray(out[1], bool) & candidates & (state == 0))
        idx = np.nonzero(ask)
        theta, ok = fixes_for(idx)
        fixes[idx] = theta
        state[idx] = np.where(ok, 1, 2)


def tdoa_intersections(ref: np.ndarray, stations: np.ndarray, rstd: np.ndarray,
                       collinear_tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Every position with exactly the given two RSTDs: the intersections of two hyperbolas [N-47].

    Closed form (Fang's solution for three stations in the plane): with the reference at the
    origin, ``r_j - r_ref = d_j`` squared gives the linear pair ``s_j . x = (|s_j|^2 - d_j^2) / 2
    - d_j r`` in x for a given reference range r, so ``x = p - r q``; ``r = |x|`` is then the
    quadratic ``(|q|^2 - 1) r^2 - 2 (p . q) r + |p|^2 = 0``.  A root is kept when it is real,
    ``r >= 0`` and ``r + d_j >= 0`` for both rows (squaring adds the roots of ``r_j = -(r +
    d_j)``).  Two hyperbolas of three sites cross at most twice; noisy RSTDs may not cross.

    Args:
        ref: ``(..., 2)`` reference site [m]; stations: ``(..., 2, 2)`` the two other sites [m];
        rstd: ``(..., 2)`` values ``r_j - r_ref`` [m] [A-7].
        collinear_tol: sites whose 2 x 2 system has ``|det| <= tol * |s_1| |s_2|`` (collinear
            with the reference) give no candidate.

    Returns:
        ``(candidates (..., 2, 2) [m], valid (..., 2) bool)``; a candidate's RSTDs equal
        ``rstd`` to round-off; invalid entries are NaN.
    """
    s = np.asarray(stations, float) - np.asarray(ref, float)[..., None, :]
    d = np.asarray(rstd, float)
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    scale = np.linalg.norm(s[..., 0, :], axis=-1) * np.linalg.norm(s[..., 1, :], axis=-1)
    ok = np.abs(det) > collinear_tol * scale
    det = np.where(ok, det, 1.0)
    inv = np.stack([np.stack([s[..., 1, 1], -s[..., 0, 1]], -1),
                    np.stack([-s[..., 1, 0], s[..., 0, 0]], -1)], -2) / det[..., None, None]
    k = 0.5 * (np.sum(s**2, axis=-1) - d**2)
    p = np.einsum("...ij,...j->...i", inv, k)
    q = np.einsum("...ij,...j->...i", inv, d)
    a = np.sum(q**2, axis=-1) - 1.0
    b = -2.0 * np.sum(p * q, axis=-1)
    c = np.sum(p**2, axis=-1)
    disc = b**2 - 4.0 * a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    linear = np.abs(a) < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        # the two roots in the cancellation-free form (q, c / q); one root when a = 0
        qq = -0.5 * (b + np.where(b >= 0, root, -root))
        r1 = np.where(linear, -c / np.where(b == 0, np.nan, b), qq / np.where(a == 0, 1.0, a))
        r2 = np.where(linear, np.nan, c / np.where(qq == 0, np.nan, qq))
    r = np.stack([r1, r2], axis=-1)
    valid = (ok & (disc >= 0.0))[..., None] & np.isfinite(r) & (r >= 0.0)
    valid &= np.all(r[..., None] + d[..., None, :] >= -1e-9 * (1.0 + np.abs(r[..., None])),
                    axis=-1)
    x = p[..., None, :] - r[..., None] * q[..., None, :]
    x = x + np.asarray(ref, float)[..., None, :]
    # a double root appears twice: keep one
    valid[..., 1] &= ~(valid[..., 0] & (np.linalg.norm(x[..., 0, :] - x[..., 1, :], axis=-1)
                                        < 1e-6))
    return np.where(valid[..., None], x, np.nan), valid


def reference_power_db(config: NbiotConfig, site: np.ndarray, azimuth_deg: np.ndarray,
                       x: np.ndarray) -> np.ndarray:
    """Mean received power of the reference cell at candidate positions, up to a constant [dB]
    [N-47]: ``-b log10(d) + antenna gain`` of the link budget [N-19] (no shadowing: unknown).

    Args:
        site: ``(..., 2)`` reference site [m]; azimuth_deg: ``(...)`` its sector azimuth [deg];
        x: ``(..., k, 2)`` candidates [m].

    Returns:
        ``(..., k)`` [dB].
    """
    d = np.asarray(x) - np.asarray(site)[..., None, :]
    dist = np.maximum(np.linalg.norm(d, axis=-1), config.min_distance_m)
    bearing = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    off = (bearing - np.asarray(azimuth_deg)[..., None] + 180.0) % 360.0 - 180.0
    gain = -np.minimum(config.antenna_slope_db * (off / config.antenna_beamwidth_deg) ** 2,
                       config.antenna_backoff_db)
    return gain - config.path_loss_b_db * np.log10(dist / 1000.0)


def two_rstd_fixes(config: NbiotConfig, y: np.ndarray, st: np.ndarray, rf: np.ndarray,
                   cov: np.ndarray, ref_azimuth: np.ndarray) -> tuple[np.ndarray, ...]:
    """Snapshot fixes of two-RSTD reports from both hyperbola intersections [N-47].

    Of the (up to two) exact intersections (:func:`tdoa_intersections`) the fix is the one at
    which the reference cell -- the strongest the UE heard -- would be received stronger
    (:func:`reference_power_db`: nearer its site, inside its sector).  Each candidate's
    covariance is ``H^-1 R H^-T`` (H the 2 x 2 Jacobian of the RSTDs there: the WNLS covariance
    of an exactly determined fix, long along the hyperbolas where they cross at a shallow angle).

    Args:
        y: ``(n, m)`` reports whose first two rows are the RSTDs; st, rf: ``(n, m, 2)``;
        cov: ``(n, m, m)``; ref_azimuth: ``(n,)`` [deg] the reference cell's azimuth.

    Returns:
        ``(fix (n, 2), available (n,), candidates (n, 2, 2), valid (n, 2),
        candidate_cov (n, 2, 2, 2))``; available = an intersection exists; invalid candidates
        are NaN.
    """
    cand, valid = tdoa_intersections(rf[:, 0], st[:, :2], y[:, :2])
    x = np.nan_to_num(cand)
    d_s = x[:, :, None] - st[:, None, :2]  # (n, k, 2 rows, 2)
    d_r = x - rf[:, None, 0]
    H = (d_s / np.maximum(np.linalg.norm(d_s, axis=-1, keepdims=True), 1e-9)
         - (d_r / np.maximum(np.linalg.norm(d_r, axis=-1, keepdims=True), 1e-9))[:, :, None])
    valid &= np.abs(np.linalg.det(H)) > 1e-9  # tangent hyperbolas: no 2-D fix
    Hinv = np.linalg.inv(np.where(valid[..., None, None], H, np.eye(2)))
    cand_cov = Hinv @ cov[:, None, :2, :2] @ np.swapaxes(Hinv, -1, -2)
    power = np.where(valid, reference_power_db(config, rf[:, 0], ref_azimuth, x), -np.inf)
    best = np.argmax(power, axis=1)
    avail = valid.any(axis=1)
    fix = np.where(avail[:, None], cand[np.arange(len(best)), best], np.nan)
    cand = np.where(valid[..., None], cand, np.nan)
    return fix, avail, cand, valid, cand_cov


def _tdoa_h(spec_of):
    def h(state, sp):
        return mm.predict(state, spec_of(*sp))

    return h


def _snapshot_fixes(y, st, rf, mk, cov, t0, m_max, extent) -> tuple[np.ndarray, np.ndarray]:
    """Damped GN (3.7) snapshots of a batch of reports from their serving sites ``t0``:
    ``(theta (n, 2), available (n,))``; available = converged, at least two RSTDs, and within
    ``extent`` [m] of the serving site."""
    theta, ok = _gauss_newton_batch(y, st, rf, mk, cov, t0, m_max)
    ok &= mk.sum(axis=1) >= 2
    ok &= np.linalg.norm(theta - t0, axis=-1) < extent
    return theta, ok


def _gauss_newton_batch(y, st, rf, mk, cov, t0, m_max) -> tuple[np.ndarray, np.ndarray]:
    """Damped GN (3.7) on a batch of reports (:func:`build_reports`) from ``t0`` ``(n, 2)``, in
    chunks of ``_FIX_CHUNK`` (the last padded): one compiled shape for every batch, the static
    snapshots' and the tracker's requests alike.  Returns ``(theta (n, 2), converged (n,))``."""
    solve = _snapshot_solver(m_max)
    n = y.shape[0]
    chunk = _FIX_CHUNK
    pad = (-n) % chunk
    args = [np.concatenate([a, np.repeat(a[:1], pad, axis=0)]) for a in (y, st, rf, mk, cov, t0)]
    thetas, conv = [], []
    for lo in range(0, n + pad, chunk):
        r = solve(*(jnp.asarray(a[lo:lo + chunk]) for a in args))
        thetas.append(np.asarray(r.theta))
        conv.append(np.asarray(r.converged))
    return np.concatenate(thetas)[:n], np.concatenate(conv)[:n]


_FIX_CHUNK = 64
# the compiled programs below are built once per static setting and shared by every call
# (the study, its tests)


@cache
def _crlb_batch(m_max: int):
    """sqrt(tr CRLB) of ``m_max`` TDOA rows [S-11], vmapped over positions."""
    from toapos.models.noise import GaussianNoise

    spec_of = _tdoa_spec(m_max)
    return jax.jit(jax.vmap(
        lambda th, st, rf, mk, cov: crlb_rmse(th, spec_of(st, rf, mk), GaussianNoise(cov))))


@cache
def _snapshot_solver(m_max: int):
    """Batched damped GN (3.7) on ``m_max`` TDOA rows."""
    from toapos.inference.snapshot import damped_gauss_newton
    from toapos.models.noise import GaussianNoise

    spec_of = _tdoa_spec(m_max)
    return jax.jit(jax.vmap(
        lambda y, st, rf, mk, cov, t0: damped_gauss_newton(y, spec_of(st, rf, mk),
                                                           GaussianNoise(cov), t0)))


@cache
def _batched_tracker(m_max: int, restart_after: int, start_at_fix: bool):
    """:func:`track_with_restarts` over runs (vmap) with ``m_max`` RSTD rows."""
    h = _tdoa_h(_tdoa_spec(m_max))
    return jax.jit(jax.vmap(
        partial(track_with_restarts, h=h, restart_after=restart_after, start_at_fix=start_at_fix),
        in_axes=(0, None, None, 0, 0, 0, 0, 0, 0, None, None, 0, None, 0, 0, 0, 0, 0, None,
                 None, None)))


def dynamic_errors(config: NbiotConfig, tables: dict, *, quiet: bool = True,
                   cases: tuple[ReportingCase, ...] = CASES,
                   channels: tuple[str, ...] | None = None) -> dict:
    """EKF-CV tracking of RSTD reports under each case, speed and channel [N-23, S-10].

    ``channels`` (default ``config.channels``) runs a subset; each row keeps the random stream
    it has in the whole study.

    Returns:
        ``{(channel, case, speed): dict(errors (runs, T), budget (runs,), times (T,),
        accepted (runs, T), restarts (runs,), cells (runs, T), positions (runs, T, 2),
        estimates (runs, T, 2), reference_cell (runs, T), serving_cell (runs, T),
        serving_power_dbm (runs, T), restarted (runs, T), rstd_noise_m (runs, T, m),
        rstd_sd_m (runs, T, m))}``: errors [m], the RSTDs per minute, report times [s], reports
        used, re-starts, cells measured, the true and the filtered positions [m], the reference
        (strongest occasion) and serving (strongest mean power [N-54]) cells and the serving
        cell's mean received power [dBm], where the filter re-started (the first report's start
        [N-49] included), and per RSTD row its error y - h(truth) and R's sd sqrt(R_jj) [m]
        (0 on padding) -- the diagnostics behind [N-63].
    """
    from toapos.models.dynamics import constant_velocity

    net = make_network(config)
    m_max = config.max_rstd
    k_max = m_max + 1
    thresholds = jnp.asarray(_restart_gate_table(m_max, config.gate_probability))
    extent = 2.0 * float(np.max(np.linalg.norm(net.wrap, axis=1)))
    filt = _batched_tracker(m_max, config.restart_after, config.start_at_fix)
    if config.coverage_constraint:
        from scipy.stats import chi2

        cov_model = coverage_model(config, neighbour_min=config.coverage_neighbour_min)
        cov_threshold = float(chi2.ppf(config.coverage_probability, 2))
    max_range = config.restart_range_isd * config.isd_m
    out = {}
    jobs = [(ch, c, v) for ch in (config.channels if channels is None else channels)
            for c in cases for v in config.speeds_kmh]
    for ch, case, speed in progress(jobs, desc="tracking", quiet=quiet):
        sp, sv = config.ekf_p0_std[0], velocity_std(config, speed, config.ekf_p0_std[1])
        p0 = jnp.diag(jnp.asarray([sp**2, sp**2, sv**2, sv**2]))
        rp, rv = config.restart_std[0], velocity_std(config, speed, config.restart_std[1])
        restart_cov = jnp.diag(jnp.asarray([rp**2, rp**2, rv**2, rv**2]))
        table = tables[(ch, speed)]
        rng = np.random.default_rng([config.seed, 7, case.case, int(speed * 10),
                                     config.channels.index(ch)])
        pos, sinr, images, power = [], [], [], []
        for _ in range(config.runs):
            p = trajectory(rng, config, speed, case.period_s, net)
            shadow = rng.normal(0.0, config.shadowing_db, size=len(net.sites))
            s, im, pw = cell_sinr(config, net, p, shadow, power=True)
            pos.append(p)
            sinr.append(s)
            images.append(im)
            power.append(pw)
        pos, sinr, images, power = np.stack(pos), np.stack(sinr), np.stack(images), np.stack(power)
        R_, T_, C_ = sinr.shape
        err, occ, det = draw_links(rng, table, sinr)
        heard = det & (occ >= config.detect_sinr_db)
        sig = link_sigma_at(table, occ, config.sigma_floor_m)
        ranked = -np.sort(-np.where(heard, occ, -np.inf), axis=-1)
        want = np.zeros((R_, T_), int)
        sent = np.zeros((R_, T_), int)
        window = int(round(60.0 / case.period_s))
        num_heard = heard.sum(axis=-1)
        for t in range(T_):  # the rolling budget makes the counts sequential in time
            used = sent[:, max(0, t - (window - 1)):t].sum(axis=1) if window > 1 else 0
            n = _num_rstd(case, config, ranked[:, t], used)
            want[:, t] = np.where(n > 0, n + 1, 0)
            sent[:, t] = np.where(n > 0, np.maximum(np.minimum(n + 1, num_heard[:, t]) - 1, 0),
                                  0)
        n_all = R_ * T_
        im_flat = images.reshape(n_all, *images.shape[2:])
        cells, valid = select_cells_batch(net, occ.reshape(n_all, C_), heard.reshape(n_all, C_),
                                          want.reshape(n_all), k_max)
        if config.avoid_collinear:  # [N-55]
            cells = prefer_non_collinear(net, im_flat, cells, valid, heard.reshape(n_all, C_))
        reports = build_reports(net, pos.reshape(n_all, 2), im_flat, cells, valid,
                                err.reshape(n_all, C_), sig.reshape(n_all, C_), m_max)
        serving = im_flat[np.arange(n_all), net.cell_site[cells[:, 0]]]
        # two-RSTD reports: both intersections, the fix by the reference cell [N-47]; these
        # fixes are known for every such report and witness the track [N-48]
        two = (reports[3].sum(axis=1) == 2) & config.crossing_fixes
        wfix, wok, wcand, wvalid, wcov = two_rstd_fixes(
            config, reports[0][two], reports[1][two], reports[2][two], reports[4][two],
            net.cell_azimuth[cells[two, 0]])
        wvalid &= np.linalg.norm(np.nan_to_num(wcand) - serving[two, None], axis=-1) < extent
        wok &= np.linalg.norm(np.nan_to_num(wfix) - serving[two], axis=-1) < extent
        fix0 = np.zeros((n_all, 2))
        cands = np.full((n_all, 2, 2), np.nan)
        fix_cov = np.broadcast_to(np.eye(2), (n_all, 2, 2, 2)).copy()
        witness = np.zeros(n_all, bool)
        fix0[two] = np.where(wok[:, None], np.nan_to_num(wfix), 0.0)
        cands[two] = np.where((wvalid & wok[:, None])[..., None], wcand, np.nan)
        fix_cov[two] = np.where(wok[:, None, None, None], wcov, np.eye(2))
        witness[two] = wok
        fix_state0 = witness.astype(np.int32)
        witness &= config.crossing_witness
        y, st, rf, mk, cov, serving, fix0, cands, fix_cov, witness, fix_state0 = (
            a.reshape(R_, T_, *a.shape[1:])
            for a in (*reports, serving, fix0, cands, fix_cov, witness, fix_state0))
        x0 = np.concatenate([serving[:, 0], np.zeros((R_, 2))], axis=1)
        serving_cell = power.argmax(axis=-1)
        if config.coverage_constraint:  # [N-54]
            z_c, C_c = coverage_prior(cov_model, net, images, serving_cell, power.max(axis=-1),
                                      np.argsort(-power, axis=-1)[..., 1])
            kappa = coverage_inflation(config, speed, case.period_s)
            cover = (jnp.asarray(z_c), jnp.asarray(C_c * kappa), cov_threshold,
                     config.coverage_max_rstd)
        else:
            cover = (None, None, jnp.inf, jnp.inf)
        dyn = constant_velocity(case.period_s, process_noise_sigma(config, speed))
        decay = (float(np.exp(-case.period_s / config.witness_memory_s))
                 if config.witness_memory_s > 0 else 0.0)  # [N-63]

        def run_filter(fixes, state, x0=x0, dyn=dyn, p0=p0, restart_cov=restart_cov, cov=cov, y=y,
                       st=st, rf=rf, mk=mk, serving=serving, cands=cands, fix_cov=fix_cov,
                       witness=witness, cover=cover, decay=decay):
            return tuple(np.asarray(a) for a in filt(
                jnp.asarray(x0), p0, dyn, jnp.asarray(cov), jnp.asarray(y),
                (jnp.asarray(st), jnp.asarray(rf), jnp.asarray(mk)), jnp.asarray(mk),
                jnp.asarray(fixes), jnp.asarray(state), thresholds, restart_cov,
                jnp.asarray(serving), max_range, jnp.asarray(cands), jnp.asarray(fix_cov),
                jnp.asarray(witness), *cover, decay))

        def fixes_for(idx, y=y, st=st, rf=rf, mk=mk, cov=cov, serving=serving):
            return _snapshot_fixes(y[idx], st[idx], rf[idx], mk[idx], cov[idx], serving[idx],
                                   m_max, extent)

        (means, acc, rst, _), _ = track_lazily(run_filter, fixes_for, (R_, T_),
                                               candidates=mk.sum(axis=-1) >= 2, fixes=fix0,
                                               fix_state=fix_state0)
        out[(ch, case.case, speed)] = {
            "errors": np.linalg.norm(means[..., :2] - pos, axis=-1),
            "budget": sent.sum(axis=1) / (T_ * case.period_s / 60.0),
            "times": np.arange(T_) * case.period_s,
            "accepted": acc,
            # the start at the first fix [N-49] is not a re-start
            "restarts": rst[:, int(config.start_at_fix):].sum(axis=1),
            "restarted": rst,
            "rstd_noise_m": np.where(mk, y - (np.linalg.norm(st - pos[:, :, None], axis=-1)
                                               - np.linalg.norm(rf - pos[:, :, None], axis=-1)),
                                     0.0),
            "rstd_sd_m": np.sqrt(np.where(mk, np.diagonal(cov, axis1=-2, axis2=-1), 0.0)),
            "cells": np.where(mk.any(axis=-1), mk.sum(axis=-1) + 1, 0),
            "positions": pos, "estimates": means[..., :2],
            "reference_cell": cells[:, 0].reshape(R_, T_),
            "serving_cell": serving_cell,
            "serving_power_dbm": power.max(axis=-1),
        }
    return out


# ---------------------------------------------------------------------------------------------
# The study: run (no I/O) and write
# ---------------------------------------------------------------------------------------------


@dataclass
class NbiotResult:
    """What :func:`run` computes and :func:`write` writes.

    Attributes:
        config: the settings.
        tables: ``{(channel, speed): LinkTable}``.
        static: :func:`static_errors` output; dynamic: :func:`dynamic_errors` output.
        static_rows, tracking_rows, crlb_rows: the report's tables (lists of dicts).
        example_path: ``(T, 2)`` one trajectory for the layout figure [m].
        seconds: wall time per stage.
    """

    config: NbiotConfig
    tables: dict = field(repr=False)
    static: dict = field(repr=False)
    dynamic: dict = field(repr=False)
    static_rows: list
    tracking_rows: list
    crlb_rows: list
    example_path: np.ndarray = field(repr=False)
    seconds: dict = field(default_factory=dict)


def _static_rows(static: dict) -> list[dict]:
    rows = []
    for (ch, k), d in static.items():
        # a failed snapshot carries the error of its cell-ID fallback [N-21]; the share of
        # them is reported beside the percentiles
        ok = d["converged"]
        e = d["errors"]
        q = lambda p, e=e: float(np.quantile(e, p / 100.0, method="inverted_cdf"))  # noqa: E731
        rows.append({"channel": ch, "cells": k, "p50_m": q(50), "p67_m": q(67), "p90_m": q(90),
                     "mean_m": float(e.mean()),
                     "mean_converged_m": float(e[ok].mean()) if ok.any() else np.nan,
                     "failed_share": float(np.mean(~ok)),
                     "share_fewer_cells_heard": float(np.mean(d["heard"] < k)),
                     "thesis_p90_m": THESIS_STATIC_P90[ch] if k == 4 else float("nan")})
    return rows


def tracking_gain_rows(static_rows: list[dict], tracking_rows: list[dict],
                       cells: int = 4, case: int = 2) -> list[dict]:
    """What the tracker adds to the snapshots, ours beside the thesis's (the evidence of
    [N-65]): per channel and speed, the static 90th percentile with ``cells`` cells over the
    tracking 90th percentile of ``case`` (case 2: 3 RSTDs, the same 4 cells), for our rows and
    for the thesis's (S4.1 with Table 4.3).  The snapshots share the link and system level with
    the tracker, so a gain above the thesis's with static errors at or above its own says
    that the tracker, not the model of the links, lowers the tracking errors.

    Returns:
        rows of ``channel, speed_kmh, static_p90_m, tracking_p90_m, gain, thesis_gain,
        gain_over_thesis`` (NaN where the thesis has no number).
    """
    static = {(r["channel"], r["cells"]): r for r in static_rows}
    rows = []
    for r in tracking_rows:
        st = static.get((r["channel"], cells))
        if r["case"] != case or st is None:
            continue
        gain = st["p90_m"] / r["p90_m"]
        thesis = (THESIS_STATIC_P90.get(r["channel"], np.nan) / r["thesis_p90_m"]
                  if cells == 4 and np.isfinite(r["thesis_p90_m"]) else float("nan"))
        rows.append({"channel": r["channel"], "speed_kmh": r["speed_kmh"],
                     "static_p90_m": st["p90_m"], "tracking_p90_m": r["p90_m"],
                     "gain": gain, "thesis_gain": thesis, "gain_over_thesis": gain / thesis})
    return rows


def _case(number: int) -> ReportingCase:
    return next(c for c in CASES if c.case == number)


def _lost(errors: np.ndarray, limit_m: float, last: int) -> np.ndarray:
    """Runs whose median error over the final ``last`` reports exceeds ``limit_m`` [N-23]: a
    tracker that has lost the UE stays off; one epoch beyond the limit is the normal ETU spread
    (its 90th percentile is ~200 m)."""
    return np.median(errors[:, -max(1, int(last)):], axis=1) > limit_m


def _minutes_over(errors: np.ndarray, limit_m: float, last: int) -> float:
    """Share of all whole one-minute windows (``last`` reports, non-overlapping, every run)
    whose median error exceeds ``limit_m`` [N-23]: the rate of minute-long excursions; a lost
    share near it says the final minute is an ordinary one, not a lost track."""
    n = max(1, int(last))
    k = errors.shape[1] // n
    if k == 0:
        return float("nan")
    windows = errors[:, errors.shape[1] - k * n:].reshape(errors.shape[0], k, n)
    return float(np.mean(np.median(windows, axis=-1) > limit_m))


def _tracking_rows(config: NbiotConfig, dynamic: dict) -> list[dict]:
    rows = []
    for (ch, c, v), d in dynamic.items():
        e = d["errors"].ravel()
        th = THESIS_TABLE_4_3.get((ch, c))
        vi = config.speeds_kmh.index(v) if th and len(config.speeds_kmh) == 3 else None
        rows.append({
            "channel": ch, "case": c, "speed_kmh": v, "mean_m": float(e.mean()),
            "median_m": float(np.median(e)),
            "p67_m": float(np.percentile(e, 67)), "p90_m": float(np.percentile(e, 90)),
            "lost_runs": float(np.mean(_lost(d["errors"], config.lost_after_m,
                                             round(60.0 / _case(c).period_s)))),
            "diverged_runs": float(np.mean(_lost(d["errors"], config.isd_m,
                                                 round(60.0 / _case(c).period_s)))),
            "minutes_over_limit": _minutes_over(d["errors"], config.lost_after_m,
                                                round(60.0 / _case(c).period_s)),
            "rejected_reports": float(1.0 - np.mean(d["accepted"][d["cells"] > 1]))
            if np.any(d["cells"] > 1) else float("nan"),
            "restarts_per_run": float(np.mean(d["restarts"])),
            "budget_per_min": float(np.mean(d["budget"])),
            "thesis_mean_m": th[0][vi] if vi is not None else float("nan"),
            "thesis_p67_m": th[1][vi] if vi is not None else float("nan"),
            "thesis_p90_m": th[2][vi] if vi is not None else float("nan"),
            "mean_over_thesis": float(e.mean()) / th[0][vi] if vi is not None else float("nan"),
            "thesis_budget": th[3] if th else "",
        })
        r = rows[-1]
        lo, hi = MEAN_RATIO_TARGET.get(ch, (-np.inf, np.inf))
        ratio = r["mean_over_thesis"]
        r["meets_mean_target"] = bool(lo <= ratio <= hi) if np.isfinite(ratio) else None
        r["meets_lost_target"] = bool(r["lost_runs"] <= LOST_TARGET)
    return rows


def run(config: NbiotConfig = NbiotConfig(), *, quiet: bool = True) -> NbiotResult:
    """Run the whole Chapter 4 study (link level, static snapshots with the CRLB, tracking)."""
    config.check()
    t0 = time.perf_counter()
    tables = link_table(jax.random.PRNGKey(config.seed), config, quiet=quiet)
    t_link = time.perf_counter() - t0
    static = static_errors(config, tables, quiet=quiet)
    t_static = time.perf_counter() - t0 - t_link
    dynamic = dynamic_errors(config, tables, quiet=quiet)
    t_dyn = time.perf_counter() - t0 - t_link - t_static
    example = trajectory(np.random.default_rng(config.seed), config, 10.0, 4.0,
                         make_network(config))
    return NbiotResult(config, tables, static, dynamic, _static_rows(static),
                       _tracking_rows(config, dynamic), crlb_static(static), example,
                       {"link_level": t_link, "static": t_static, "tracking": t_dyn})


def quick_config(**overrides) -> NbiotConfig:
    """A small configuration for tests and the demo (minutes become seconds)."""
    base = NbiotConfig(num_nprs=10, link_occasions=25, runs=4, static_positions_per_run=10,
                       duration_s=120.0, snr_grid_db=tuple(float(x) for x in range(-22, 32, 6)),
                       sigma_neighbours=20)
    return replace(base, **overrides)


def _std_text(std: tuple) -> str:
    pos, vel = std
    return f"{pos:g} m, " + ("v / sqrt(2)" if vel is None else f"{vel:g} m/s")


def settings(config: NbiotConfig) -> dict:
    """Every setting, the reporting cases, and the tags of what the thesis leaves open."""
    cfg = config.to_dict()
    cfg["cases"] = [asdict(c) for c in CASES]
    cfg["not_from_thesis"] = {
        "link budget": "path loss 128.1 + 37.6 log10(d/km), 8 dB shadowing per site, 3GPP "
                       "sector pattern, 46 dBm / 100 PRB, NF 9 dB, v-shift reuse 6 [N-19]",
        "cell selection": "the occasion's SINR (mean SINR + fading gain) ranks the cells [S-6]",
        "detection": f"zeta peak >= (1 + {config.detect_sigmas:g} cv) x noise floor [S-7]",
        "averaging": f"{config.averaging} average of the N_NPRS correlations [A-6]",
        "static fallback": "a failed GN snapshot reports its serving cell's site [N-21]",
        "fading": f"Rayleigh taps; block fading when static, Clarke/Jakes at f_D = v f_c / c, "
                  f"f_c = {config.carrier_hz / 1e9:g} GHz, when moving [S-8]",
        "R": f"diag(s_j^2) + s_ref^2 11^T [A-8]; s = sd of the {config.sigma_neighbours} "
             "detected link errors nearest in occasion SINR [S-9], floored at "
             f"{config.sigma_floor_m:g} m",
        "EKF": "Algorithm 2, CV with sigma_w = "
               + (f"{config.ekf_sigma_w} m/s^2" if config.ekf_sigma_w is not None else
                  "sqrt(v^3 (1 - sin(a)/a) / L), matched to the trajectory's turns ("
                  + ", ".join(f"{process_noise_sigma(config, v):.3g}"
                              for v in config.speeds_kmh) + " m/s^2 at "
                  + "/".join(f"{v:g}" for v in config.speeds_kmh) + " km/h)")
               + " [S-12], start at the "
               f"serving site with P0 sd ({_std_text(config.ekf_p0_std)}) [N-23, N-46]; "
               f"chi2 gate p = {config.gate_probability} on the whole innovation from the "
               f"first report; re-start from the report's snapshot fix after "
               f"{config.restart_after} rejected reports or {config.restart_after} two-RSTD "
               f"fixes off the track, or when the witnesses pooled over the last "
               f"{config.witness_memory_s:g} s are [N-63], P sd "
               f"({_std_text(config.restart_std)}) [S-10, N-48]; "
               "two-RSTD fixes: the intersection the reference cell favours [N-47]",
        "serving-cell coverage": (
            f"outside the {config.coverage_probability:g} region of the serving cell's coverage "
            f"model ({config.coverage_bins} power classes"
            + (f" x the second-strongest cell's place, classes of >= "
               f"{config.coverage_neighbour_min} positions [N-69]"
               if config.coverage_neighbour_min > 0 else "")
            + f", reports with <= "
            f"{config.coverage_max_rstd} RSTDs, covariance x "
            + (f"{config.coverage_inflation:g}" if config.coverage_inflation is not None else
               f"max(1, {config.coverage_metres:.3g} m / (v T_rep))")
            + ") the position is conditioned on it [N-54]"
            if config.coverage_constraint else "off [N-54]"),
        "three-cell reports": ("a third site collinear with the first two is replaced by the "
                               "strongest heard one that is not [N-55]"
                               if config.avoid_collinear else "the K strongest [N-19, N-55]"),
        "CRLB": "per cell the NPRS delay bound at the occasion SINR, RSTD covariance with the "
                "common reference, J = H^T R^-1 H [S-11]",
        "cases 4 and 5": "4 s period, SINR-driven counts, rolling-minute budget [A-9]",
        "metrics": "pooled per-epoch horizontal errors [A-10]; Table 4.3 rows = cases 1..5 "
                   "[A-22]",
    }
    return cfg


#: Per headline number: what it is and the assumptions that drive it.
_DRIVERS = {
    "static": "[S-6] fading in cell ranking, [S-7] detection test, [S-9] R, link budget "
              "(shadowing 8 dB, path loss) [N-19], GN start at the serving site and the cell-ID "
              "fallback of failed snapshots [N-21]",
    "EPA": "[S-12] sigma_w matched to the trajectory's turns (the speed trend), [A-6] coherent "
           "averaging with [S-8] Doppler (link errors grow with speed), [S-7] detection test, "
           "[S-10] gate and re-starts, [S-9] R, trajectory [N-22]; case 1 (3 cells): the "
           "two crossings of two RSTD hyperbolas [N-47, N-48], the start at the first fix "
           "[N-49] and the velocity prior [N-46]; the serving cell's coverage [N-54] and no "
           "collinear three-cell reports [N-55]",
    "ETU": "first-tap bias of unresolved ETU multipath at 180 kHz (4.3); [A-6] coherent "
           "averaging with [S-8] Doppler (40 ms at 30 km/h keeps 0.14 of the coherent gain); "
           "[S-12] sigma_w matched to the trajectory's turns and [N-46] the velocity prior "
           "(below the thesis at 3 km/h: the tracker, not the links, [N-65]); [N-54] the "
           "serving cell's coverage with the second-strongest cell's place [N-69] (below the "
           "thesis at 10-30 km/h); [N-55]; [N-63] pooled "
           "witnesses (case 1); [S-9] R, [S-10] gate, [A-9] cases 4/5, [A-10]",
    "lost": "[N-23] definition (median of the final minute above 200 m, channel-independent; "
            "compare minutes_over_limit, the rate of such minutes anywhere in the runs); "
            "2 RSTDs of ETU links per report (cases 1, 5): excursions the RSTDs cannot tell "
            "from the truth [N-23], bounded by the serving cell's coverage and the "
            "second-strongest cell's place [N-54, N-69]; a track on "
            "the second crossing of two hyperbolas or drifting along them at 3 km/h, re-started "
            "by the witnesses pooled over a minute [N-63]; [N-55] collinear sites; [S-12] "
            "sigma_w, [S-10] re-starts",
    "crlb": "[S-11] single-path delay bound at the occasion SINR (no multipath), [S-6] "
            "selection",
    "gain": "[N-65]: the static snapshots share the link and system level with the tracker; "
            "[S-12] sigma_w and [N-46] the velocity prior of the speed class (error ~ q^(1/8), "
            "q ~ v^3)",
}


def write(result: NbiotResult, out_dir: str | Path) -> Path:
    """Write report.md, static.csv, tracking.csv, crlb.csv, link_table.csv, config.json and the
    figures into ``out_dir``; returns the path of report.md."""
    import json

    import pandas as pd

    from toapos.analysis import plots
    from toapos.analysis.report import Report
    from toapos.io import write_json, write_table

    config = result.config
    out = Path(out_dir)
    static_df = pd.DataFrame(result.static_rows)
    dyn_df = pd.DataFrame(result.tracking_rows)
    crlb_df = pd.DataFrame(result.crlb_rows)
    link_rows = []
    for (ch, v), tab in result.tables.items():
        for i, g in enumerate(tab.snr_db):
            d = tab.detected[i]
            e = tab.errors_m[i][d]
            link_rows.append({"channel": ch, "speed_kmh": v, "snr_db": g,
                              "detected_share": float(d.mean()),
                              "mean_m": float(e.mean()) if e.size else np.nan,
                              "sd_m": float(e.std(ddof=1)) if e.size > 1 else np.nan,
                              "sigma_R_m": float(tab.sigma_m[i])})
    write_table(out / "static.csv", static_df)
    write_table(out / "tracking.csv", dyn_df)
    write_table(out / "crlb.csv", crlb_df)
    write_table(out / "link_table.csv", pd.DataFrame(link_rows))
    cfg = settings(config)
    cfg["seconds"] = result.seconds
    write_json(out / "config.json", cfg)

    report = Report(out, "NB-IoT OTDOA study (thesis Chapter 4)")
    report.text(
        f"NPRS with N_NPRS = {config.num_nprs} subframes every {config.nprs_period_ms:g} ms over "
        f"EPA/ETU channels; {config.lattice ** 2} sites x {len(config.sector_azimuths_deg)} cells,"
        f" ISD {config.isd_m:g} m with wrap-around; {config.runs} Monte Carlo runs per curve. "
        "Link level: the band-limited NPRS receiver of `toapos.models.nprs` (first-tap threshold "
        f"0.5 (4.3), {config.averaging} averaging of the subframes' correlations [A-6], "
        "peak-to-noise-floor detection [S-7]) "
        "over Rayleigh taps, block-fading when static and Clarke/Jakes-fading at the UE speed "
        "[S-8]. System level: link budget, per report one occasion per cell whose fading gain "
        "enters the SINR that ranks the cells [S-6], RSTDs of the K strongest heard cells, "
        "R from the whole spread of the link errors [S-9], damped Gauss-Newton snapshots and the "
        "EKF of Algorithm 2 with the process noise of the trajectory's turns [S-12], "
        "whole-innovation gating and re-starts [S-10]; beyond the thesis, the serving cell's "
        "coverage as a constraint [N-54] and no collinear three-cell reports [N-55]."
    )
    report.heading("Headline numbers and the assumptions that drive them")
    report.table(_headlines(result), floatfmt=".3g")
    report.figure(plots.plot_nbiot_layout(make_network(config).sites, make_network(config).wrap,
                                          config.sector_azimuths_deg, result.example_path),
                  "nbiot_layout", "Fig. 4.2: sites (red, sector azimuths as ticks) and an "
                  "example trajectory (unwrapped; the radio distance wraps on the torus).")
    curves = {}
    for (ch, v), tab in result.tables.items():
        if v not in (0.0, max(config.speeds_kmh)):
            continue
        d = tab.detected
        e = np.where(d, tab.errors_m, np.nan)
        curves[f"{ch} {v:g} km/h"] = {
            "mean": np.nanmean(e, axis=1), "sigma": tab.sigma_m,
            "p90": np.nanpercentile(np.abs(e), 90, axis=1), "detected": d.mean(axis=1)}
    report.figure(plots.plot_link_curves(np.asarray(config.snr_grid_db), curves),
                  "nbiot_link_level", "Link level: TOA error of the detected occasions of the "
                  "first-tap receiver (4.3) against the mean SINR (mean = bias, sd = R's sigma "
                  "[S-9], |e| p90) and the share of occasions passing the detection test [S-7].")
    panels = []
    for ch in config.channels:
        series = []
        for i, k in enumerate(config.static_cells):
            d = result.static[(ch, k)]
            series.append((d["errors"],
                           f"{k} cells ({100 * np.mean(~d['converged']):.0f}% cell-ID fallback)",
                           {"color": f"C{i}"}))
            series.append((d["crlb"], f"CRLB, {k} cells", {"color": f"C{i}", "ls": ":"}))
        panels.append((f"static, {ch}", series))
    report.figure(plots.plot_cdf_panels(panels, xlim=(0.3, 1e4)), "nbiot_static_cdf",
                  "Fig. 4.3 with the bound: CDFs of the static horizontal error (damped "
                  "Gauss-Newton, WNLS with correlated R) by the number of measured cells (solid; "
                  "a failed snapshot reports its serving cell's site [N-21]), and of the OTDOA "
                  "CRLB of the same snapshots (dotted) [S-11].")
    vmax = max(config.speeds_kmh)
    # Fig. 4.4 is case 1; a result without case-1 rows (a subset of the cases) shows its first
    ran = sorted({c for (_, c, v) in result.dynamic if v == vmax})
    c4 = 1 if 1 in ran or not ran else ran[0]
    report.figure(plots.plot_error_band([
        (f"EKF, case {c4}, {vmax:g} km/h, {ch} ({config.runs} runs)",
         result.dynamic[(ch, c4, vmax)]["times"], result.dynamic[(ch, c4, vmax)]["errors"])
        for ch in config.channels if (ch, c4, vmax) in result.dynamic]),
        "nbiot_ekf_time", f"Fig. 4.4: EKF error over time for case {c4} at {vmax:g} km/h: "
        "min-max over the runs (band), mean (line) and median (dotted).")
    styles = ["-", "--", ":"]
    for name, cases, speeds, caption in (
        ("nbiot_cases_2_3", (2, 3), config.speeds_kmh,
         "Fig. 4.5: CDFs of the EKF error, case 2 (solid) against case 3 (dashed), per speed."),
        ("nbiot_cases_3_4_5", (3, 4, 5), (vmax,),
         f"Fig. 4.6: CDFs of the EKF error at {vmax:g} km/h, cases 3, 4 (on demand, more) and "
         "5 (on demand, fewer)."),
    ):
        panels = [(f"EKF, {ch}", [(result.dynamic[(ch, c, v)]["errors"],
                                   f"case {c}, {v:g} km/h", {"ls": styles[ci], "color": f"C{si}"})
                                  for si, v in enumerate(speeds) for ci, c in enumerate(cases)
                                  if (ch, c, v) in result.dynamic])
                  for ch in config.channels]
        report.figure(plots.plot_cdf_panels(panels), name, caption)
    report.heading("Static positioning")
    report.text("Horizontal errors of damped Gauss-Newton initialised at the serving site. "
                "`failed_share`: snapshots the estimator reports as not converged (collinear "
                "sites, the iteration limit or a runaway estimate); they report the serving "
                "cell's site, the cell-ID fallback [N-21], and enter the percentiles and `mean_m` "
                "with its error (`mean_converged_m` leaves them out); "
                "`share_fewer_cells_heard`: snapshots where "
                "fewer cells than asked were heard (failure mode S4.2). The thesis reports 76 m "
                "(EPA) and 495 m (ETU) as 90th percentiles with 4 cells (S4.1).")
    report.table(static_df, floatfmt=".3g")
    report.heading("Static errors against the CRLB of NB-IoT OTDOA (beyond the thesis, Ch. 7.2)")
    report.text("Per snapshot, sqrt(tr J^-1) with J = H^T R^-1 H for the RSTDs of the cells the "
                "UE used, R = diag(s_j^2) + s_ref^2 11^T and s_i = c / sqrt(2 SNR_i beta^2) the "
                "delay bound of cell i's NPRS occasion at its SINR (beta^2 = the NPRS's "
                "mean-square bandwidth summed over the N_NPRS subframes) [S-11]. The bound "
                "assumes one resolved path: the gap to the errors is the price of the first-tap "
                "estimator and of the unresolved multipath at 180 kHz, largest for ETU.")
    report.table(crlb_df, floatfmt=".3g")
    report.heading("Tracking under reporting budgets (Table 4.3)")
    report.text("Pooled per-epoch horizontal errors of the EKF [A-10]; `budget_per_min` is the "
                "measured number of RSTDs per minute; `lost_runs` is the share of runs whose "
                f"median error over the final minute exceeds {config.lost_after_m:g} m [N-23], "
                "`diverged_runs` those where it exceeds one ISD (the filter is a cell away; a "
                "diagnostic beside the lost runs, which also count minute-long excursions "
                "the filter recovers from); `minutes_over_limit` the share of all one-minute "
                f"windows of all runs whose median exceeds {config.lost_after_m:g} m (the "
                "excursion rate: a lost share near it means the final minute is an ordinary "
                "minute, not a track that stays lost); "
                "`rejected_reports` the share of "
                "reports (with at least one RSTD) the chi-square gate rejected; "
                "`restarts_per_run` the re-starts from a snapshot fix [S-10]. Thesis rows are "
                "taken as cases 1..5 in printed order [A-22]; compare by case definition, and "
                "expect orders of magnitude, not digits: the thesis's system simulator is not "
                "public. `meets_mean_target` / `meets_lost_target`: the project's acceptance "
                "target (EPA mean at most 2x the thesis's, ETU mean within 0.6-1.5x, at most 2 % "
                "of the runs lost), not a thesis statement.")
    report.table(dyn_df, floatfmt=".3g")
    gain = tracking_gain_rows(result.static_rows, result.tracking_rows)
    if gain:
        report.heading("What the tracker adds to the snapshots (Table 4.3 against S4.1)")
        report.text("Static 90th percentile with 4 cells over the case-2 tracking 90th percentile "
                    "(3 RSTDs: the same 4 cells), ours and the thesis's (S4.1 with Table 4.3). The "
                    "snapshots share the link and system level with the tracker: static errors at "
                    "or above the thesis's with a gain above its gain mean that the tracker, not "
                    "the model of the links, puts our tracking errors below the thesis's [N-65]. "
                    "The gain grows at low speed because the EKF is told the speed class "
                    "[S-12, N-46]: a measurement-limited CV filter's error scales as q^(1/8), "
                    "and q ~ v^3.")
        report.table(gain, floatfmt=".3g")
    misses = [r for r in result.tracking_rows
              if r["meets_mean_target"] is False or not r["meets_lost_target"]]
    report.text("Rows missing the target: " + ("none." if not misses else "; ".join(
        f"{r['channel']} case {r['case']} at {r['speed_kmh']:g} km/h ("
        + ", ".join(x for x in (
            None if r["meets_mean_target"] is not False else f"mean {r['mean_over_thesis']:.2f}x",
            None if r["meets_lost_target"] else f"{100 * r['lost_runs']:.0f}% lost") if x)
        + ")" for r in misses) + "."))
    report.heading("Configuration")
    report.text("Every setting (also in `config.json`); tagged entries are not from the thesis:")
    report.table([{"setting": k, "value": v} for k, v in cfg["not_from_thesis"].items()])
    report.text("```\n" + json.dumps({k: v for k, v in cfg.items() if k != "not_from_thesis"},
                                     indent=1, default=float) + "\n```")
    report.text("Wall time: " + ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items())
                + ".")
    return report.write()


def _headlines(result: NbiotResult) -> list[dict]:
    rows = []
    st = {(r["channel"], r["cells"]): r for r in result.static_rows}
    for ch in result.config.channels:
        r = st.get((ch, 4))
        if r is not None:
            rows.append({"number": f"static p90, 4 cells, {ch} [m]", "ours": r["p90_m"],
                         "thesis": r["thesis_p90_m"], "driven by": _DRIVERS["static"]})
    for ch in result.config.channels:
        tr = [r for r in result.tracking_rows if r["channel"] == ch]
        if not tr:
            continue
        ratios = [r["mean_over_thesis"] for r in tr if np.isfinite(r["mean_over_thesis"])]
        if ratios:
            rows.append({"number": f"Table 4.3 {ch}: mean / thesis mean, range over rows",
                         "ours": f"{min(ratios):.2f}-{max(ratios):.2f}",
                         "thesis": "1", "driven by": _DRIVERS[ch]})
        p67 = [v for (c, _), t in THESIS_TABLE_4_3.items() if c == ch for v in t[1]]
        rows.append({"number": f"Table 4.3 {ch}: 67th percentile [m], range over rows",
                     "ours": f"{min(r['p67_m'] for r in tr):.0f}-"
                             f"{max(r['p67_m'] for r in tr):.0f}",
                     "thesis": f"{min(p67)}-{max(p67)}", "driven by": _DRIVERS[ch]})
        rows.append({"number": f"Table 4.3 {ch}: lost runs, worst row",
                     "ours": f"{100 * max(r['lost_runs'] for r in tr):.1f}%",
                     "thesis": "not reported", "driven by": _DRIVERS["lost"]})
        lo, hi = MEAN_RATIO_TARGET.get(ch, (-np.inf, np.inf))
        rows.append({"number": f"Table 4.3 {ch}: rows meeting the target (mean / thesis in "
                               f"[{lo:g}, {hi:g}]; lost runs <= {100 * LOST_TARGET:g}%)",
                     "ours": f"mean {sum(bool(r['meets_mean_target']) for r in tr)}/{len(tr)}, "
                             f"lost {sum(r['meets_lost_target'] for r in tr)}/{len(tr)}",
                     "thesis": "project target",
                     "driven by": "the mean and lost-run rows above"})
    gain = tracking_gain_rows(result.static_rows, result.tracking_rows)
    for ch in result.config.channels:
        g = [r for r in gain if r["channel"] == ch]
        if g:
            rows.append({"number": f"Table 4.3 {ch}: static p90 (4 cells) / case-2 p90, at "
                                   + "/".join(f"{r['speed_kmh']:g}" for r in g) + " km/h",
                         "ours": "/".join(f"{r['gain']:.2f}" for r in g),
                         "thesis": "/".join(f"{r['thesis_gain']:.2f}" for r in g),
                         "driven by": _DRIVERS["gain"]})
    for r in result.crlb_rows:
        if r["cells"] == 4:
            rows.append({"number": f"static median error / CRLB, 4 cells, {r['channel']}",
                         "ours": r["median_error_over_crlb"], "thesis": "not in the thesis",
                         "driven by": _DRIVERS["crlb"]})
    return rows
