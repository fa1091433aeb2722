"""Stations, hexagonal networks and trajectories (SPEC.md 5.5, 6.1-6.2, 8.3).

Coordinates are a local metric frame (east, north) in metres; positions are ``(..., 2)`` arrays.
"""

from __future__ import annotations

import numpy as np

__all__ = ["hex_sites"]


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
