"""Synthetic urban drive-test campaigns, modelled on the thesis's Kista campaign (Sec. 5.2, [N-31]).

A car drives for 18 minutes along a street-like route through a small network of three sites
(inter-site distances 350-600 m, not equilateral, thesis Sec. 5.2) and reports every second:

* ``tof``  to the serving station s (the geometrically nearest one, [A-26]):
  ``z = 2 r_s + e_dl,s + e_ul,s``                                          (eq. 5.2a, 2.5)
* ``toa``  to every station i: ``z = r_i + e_dl,i``                        (eq. 2.3)
* ``tdoa`` of every neighbour j against the serving one:
  ``z = r_j - r_s + e_dl,j - e_dl,s``                                      (eq. 5.2b, 2.4)

all in metres, each with an SNR.  The *same* downlink error ``e_dl,i`` of a link enters its TOA,
the TOF and every TDOA that uses it, exactly as eq. 5.2 says, so the TDOAs of one report are
correlated through the serving link (eq. 2.4).

Error generator (the three sources of TOA error of Sec. 1.2; [N-32]), per link i and epoch t:

1. a latent propagation state ``c in {los, multipath, nlos}`` drawn independently per (t, i),
   shared by the downlink and the uplink of the link (same path, both directions):

   * ``P(nlos) = p_i(theta_t)``: the largest of a distance law
     ``p_near + (p_far - p_near) * min(r_i / d_far, 1)`` and the probability of every configured
     blocked zone (:class:`NlosZone`, an axis-aligned rectangle that blocks some or all stations)
     that contains the device;
   * ``P(multipath) = (1 - p_i) * p_mp``;  ``P(los) = (1 - p_i) * (1 - p_mp)``.

2. the error of each direction (downlink and uplink have their own :class:`LinkErrorModel`),
   given the state:

   * los:        ``e ~ N(0, sigma_los^2)``                                     (measurement noise)
   * multipath:  ``e ~ N(mu_mp, sigma_mp^2)``, small positive bias            (close multipath)
   * nlos:       ``e = b + X + n``, ``X ~ Exponential(mean lambda)``, ``n ~ N(0, sigma_nlos^2)``:
     a shifted exponential convolved with Gaussian noise (the "convolution of a positive random
     variable's pdf with the LOS Gaussian" of thesis Sec. 1.1); mean ``b + lambda``, variance
     ``lambda^2 + sigma_nlos^2``.

The propagation states are independent over time *given the position*; the persistence of NLOS
along a blocked street comes from the position dependence of ``p_i``.  The default values
(:class:`CampaignConfig`) are chosen to resemble the thesis's Kista fits (Table 6.3: a near-zero
component with variance ~30 m^2 and an NLOS component around 15-25 m with variance 60-250 m^2);
they are **not from the thesis** [N-32].

SNR (per downlink, dB, reported with every row): ``SNR = EIRP - PL(d3) - X_sh - L_nlos [c=nlos] -
N0``, capped at ``snr_max_db``, with the 3GPP TR 36.942 urban macro path loss
``PL = 128.1 + 37.6 log10(d3 / 1 km)`` (d3 the 3-D distance with the antenna and UE heights) and
log-normal shadowing ``X_sh`` that is spatially correlated along the drive (Gudmundson AR(1) in
the travelled distance).  The SNR does not feed back into the ranging errors.

Randomness: one :class:`numpy.random.Generator` (PCG64) per independent stream, spawned from
``numpy.random.SeedSequence(seed)`` in a fixed order (drive, labels, downlink, uplink,
shadowing), each drawing a fixed number of values, so the same seed gives the same campaign
bit for bit, and the noise-free campaign (``noise_free=True``) has exactly the same drive.

Positions of the stations and of the device are quantised to ``position_decimals`` decimals
(1 mm by default) *before* the ranges are computed, so the ground truth written to the field log
is the exact truth of the simulated values.

This is a data simulator, not an inference core: it is NumPy (float64), with no JAX tracing.

Example:
    >>> camp = simulate_campaign(CampaignConfig(), seed=0)
    >>> camp.position.shape, camp.measurements.value_m.shape
    ((1080, 2), (6480,))
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from toapos.models.geometry import (
    distances,
    inter_site_distances,
    point_on_polyline,
    polyline_arclength,
    turn_angles_deg,
)

__all__ = [
    "LABELS",
    "LOS",
    "MULTIPATH",
    "NLOS",
    "Campaign",
    "CampaignConfig",
    "CampaignMeasurements",
    "DriveModel",
    "LinkErrorModel",
    "NlosZone",
    "SnrModel",
    "StationSpec",
    "nlos_probability",
    "simulate_campaign",
    "simulate_drive",
    "summary",
    "zone_mask",
]

#: Latent propagation-state codes and their names (``LABELS[code]``).
LOS, MULTIPATH, NLOS = 0, 1, 2
LABELS: tuple[str, ...] = ("los", "multipath", "nlos")

_KMH = 1.0 / 3.6  # km/h -> m/s


# ----------------------------------------------------------------------------------------------
# Configuration (frozen, hashable, serialisable with dataclasses.asdict)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StationSpec:
    """One site/antenna.

    Attributes:
        station: station id written to the field log (e.g. ``"S1"``).
        site: human-readable site name (fictitious).
        x_m, y_m: position in the local frame (east, north) [m].
        height_m: antenna height above ground [m] (only the SNR uses it; ranges are 2-D).
    """

    station: str
    site: str
    x_m: float
    y_m: float
    height_m: float = 30.0


@dataclass(frozen=True)
class NlosZone:
    """An axis-aligned rectangle in which the listed stations are blocked (NLOS likely).

    Attributes:
        name: label for reports and maps.
        x_min_m, x_max_m, y_min_m, y_max_m: the rectangle [m] (closed).
        probability: NLOS probability of a blocked link inside the zone.
        stations: ids of the blocked stations; empty means every station.
    """

    name: str
    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    probability: float
    stations: tuple[str, ...] = ()


@dataclass(frozen=True)
class LinkErrorModel:
    """One-way ranging error of one direction (downlink or uplink) of a link [m].

    Attributes:
        los_sd_m: sigma_los, sd of the zero-mean LOS Gaussian.
        multipath_mean_m: mu_mp, mean of the multipath Gaussian (small, positive).
        multipath_sd_m: sigma_mp, its sd.
        nlos_shift_m: b, the NLOS shift (minimum excess path before noise).
        nlos_scale_m: lambda, mean of the exponential NLOS excess.
        nlos_sd_m: sigma_nlos, sd of the Gaussian noise added to the NLOS excess.
    """

    los_sd_m: float = 4.0
    multipath_mean_m: float = 3.0
    multipath_sd_m: float = 6.0
    nlos_shift_m: float = 8.0
    nlos_scale_m: float = 15.0
    nlos_sd_m: float = 4.0

    def moments(self) -> dict[str, tuple[float, float]]:
        """``{label: (mean [m], variance [m^2])}`` of each component (closed form)."""
        return {
            "los": (0.0, self.los_sd_m**2),
            "multipath": (self.multipath_mean_m, self.multipath_sd_m**2),
            "nlos": (self.nlos_shift_m + self.nlos_scale_m,
                     self.nlos_scale_m**2 + self.nlos_sd_m**2),
        }


@dataclass(frozen=True)
class DriveModel:
    """Speed profile of the drive along the route.

    Each route segment gets a cruise speed; the car accelerates and brakes with bounded rates,
    slows down for turns, stops at some intersections (traffic lights) and slows down at random
    points (traffic, pedestrians).

    Attributes:
        cruise_speed_kmh: (low, high) of the uniform per-segment cruise speed [km/h].
        turn_speed_kmh: speed limit through a turn [km/h].
        turn_angle_deg: heading changes at least this large count as turns [deg].
        stop_probability: probability of a stop at each route vertex (intersection).
        stop_dwell_s: (low, high) of the uniform stop duration [s].
        slowdown_probability: probability of one slowdown point per segment.
        slowdown_speed_kmh: (low, high) of the uniform slowdown speed [km/h].
        accel_mps2: acceleration [m/s^2].
        decel_mps2: braking deceleration [m/s^2].
        substeps: integration steps per report period.
    """

    cruise_speed_kmh: tuple[float, float] = (25.0, 50.0)
    turn_speed_kmh: float = 15.0
    turn_angle_deg: float = 20.0
    stop_probability: float = 0.3
    stop_dwell_s: tuple[float, float] = (5.0, 35.0)
    slowdown_probability: float = 0.25
    slowdown_speed_kmh: tuple[float, float] = (5.0, 15.0)
    accel_mps2: float = 1.5
    decel_mps2: float = 2.0
    substeps: int = 10


@dataclass(frozen=True)
class SnrModel:
    """Downlink SNR: ``EIRP - PL(d3) - shadowing - L_nlos [nlos] - noise floor``, capped [dB].

    Attributes:
        eirp_dbm: effective radiated power towards the street [dBm] (46 dBm transmit power
            plus antenna gain minus cable, in-car and body losses).
        noise_floor_dbm: thermal noise in the measurement bandwidth plus receiver noise figure
            (-174 dBm/Hz + 10 log10(9 MHz) + 9 dB) [dBm].
        pathloss_intercept_db, pathloss_slope_db: ``PL = A + B log10(d3 / 1 km)`` (3GPP TR
            36.942 urban macro, 2 GHz).
        shadowing_sd_db: sd of the log-normal shadowing [dB].
        shadowing_decorrelation_m: Gudmundson decorrelation distance [m].
        nlos_excess_loss_db: extra loss of an NLOS link [dB].
        snr_max_db: the receiver reports at most this SNR [dB].
        ue_height_m: device (antenna) height [m].
    """

    eirp_dbm: float = 40.0
    noise_floor_dbm: float = -95.5
    pathloss_intercept_db: float = 128.1
    pathloss_slope_db: float = 37.6
    shadowing_sd_db: float = 8.0
    shadowing_decorrelation_m: float = 50.0
    nlos_excess_loss_db: float = 10.0
    snr_max_db: float = 40.0
    ue_height_m: float = 1.5


#: Three sites with ISDs of 504, 542 and 472 m (not equilateral).  Site names are fictitious.
DEFAULT_STATIONS: tuple[StationSpec, ...] = (
    StationSpec("S1", "Electrum", 120.0, 60.0, 32.0),
    StationSpec("S2", "Kistagangen", 610.0, 180.0, 28.0),
    StationSpec("S3", "Science Tower", 330.0, 560.0, 35.0),
)

#: A closed 4.3 km loop on a street grid (avenues x = 0, 250, 400, 550, 750 m; streets
#: y = 0, 200, 300, 450, 650 m; one diagonal street from (400, 200) to (250, 0)).  It passes
#: the thesis's problem area x in [500, 600], y in [400, 500] twice per lap.  Collinear vertices
#: are intersections the car drives straight through (possible stops).
DEFAULT_ROUTE: tuple[tuple[float, float], ...] = (
    (0.0, 0.0), (250.0, 0.0), (550.0, 0.0), (750.0, 0.0), (750.0, 200.0), (550.0, 200.0),
    (550.0, 300.0), (550.0, 450.0), (750.0, 450.0), (750.0, 650.0), (550.0, 650.0),
    (550.0, 450.0), (400.0, 450.0), (250.0, 450.0), (250.0, 650.0), (0.0, 650.0),
    (0.0, 450.0), (0.0, 300.0), (250.0, 300.0), (400.0, 300.0), (400.0, 200.0), (250.0, 0.0),
    (0.0, 0.0),
)

#: Blocked zones: the thesis's problem area (every station) and three street stretches that are
#: shadowed for one station each by buildings.
DEFAULT_ZONES: tuple[NlosZone, ...] = (
    NlosZone("problem area", 500.0, 600.0, 400.0, 500.0, 0.9),
    NlosZone("west avenue, shadowed from S1", -30.0, 30.0, 380.0, 680.0, 0.8, ("S1",)),
    NlosZone("north street, shadowed from S2", 520.0, 780.0, 620.0, 680.0, 0.75, ("S2",)),
    NlosZone("south-east street, shadowed from S3", 480.0, 780.0, -30.0, 30.0, 0.7, ("S3",)),
)


@dataclass(frozen=True)
class CampaignConfig:
    """Every parameter of a synthetic campaign (no default is from the thesis: [N-31, N-32, N-33]).

    Attributes:
        stations: the sites (ids must be unique).
        route: closed-loop waypoints ``((x, y), ...)`` [m] the car drives, lap after lap.
        duration_s: length of the drive [s] (18 min, thesis Sec. 5.2).
        report_period_s: time between reports [s].
        drive: the speed profile.
        downlink, uplink: per-direction error models (the uplink only enters the TOF).
        multipath_probability: p_mp, P(multipath | not NLOS).
        nlos_probability_near, nlos_probability_far, nlos_far_distance_m: the distance law
            ``p_near + (p_far - p_near) min(r / d_far, 1)`` of the NLOS probability outside zones.
        zones: blocked zones (the largest applicable probability wins).
        snr: the SNR model.
        position_decimals: truth and station coordinates are rounded to this many decimals [m].
        noise_free: every link LOS and every error exactly zero (for tests of the error path).
    """

    stations: tuple[StationSpec, ...] = DEFAULT_STATIONS
    route: tuple[tuple[float, float], ...] = DEFAULT_ROUTE
    duration_s: float = 1080.0
    report_period_s: float = 1.0
    drive: DriveModel = field(default_factory=DriveModel)
    downlink: LinkErrorModel = field(default_factory=LinkErrorModel)
    uplink: LinkErrorModel = field(
        default_factory=lambda: LinkErrorModel(los_sd_m=5.0, multipath_sd_m=7.0)
    )
    multipath_probability: float = 0.25
    nlos_probability_near: float = 0.03
    nlos_probability_far: float = 0.40
    nlos_far_distance_m: float = 800.0
    zones: tuple[NlosZone, ...] = DEFAULT_ZONES
    snr: SnrModel = field(default_factory=SnrModel)
    position_decimals: int = 3
    noise_free: bool = False

    def __post_init__(self):
        ids = [s.station for s in self.stations]
        if len(ids) < 2:
            raise ValueError("a campaign needs at least 2 stations")
        if len(set(ids)) != len(ids) or any(not i for i in ids):
            raise ValueError(f"station ids must be unique and non-empty, got {ids}")
        if len(self.route) < 2:
            raise ValueError("the route needs at least 2 waypoints")
        route = np.asarray(self.route, dtype=float)
        if route.shape[1:] != (2,) or np.any(np.linalg.norm(np.diff(route, axis=0), axis=1) == 0):
            raise ValueError("route waypoints must be (x, y) pairs, consecutive ones distinct")
        if not np.allclose(route[0], route[-1]):
            raise ValueError("the route must be a closed loop (last waypoint = first)")
        if not (self.duration_s > 0 and self.report_period_s > 0):
            raise ValueError("duration_s and report_period_s must be positive")
        steps = self.duration_s / self.report_period_s
        if abs(steps - round(steps)) > 1e-9 * max(steps, 1.0):
            raise ValueError("duration_s must be a whole number of report periods")
        probs = [self.multipath_probability, self.nlos_probability_near,
                 self.nlos_probability_far, self.drive.stop_probability,
                 self.drive.slowdown_probability] + [z.probability for z in self.zones]
        if any(not 0.0 <= p <= 1.0 for p in probs):
            raise ValueError("every probability must lie in [0, 1]")
        for z in self.zones:
            if z.x_min_m > z.x_max_m or z.y_min_m > z.y_max_m:
                raise ValueError(f"zone '{z.name}': min bound exceeds max bound")
            unknown = set(z.stations) - set(ids)
            if unknown:
                raise ValueError(f"zone '{z.name}' blocks unknown stations {sorted(unknown)}")
        for name in ("downlink", "uplink"):
            m = getattr(self, name)
            if min(m.los_sd_m, m.multipath_sd_m, m.nlos_sd_m, m.nlos_scale_m) < 0:
                raise ValueError(f"{name}: standard deviations and scales must be >= 0")
        d = self.drive
        if not (0 < d.cruise_speed_kmh[0] <= d.cruise_speed_kmh[1]) or d.turn_speed_kmh <= 0:
            raise ValueError("speeds must be positive and ranges ordered (low <= high)")
        if d.accel_mps2 <= 0 or d.decel_mps2 <= 0 or d.substeps < 1:
            raise ValueError("accel_mps2, decel_mps2 must be > 0 and substeps >= 1")
        if self.nlos_far_distance_m <= 0 or self.snr.shadowing_decorrelation_m <= 0:
            raise ValueError("nlos_far_distance_m and shadowing_decorrelation_m must be > 0")

    @property
    def num_epochs(self) -> int:
        """Number of reports, ``duration_s / report_period_s``."""
        return int(round(self.duration_s / self.report_period_s))

    def to_dict(self) -> dict[str, Any]:
        """Every parameter as plain JSON-able Python (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CampaignConfig:
        """Inverse of :meth:`to_dict` (e.g. from a campaign's meta.json)."""
        d = dict(d)
        d["stations"] = tuple(StationSpec(**s) for s in d["stations"])
        d["route"] = tuple(tuple(float(c) for c in p) for p in d["route"])
        d["zones"] = tuple(
            NlosZone(**{**z, "stations": tuple(z.get("stations", ()))}) for z in d["zones"]
        )
        drive = dict(d["drive"])
        for k in ("cruise_speed_kmh", "stop_dwell_s", "slowdown_speed_kmh"):
            drive[k] = tuple(drive[k])
        d["drive"] = DriveModel(**drive)
        d["downlink"] = LinkErrorModel(**d["downlink"])
        d["uplink"] = LinkErrorModel(**d["uplink"])
        d["snr"] = SnrModel(**d["snr"])
        return cls(**d)


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------


class CampaignMeasurements(NamedTuple):
    """The flat measurement rows of a campaign, ``num_measurements`` = M.

    Per epoch, in this order: the TOF to the serving station, the TOA of every station (station
    order), the TDOA of every neighbour against the serving station (station order).

    Attributes:
        epoch: ``(M,)`` epoch index.
        time_s: ``(M,)`` report time [s].
        kind: ``(M,)`` ``"tof" | "toa" | "tdoa"``.
        station: ``(M,)`` index of the measured station (TDOA: neighbour j).
        ref_station: ``(M,)`` index of the reference station (TDOA: serving), -1 otherwise.
        value_m: ``(M,)`` measured value [m] (toa r, tof 2r, tdoa r_j - r_s, plus errors).
        true_value_m: ``(M,)`` the noise-free value [m].
        error_m: ``(M,)`` ``value_m - true_value_m`` [m].
        label: ``(M,)`` component code of the row (:data:`LABELS`): that of its link for toa and
            tof, the worse (nlos > multipath > los) of its two links for tdoa.
        snr_db: ``(M,)`` SNR [dB]: the link's downlink SNR for toa and tof, the smaller of the two
            links' SNRs for tdoa.
    """

    epoch: np.ndarray
    time_s: np.ndarray
    kind: np.ndarray
    station: np.ndarray
    ref_station: np.ndarray
    value_m: np.ndarray
    true_value_m: np.ndarray
    error_m: np.ndarray
    label: np.ndarray
    snr_db: np.ndarray


@dataclass(frozen=True, eq=False)
class Campaign:
    """A simulated campaign: the truth, the latent labels, the errors and the measurement rows.

    T = number of epochs, S = number of stations.

    Attributes:
        config: the generating parameters.
        seed: the seed.
        station_ids: ``(S,)`` ids; site_names: ``(S,)``.
        station_xy: ``(S, 2)`` [m]; station_height_m: ``(S,)`` [m].
        time_s: ``(T,)`` [s].
        position: ``(T, 2)`` true device position [m] (quantised, see the module docstring).
        velocity: ``(T, 2)`` true velocity [m/s].
        travelled_m: ``(T,)`` distance driven since the start [m].
        serving: ``(T,)`` index of the serving (nearest) station.
        ranges: ``(T, S)`` true ranges r_i [m].
        nlos_probability: ``(T, S)`` P(nlos) of each link.
        in_zone: ``(T, S)`` True where a blocked zone applies to the link.
        link_label: ``(T, S)`` latent state code of each link (:data:`LABELS`).
        error_dl, error_ul: ``(T, S)`` one-way downlink / uplink errors [m].
        snr_db: ``(T, S)`` downlink SNR [dB].
        shadowing_db: ``(T, S)`` the shadowing term [dB].
        measurements: the flat rows (:class:`CampaignMeasurements`).
    """

    config: CampaignConfig
    seed: int
    station_ids: tuple[str, ...]
    site_names: tuple[str, ...]
    station_xy: np.ndarray
    station_height_m: np.ndarray
    time_s: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    travelled_m: np.ndarray
    serving: np.ndarray
    ranges: np.ndarray
    nlos_probability: np.ndarray
    in_zone: np.ndarray
    link_label: np.ndarray
    error_dl: np.ndarray
    error_ul: np.ndarray
    snr_db: np.ndarray
    shadowing_db: np.ndarray
    measurements: CampaignMeasurements

    @property
    def speed_mps(self) -> np.ndarray:
        """``(T,)`` true speed [m/s]."""
        return np.linalg.norm(self.velocity, axis=-1)


# ----------------------------------------------------------------------------------------------
# The drive
# ----------------------------------------------------------------------------------------------


def simulate_drive(
    rng: np.random.Generator,
    route: np.ndarray,
    drive: DriveModel,
    num_epochs: int,
    period_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drive the closed ``route`` lap after lap with the speed profile of ``drive``.

    Kinematics: the speed at arc length s is bounded by the segment's cruise speed, by
    ``v + a_acc dt`` and by the braking curves ``sqrt(v_k^2 + 2 a_dec (s_k - s))`` of the next
    speed-limit points k (turns, stops, slowdowns, slower next segments); the position advances
    by the trapezoid rule.  At a stop point the car halts for its dwell time.

    Args:
        rng: the drive's generator (draws a fixed number of values per route vertex/segment).
        route: ``(num_vertices, 2)`` closed loop [m].
        drive: the speed profile.
        num_epochs: number of reports T.
        period_s: report period [s].

    Returns:
        arc length ``(T,)`` [m], position ``(T, 2)`` [m], velocity ``(T, 2)`` [m/s], sampled at
        ``t_k = k * period_s``, starting at rest at the first waypoint.
    """
    route = np.asarray(route, dtype=float)
    lap = polyline_arclength(route)[-1]
    vmax = drive.cruise_speed_kmh[1] * _KMH
    laps = int(math.ceil(num_epochs * period_s * vmax / lap)) + 1
    vertices = np.concatenate([route] + [route[1:]] * (laps - 1))
    cum = polyline_arclength(vertices)
    num_seg = len(vertices) - 1

    # Random speed profile: fixed number of draws per segment / vertex.
    lo, hi = drive.cruise_speed_kmh
    cruise = rng.uniform(lo, hi, num_seg) * _KMH
    stop_u = rng.uniform(size=num_seg)
    dwell = rng.uniform(*drive.stop_dwell_s, num_seg)
    slow_u = rng.uniform(size=num_seg)
    slow_frac = rng.uniform(0.2, 0.8, num_seg)
    slow_v = rng.uniform(*drive.slowdown_speed_kmh, num_seg) * _KMH

    angles = turn_angles_deg(vertices)
    pts_s, pts_v, pts_dwell = [], [], []
    for k in range(1, num_seg + 1):  # vertex k ends segment k-1
        v_lim = cruise[k] if k < num_seg else 0.0
        if angles[k] >= drive.turn_angle_deg:
            v_lim = min(v_lim, drive.turn_speed_kmh * _KMH)
        stop = stop_u[k - 1] < drive.stop_probability
        pts_s.append(cum[k])
        pts_v.append(0.0 if stop else v_lim)
        pts_dwell.append(dwell[k - 1] if stop else 0.0)
    for m in range(num_seg):
        if slow_u[m] < drive.slowdown_probability:
            pts_s.append(cum[m] + slow_frac[m] * (cum[m + 1] - cum[m]))
            pts_v.append(min(slow_v[m], cruise[m]))
            pts_dwell.append(0.0)
    order = np.argsort(pts_s, kind="stable")
    pts_s = np.asarray(pts_s)[order]
    pts_v = np.asarray(pts_v)[order]
    pts_dwell = np.asarray(pts_dwell)[order]

    dt = period_s / drive.substeps
    a_acc, a_dec = drive.accel_mps2, drive.decel_mps2
    s_rec = np.empty(num_epochs)
    v_rec = np.empty(num_epochs)
    s = v = dwell_left = 0.0
    nxt = 0  # first limit point ahead (pts_s[nxt] > s, or a stop not yet served)
    seg = 0
    lookahead = 8
    snap = 1e-3  # [m] a stop point this close counts as reached
    for step in range(num_epochs * drive.substeps):
        if step % drive.substeps == 0:
            s_rec[step // drive.substeps] = s
            v_rec[step // drive.substeps] = v
        if dwell_left > 0.0:
            dwell_left -= dt
            continue
        while seg < num_seg - 1 and cum[seg + 1] <= s:
            seg += 1
        ahead = slice(nxt, nxt + lookahead)
        v_allow = cruise[seg]
        if nxt < len(pts_s):
            brake = np.sqrt(pts_v[ahead] ** 2 + 2.0 * a_dec * np.maximum(pts_s[ahead] - s, 0.0))
            v_allow = min(v_allow, float(brake.min()))
        v_new = max(0.0, min(v + a_acc * dt, v_allow))
        ds = 0.5 * (v + v_new) * dt
        if nxt < len(pts_s) and pts_v[nxt] == 0.0 and s + ds >= pts_s[nxt] - snap:
            s, v = float(pts_s[nxt]), 0.0
            dwell_left = float(pts_dwell[nxt]) if pts_dwell[nxt] > 0 else 0.0
            nxt += 1
            continue
        s, v = s + ds, v_new
        while nxt < len(pts_s) and pts_s[nxt] <= s:
            nxt += 1
    pos, tangent = point_on_polyline(vertices, cum, s_rec)
    return s_rec, pos, v_rec[:, None] * tangent


# ----------------------------------------------------------------------------------------------
# Propagation states and errors
# ----------------------------------------------------------------------------------------------


def zone_mask(config: CampaignConfig, positions: np.ndarray) -> np.ndarray:
    """Which zones block which link at which position.

    Args:
        config: the campaign configuration.
        positions: ``(T, 2)`` [m].

    Returns:
        ``(T, S, Z)`` booleans: position t inside zone z and zone z blocks station s.
    """
    p = np.asarray(positions, dtype=float)
    ids = [s.station for s in config.stations]
    out = np.zeros((len(p), len(ids), len(config.zones)), dtype=bool)
    for z, zone in enumerate(config.zones):
        inside = ((p[:, 0] >= zone.x_min_m) & (p[:, 0] <= zone.x_max_m)
                  & (p[:, 1] >= zone.y_min_m) & (p[:, 1] <= zone.y_max_m))
        for s, sid in enumerate(ids):
            if not zone.stations or sid in zone.stations:
                out[:, s, z] = inside
    return out


def nlos_probability(
    config: CampaignConfig, positions: np.ndarray, ranges: np.ndarray
) -> np.ndarray:
    """NLOS probability of every link: max of the distance law and the applicable zones.

    ``p = max(p_near + (p_far - p_near) min(r / d_far, 1), max_{z applies} p_z)``.

    Args:
        config: the campaign configuration.
        positions: ``(T, 2)`` [m].
        ranges: ``(T, S)`` [m].

    Returns:
        ``(T, S)`` probabilities in [0, 1].
    """
    frac = np.minimum(np.asarray(ranges, dtype=float) / config.nlos_far_distance_m, 1.0)
    p = config.nlos_probability_near + (
        config.nlos_probability_far - config.nlos_probability_near) * frac
    if config.zones:
        mask = zone_mask(config, positions)
        pz = np.array([z.probability for z in config.zones])
        p = np.maximum(p, np.max(np.where(mask, pz, 0.0), axis=-1))
    return p


def _draw_labels(rng: np.random.Generator, p_nlos: np.ndarray, p_mp: float) -> np.ndarray:
    """Latent state per link: nlos w.p. p, else multipath w.p. p_mp, else los (one uniform each)."""
    u = rng.uniform(size=p_nlos.shape)
    return np.where(u < p_nlos, NLOS,
                    np.where(u < p_nlos + (1.0 - p_nlos) * p_mp, MULTIPATH, LOS)).astype(np.int8)


def _draw_errors(rng: np.random.Generator, model: LinkErrorModel, labels: np.ndarray) -> np.ndarray:
    """One-way errors given the states; every component is drawn for every link (fixed streams)."""
    shape = labels.shape
    z_los = rng.standard_normal(shape)
    z_mp = rng.standard_normal(shape)
    x_exp = rng.standard_exponential(shape)
    z_nlos = rng.standard_normal(shape)
    e_los = model.los_sd_m * z_los
    e_mp = model.multipath_mean_m + model.multipath_sd_m * z_mp
    e_nlos = model.nlos_shift_m + model.nlos_scale_m * x_exp + model.nlos_sd_m * z_nlos
    return np.where(labels == NLOS, e_nlos, np.where(labels == MULTIPATH, e_mp, e_los))


def _shadowing(
    rng: np.random.Generator, travelled: np.ndarray, num_stations: int, snr: SnrModel
) -> np.ndarray:
    """Gudmundson shadowing: AR(1) in travelled distance, ``rho = exp(-ds / d_corr)`` [dB]."""
    w = rng.standard_normal((len(travelled), num_stations))
    out = np.empty_like(w)
    out[0] = w[0]
    rho = np.exp(-np.diff(travelled) / snr.shadowing_decorrelation_m)
    for t in range(1, len(travelled)):
        out[t] = rho[t - 1] * out[t - 1] + math.sqrt(1.0 - rho[t - 1] ** 2) * w[t]
    return snr.shadowing_sd_db * out


def _quantise(x: np.ndarray, decimals: int) -> np.ndarray:
    """Round through the decimal string, so that writing and reading back gives the same float."""
    x = np.asarray(x, dtype=float)
    return np.array([float(f"{v:.{decimals}f}") for v in x.ravel()]).reshape(x.shape)


def simulate_campaign(config: CampaignConfig, seed: int) -> Campaign:
    """Simulate a drive-test campaign (module docstring: drive, error generator, SNR).

    Args:
        config: every generating parameter.
        seed: integer seed; the same (config, seed) gives the same campaign bit for bit.

    Returns:
        the :class:`Campaign`.
    """
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    rng_drive, rng_label, rng_dl, rng_ul, rng_shadow = (
        np.random.Generator(np.random.PCG64(s)) for s in np.random.SeedSequence(seed).spawn(5)
    )
    T = config.num_epochs
    S = len(config.stations)
    dec = config.position_decimals
    station_xy = _quantise([[s.x_m, s.y_m] for s in config.stations], dec)
    heights = np.array([s.height_m for s in config.stations], dtype=float)
    time_s = np.arange(T) * config.report_period_s

    travelled, position, velocity = simulate_drive(
        rng_drive, np.asarray(config.route), config.drive, T, config.report_period_s)
    position = _quantise(position, dec)
    ranges = distances(position, station_xy)
    serving = np.argmin(ranges, axis=1)

    p_nlos = nlos_probability(config, position, ranges)
    in_zone = zone_mask(config, position).any(axis=-1)
    labels = _draw_labels(rng_label, p_nlos, config.multipath_probability)
    e_dl = _draw_errors(rng_dl, config.downlink, labels)
    e_ul = _draw_errors(rng_ul, config.uplink, labels)
    if config.noise_free:
        labels = np.zeros_like(labels)
        e_dl = np.zeros_like(e_dl)
        e_ul = np.zeros_like(e_ul)

    snr_cfg = config.snr
    d3 = np.sqrt(ranges**2 + (heights[None, :] - snr_cfg.ue_height_m) ** 2)
    pathloss = snr_cfg.pathloss_intercept_db + snr_cfg.pathloss_slope_db * np.log10(d3 / 1000.0)
    shadow = _shadowing(rng_shadow, travelled, S, snr_cfg)
    snr_db = np.minimum(
        snr_cfg.eirp_dbm - pathloss - shadow - snr_cfg.nlos_excess_loss_db * (labels == NLOS)
        - snr_cfg.noise_floor_dbm,
        snr_cfg.snr_max_db,
    )

    measurements = _measurement_rows(time_s, serving, ranges, labels, e_dl, e_ul, snr_db)
    return Campaign(
        config=config,
        seed=seed,
        station_ids=tuple(s.station for s in config.stations),
        site_names=tuple(s.site for s in config.stations),
        station_xy=station_xy,
        station_height_m=heights,
        time_s=time_s,
        position=position,
        velocity=velocity,
        travelled_m=travelled,
        serving=serving,
        ranges=ranges,
        nlos_probability=p_nlos,
        in_zone=in_zone,
        link_label=labels,
        error_dl=e_dl,
        error_ul=e_ul,
        snr_db=snr_db,
        shadowing_db=shadow,
        measurements=measurements,
    )


def _measurement_rows(time_s, serving, ranges, labels, e_dl, e_ul, snr_db) -> CampaignMeasurements:
    """Build the flat rows of eqs. 2.3, 5.2a, 5.2b from the per-link truth and errors."""
    T, S = ranges.shape
    t_idx = np.arange(T)
    per_epoch = 1 + S + (S - 1)
    # Row templates per epoch: (kind, station, ref) with station/ref as functions of serving.
    kinds = np.array(["tof"] + ["toa"] * S + ["tdoa"] * (S - 1), dtype=object)
    station = np.empty((T, per_epoch), dtype=np.int64)
    ref = np.full((T, per_epoch), -1, dtype=np.int64)
    station[:, 0] = serving
    station[:, 1:1 + S] = np.arange(S)[None, :]
    # neighbours of each epoch in station order
    others = np.array([[j for j in range(S) if j != s] for s in range(S)], dtype=np.int64)
    station[:, 1 + S:] = others[serving]
    ref[:, 1 + S:] = serving[:, None]

    r = ranges[t_idx[:, None], station]
    r_ref = ranges[t_idx[:, None], np.maximum(ref, 0)]
    dl = e_dl[t_idx[:, None], station]
    dl_ref = e_dl[t_idx[:, None], np.maximum(ref, 0)]
    ul = e_ul[t_idx[:, None], station]
    lab = labels[t_idx[:, None], station]
    lab_ref = labels[t_idx[:, None], np.maximum(ref, 0)]
    snr = snr_db[t_idx[:, None], station]
    snr_ref = snr_db[t_idx[:, None], np.maximum(ref, 0)]

    true_value = np.empty((T, per_epoch))
    error = np.empty((T, per_epoch))
    true_value[:, 0] = 2.0 * r[:, 0]                       # eq. 5.2a
    error[:, 0] = dl[:, 0] + ul[:, 0]
    true_value[:, 1:1 + S] = r[:, 1:1 + S]                 # eq. 2.3
    error[:, 1:1 + S] = dl[:, 1:1 + S]
    true_value[:, 1 + S:] = r[:, 1 + S:] - r_ref[:, 1 + S:]  # eq. 5.2b
    error[:, 1 + S:] = dl[:, 1 + S:] - dl_ref[:, 1 + S:]
    label = lab.copy()
    label[:, 1 + S:] = np.maximum(lab[:, 1 + S:], lab_ref[:, 1 + S:])
    snr_row = snr.copy()
    snr_row[:, 1 + S:] = np.minimum(snr[:, 1 + S:], snr_ref[:, 1 + S:])

    return CampaignMeasurements(
        epoch=np.repeat(t_idx, per_epoch),
        time_s=np.repeat(time_s, per_epoch),
        kind=np.tile(kinds, T),
        station=station.ravel(),
        ref_station=ref.ravel(),
        value_m=(true_value + error).ravel(),
        true_value_m=true_value.ravel(),
        error_m=error.ravel(),
        label=label.ravel().astype(np.int8),
        snr_db=snr_row.ravel(),
    )


def summary(campaign: Campaign) -> dict[str, Any]:
    """Plain-number summary of a campaign (for meta.json and reports)."""
    m = campaign.measurements
    speed_kmh = campaign.speed_mps * 3.6
    counts = {name: int(np.sum(campaign.link_label == code)) for code, name in enumerate(LABELS)}
    return {
        "num_epochs": int(len(campaign.time_s)),
        "num_measurements": int(len(m.value_m)),
        "num_stations": len(campaign.station_ids),
        "inter_site_distances_m": [round(float(d), 3)
                                   for d in inter_site_distances(campaign.station_xy)],
        "distance_driven_m": round(float(campaign.travelled_m[-1]), 3),
        "mean_speed_kmh": round(float(speed_kmh.mean()), 3),
        "max_speed_kmh": round(float(speed_kmh.max()), 3),
        "stopped_share": round(float(np.mean(speed_kmh < 0.5)), 4),
        "link_label_counts": counts,
        "serving_counts": {sid: int(np.sum(campaign.serving == i))
                           for i, sid in enumerate(campaign.station_ids)},
    }
