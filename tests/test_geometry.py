"""Geometry helpers: polylines, distances, nearest station, hex sites (brute-force oracles)."""

import itertools
import math

import numpy as np
import pytest

from toapos.models.geometry import (
    distances,
    hex_sites,
    inter_site_distances,
    nearest_station,
    point_on_polyline,
    polyline_arclength,
    turn_angles_deg,
)

SQUARE = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0], [0.0, 50.0], [0.0, 0.0]])


def test_polyline_arclength_of_a_rectangle():
    np.testing.assert_allclose(polyline_arclength(SQUARE), [0, 100, 150, 250, 300])


def test_polyline_rejects_bad_shapes():
    with pytest.raises(ValueError, match="num_vertices"):
        polyline_arclength(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="num_vertices"):
        polyline_arclength(np.zeros((3, 3)))


def test_point_on_polyline_matches_hand_values():
    cum = polyline_arclength(SQUARE)
    pos, tan = point_on_polyline(SQUARE, cum, np.array([0.0, 50.0, 100.0, 125.0, 300.0, 400.0]))
    np.testing.assert_allclose(pos, [[0, 0], [50, 0], [100, 0], [100, 25], [0, 0], [0, 0]])
    # a vertex takes the tangent of the segment starting there; the end keeps the last one
    np.testing.assert_allclose(tan, [[1, 0], [1, 0], [0, 1], [0, 1], [0, -1], [0, -1]])


def test_point_on_polyline_is_on_a_segment_at_the_right_distance(rng):
    verts = np.cumsum(rng.uniform(-50, 50, size=(8, 2)), axis=0)
    cum = polyline_arclength(verts)
    s = rng.uniform(0, cum[-1], size=200)
    pos, tan = point_on_polyline(verts, cum, s)
    np.testing.assert_allclose(np.linalg.norm(tan, axis=1), 1.0)
    for p, si in zip(pos, s, strict=True):
        k = np.searchsorted(cum, si, side="right") - 1
        # brute force: distance along segment k from its start
        np.testing.assert_allclose(np.linalg.norm(p - verts[k]), si - cum[k], atol=1e-9)


def test_turn_angles_of_a_rectangle_and_a_straight_line():
    np.testing.assert_allclose(turn_angles_deg(SQUARE), [0, 90, 90, 90, 0])
    line = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    np.testing.assert_allclose(turn_angles_deg(line), [0, 0, 0], atol=1e-12)
    zig = np.array([[0.0, 0.0], [1.0, 0.0], [1.0 + math.cos(math.radians(150)),
                                             math.sin(math.radians(150))]])
    np.testing.assert_allclose(turn_angles_deg(zig)[1], 150.0)


def test_distances_and_nearest_station_against_brute_force(rng):
    stations = rng.uniform(-500, 500, size=(5, 2))
    pos = rng.uniform(-800, 800, size=(50, 2))
    d = distances(pos, stations)
    for t, s in itertools.product(range(50), range(5)):
        assert d[t, s] == pytest.approx(math.hypot(*(pos[t] - stations[s])))
    near = nearest_station(pos, stations)
    assert all(near[t] == min(range(5), key=lambda s: d[t, s]) for t in range(50))


def test_inter_site_distances_order():
    st = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    np.testing.assert_allclose(inter_site_distances(st), [3.0, 4.0, 5.0])


def test_hex_sites_ring_counts_and_spacing():
    assert hex_sites(0, 500.0).shape == (1, 2)
    ring1 = hex_sites(1, 500.0)
    assert ring1.shape == (7, 2)
    np.testing.assert_allclose(np.linalg.norm(ring1[1:], axis=1), 500.0)
    assert hex_sites(2, 1500.0).shape == (19, 2)
    d = inter_site_distances(hex_sites(2, 1500.0))
    assert d.min() == pytest.approx(1500.0)
