"""Stations, hexagonal networks and trajectories (thesis Sec. 4.3.1, 5.1.1, 5.2.1).

Coordinates are a local metric frame (east, north) in metres; positions are ``(..., 2)`` arrays.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "distances",
    "hex_sites",
    "inter_site_distances",
    "nearest_station",
    "point_on_polyline",
    "polyline_arclength",
    "rhombic_sites",
    "turn_angles_deg",
    "wrapped_images",
]


def hex_sites(num_rings: int, isd: float) -> np.ndarray:
    """Site positions of a hexagonal grid with ``num_rings`` rings around a centre site.

    Args:
        num_rings: 0 gives 1 site, 1 gives 7, 2 gives 19.
        isd: inter-site distance [m].

    Returns:
        ``(num_stations, 2)`` positions [m], the centre first, then ring by ring
        counter-clockwise starting on the positive x axis.
    """
    a1 = np.array([1.0, 0.0]) * isd
    a2 = np.array([0.5, np.sqrt(3.0) / 2.0]) * isd
    sites = [np.zeros(2)]
    directions = [a1, a2, a2 - a1, -a1, -a2, a1 - a2]
    for ring in range(1, num_rings + 1):
        p = ring * a1
        for side in range(6):
            step = directions[(side + 2) % 6]
            for _ in range(ring):
                sites.append(p.copy())
                p = p + step
    return np.asarray(sites)


# ----------------------------------------------------------------------------------------------
# Polylines (street-like paths) and station geometry, used by the campaign simulator.
# ----------------------------------------------------------------------------------------------


def polyline_arclength(vertices: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each vertex of a polyline.

    Args:
        vertices: ``(num_vertices, 2)`` positions [m].

    Returns:
        ``(num_vertices,)`` arc length [m] from the first vertex (0 first, non-decreasing).
    """
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 2:
        raise ValueError(f"expected vertices of shape (num_vertices >= 2, 2), got {v.shape}")
    seg = np.linalg.norm(np.diff(v, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def point_on_polyline(
    vertices: np.ndarray, arclength: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Position and unit tangent at arc length ``s`` along a polyline.

    A point exactly on a vertex takes the tangent of the segment that starts there; ``s`` is
    clipped to ``[0, total length]``.  Zero-length segments are allowed (their tangent is the
    one of the next non-degenerate segment side that contains ``s``).

    Args:
        vertices: ``(num_vertices, 2)`` [m].
        arclength: ``(num_vertices,)`` from :func:`polyline_arclength`.
        s: ``(...)`` arc lengths [m].

    Returns:
        positions ``(..., 2)`` [m] and unit tangents ``(..., 2)``.
    """
    v = np.asarray(vertices, dtype=float)
    cum = np.asarray(arclength, dtype=float)
    s = np.clip(np.asarray(s, dtype=float), 0.0, cum[-1])
    seg = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2)
    d = v[seg + 1] - v[seg]
    length = cum[seg + 1] - cum[seg]
    safe = np.where(length > 0, length, 1.0)
    frac = np.where(length > 0, (s - cum[seg]) / safe, 0.0)
    pos = v[seg] + frac[..., None] * d
    tangent = d / safe[..., None]
    return pos, tangent


def turn_angles_deg(vertices: np.ndarray) -> np.ndarray:
    """Absolute heading change at every vertex of a polyline [deg], 0 at both ends.

    Args:
        vertices: ``(num_vertices, 2)`` [m], consecutive vertices distinct.

    Returns:
        ``(num_vertices,)`` angles in ``[0, 180]`` degrees.
    """
    v = np.asarray(vertices, dtype=float)
    d = np.diff(v, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    change = np.angle(np.exp(1j * np.diff(heading)))
    out = np.zeros(len(v))
    out[1:-1] = np.degrees(np.abs(change))
    return out


def distances(positions: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """Horizontal distances between positions and stations.

    Args:
        positions: ``(..., 2)`` [m].
        stations: ``(num_stations, 2)`` [m].

    Returns:
        ``(..., num_stations)`` ranges r_s = ||theta - l_s|| [m] (thesis Ch. 2).
    """
    p = np.asarray(positions, dtype=float)[..., None, :]
    return np.linalg.norm(p - np.asarray(stations, dtype=float), axis=-1)


def inter_site_distances(stations: np.ndarray) -> np.ndarray:
    """Distances of all unordered station pairs, in ``itertools.combinations`` order.

    Args:
        stations: ``(num_stations, 2)`` [m].

    Returns:
        ``(num_stations * (num_stations - 1) / 2,)`` distances [m].
    """
    st = np.asarray(stations, dtype=float)
    i, j = np.triu_indices(len(st), k=1)
    return np.linalg.norm(st[i] - st[j], axis=1)


def nearest_station(positions: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """Index of the geometrically closest station (the serving-BS rule of Sec. 5.2.1).

    Ties go to the lower index.

    Args:
        positions: ``(..., 2)`` [m].
        stations: ``(num_stations, 2)`` [m].

    Returns:
        ``(...)`` integer station indices.
    """
    return np.argmin(distances(positions, stations), axis=-1)


def rhombic_sites(n: int, isd: float) -> tuple[np.ndarray, np.ndarray]:
    """An n x n rhombic patch of a hexagonal site grid and its torus wrap vectors ([N-18]).

    Sites are ``i a1 + j a2`` for ``i, j = 0..n-1`` with ``a1 = isd (1, 0)`` and
    ``a2 = isd (1/2, sqrt(3)/2)``; the radio-distance wrap-around identifies positions that differ
    by ``n a1`` or ``n a2`` [N-18: the thesis's 16-site arrangement is not given; 4 x 4 is the
    natural torus].

    Returns:
        ``(sites (n*n, 2), wrap (2, 2))`` [m]; rows of ``wrap`` are the two wrap vectors.
    """
    a1 = np.array([1.0, 0.0]) * isd
    a2 = np.array([0.5, np.sqrt(3.0) / 2.0]) * isd
    ij = np.array([(i, j) for j in range(n) for i in range(n)], dtype=float)
    return ij[:, :1] * a1 + ij[:, 1:] * a2, np.stack([n * a1, n * a2])


def wrapped_images(positions: np.ndarray, sites: np.ndarray, wrap: np.ndarray) -> np.ndarray:
    """The periodic image of every site nearest to each position (radio-distance wrap-around).

    Every site is treated as repeated at ``site + m w1 + n w2`` for all integers m, n; the image
    nearest to the device is the one it hears (Sec. 4.3.1, thesis ref. [106]).

    Args:
        positions: ``(..., 2)`` device positions [m] (anywhere in the plane).
        sites: ``(num_stations, 2)`` site positions [m].
        wrap: ``(2, 2)`` wrap vectors (rows) [m].

    Returns:
        ``(..., num_stations, 2)`` image positions [m]; ``||position - image||`` is the wrapped
        distance.
    """
    p = np.asarray(positions, dtype=float)[..., None, :]  # (..., 1, 2)
    d = p - np.asarray(sites, dtype=float)  # (..., S, 2) device minus site
    coef = d @ np.linalg.inv(wrap)  # lattice coordinates of d in the wrap basis
    base = np.round(coef)
    best = None
    best_dist = None
    for dm in (-1, 0, 1):
        for dn in (-1, 0, 1):
            shift = (base + np.array([dm, dn])) @ wrap  # (..., S, 2)
            dist = np.sum((d - shift) ** 2, axis=-1)
            if best is None:
                best, best_dist = shift, dist
            else:
                closer = dist < best_dist
                best = np.where(closer[..., None], shift, best)
                best_dist = np.where(closer, dist, best_dist)
    return np.asarray(sites, dtype=float) + best
