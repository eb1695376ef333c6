"""Visibility graph and Dijkstra on layouts with known answers."""
from __future__ import annotations

import numpy as np
import pytest

from companion.core.obstacles import Box
from companion.core.visgraph import PathStatus, box_nodes, segments_intersect_box, shortest_path

LO, HI = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)


@pytest.mark.parametrize("p0,p1,expected", [
    ((-1, 0.5, 0.5), (2, 0.5, 0.5), True),        # straight through the middle
    ((-1, -1, -1), (2, 2, 2), True),              # through the diagonal
    ((0.5, 0.5, 0.5), (0.6, 0.6, 0.6), True),     # wholly inside
    ((-1, 0.5, 0.5), (0.5, 0.5, 0.5), True),      # ends inside
    ((-1, 0.0, 0.5), (2, 0.0, 0.5), False),       # along a face
    ((-1, 0.0, 0.0), (2, 0.0, 0.0), False),       # along an edge
    ((-1, 1, 0.5), (1, -1, 0.5), False),          # touches the vertical edge x = y = 0 only
    ((-1, 0.5, 0.5), (-0.1, 0.5, 0.5), False),    # stops short
    ((-1, 2, 0.5), (2, 2, 0.5), False),           # passes beside
    ((0.5, -1, 2), (0.5, 2, 2), False),           # passes above
    ((0.5, 0.5, -1), (0.5, 0.5, 2), True),        # vertical through
    ((2, 2, 2), (2, 2, 2), False),                # degenerate point outside
], ids=["through", "diagonal", "inside", "ends-inside", "along-face", "along-edge", "touch-edge",
        "short", "beside", "above", "vertical", "point-outside"])
def test_segment_box_cases(p0, p1, expected):
    assert bool(segments_intersect_box(np.array(p0, float), np.array(p1, float), LO, HI)) is expected


def test_segment_box_vectorised_matches_scalar():
    rng = np.random.default_rng(1)
    p0 = rng.uniform(-1, 2, (400, 3))
    p1 = rng.uniform(-1, 2, (400, 3))
    vec = segments_intersect_box(p0, p1, LO, HI)
    # Independent reference: dense sampling of each segment.
    s = np.linspace(0, 1, 4001)
    for i in range(0, 400, 7):
        pts = p0[i] + s[:, None] * (p1[i] - p0[i])
        inside = np.all((pts > 1e-6) & (pts < 1 - 1e-6), axis=1).any()
        assert vec[i] == inside


def test_box_nodes_pushed_outside():
    b = Box((0, 0, -3), (2, 2, 0))
    nodes = box_nodes(b, z_levels_ned_m=[-1.0], edge_spacing_m=0.5, push_m=0.01)
    d = b.distance(nodes)
    assert np.all(d > 0.0099)
    assert np.any(np.isclose(nodes[:, 2], -1.0))


def test_free_space_is_straight_line():
    res = shortest_path([0, 0, -2], [5, 3, -4], [])
    assert res.status is PathStatus.FOUND
    np.testing.assert_allclose(res.path_ned_m, [[0, 0, -2], [5, 3, -4]])
    assert res.length_m == pytest.approx(np.sqrt(25 + 9 + 4))


def test_box_off_the_line_is_ignored():
    res = shortest_path([0, 0, -2], [6, 0, -2], [Box((2, 3, -3), (4, 5, -1))])
    assert len(res.path_ned_m) == 2


def test_tall_box_round_the_side_has_the_planar_shortest_length():
    # Wall from the ground to 10 m, ceiling at 5 m: the path must go round a vertical edge pair.
    box = Box((2, -1, -10), (4, 1, 0)).inflated(0.5)        # x 1.5..4.5, y -1.5..1.5
    res = shortest_path([0, 0, -2], [6, 0, -2], [box], alt_min_m=0.5, alt_max_m=5.0, push_m=1e-7)
    assert res.found
    expected = 2 * np.hypot(1.5, 1.5) + 3.0
    assert res.length_m == pytest.approx(expected, abs=1e-5)
    assert np.allclose(res.path_ned_m[:, 2], -2.0)
    assert np.all(np.abs(res.path_ned_m[1:-1, 1]) == pytest.approx(1.5, abs=1e-5))


def test_cube_detour_length():
    box = Box((2, -1, -3), (4, 1, -1))
    res = shortest_path([0, 0, -2], [6, 0, -2], [box], push_m=1e-7)
    assert res.length_m == pytest.approx(2 * np.hypot(2, 1) + 2, abs=1e-5)
    # the path never enters the box (dense check)
    s = np.linspace(0, 1, 200)[:, None]
    for a, b in zip(res.path_ned_m[:-1], res.path_ned_m[1:]):
        assert np.all(box.distance(a + s * (b - a)) > -1e-6)


def test_goes_over_low_wall_when_shorter():
    # A long low wall: over the top is much shorter than round the ends.
    wall = Box((2, -20, -1), (2.2, 20, 0))
    res = shortest_path([0, 0, -1.0], [4, 0, -1.0], [wall.inflated(0.3)], alt_min_m=0.5, push_m=1e-7)
    assert res.found
    assert np.max(-res.path_ned_m[:, 2]) == pytest.approx(1.3, abs=1e-5)
    assert res.length_m < 5.0


def test_enclosed_goal_has_no_path():
    # Six slabs make a closed room round the goal.
    t = 0.2
    slabs = [Box((-2, -2, -2), (2, 2, -2 + t)), Box((-2, -2, 2 - t), (2, 2, 2)),
             Box((-2, -2, -2), (-2 + t, 2, 2)), Box((2 - t, -2, -2), (2, 2, 2)),
             Box((-2, -2, -2), (2, -2 + t, 2)), Box((-2, 2 - t, -2), (2, 2, 2))]
    res = shortest_path([10, 0, 0], [0, 0, 0], slabs)
    assert res.status is PathStatus.NO_PATH
    assert "not reachable" in res.message
    assert res.path_ned_m.shape == (0, 3)


def test_goal_inside_box_is_no_path():
    res = shortest_path([0, 0, -2], [3, 0, -2], [Box((2, -1, -3), (4, 1, -1))])
    assert res.status is PathStatus.NO_PATH and "inside" in res.message


def test_ceiling_below_wall_top_forces_the_long_way_round():
    wall = Box((2, -50, -6), (2.2, 50, 0))
    over = shortest_path([0, 0, -2], [4, 0, -2], [wall], alt_min_m=0.5)
    assert over.length_m < 12.0
    res = shortest_path([0, 0, -2], [4, 0, -2], [wall], alt_min_m=0.5, alt_max_m=4.0)
    assert res.found and res.length_m > 100.0
    assert np.all(res.path_ned_m[:, 2] >= -4.0 - 1e-9)


def test_altitude_floor_respected():
    # A floating box: under it is shortest but below the floor.
    box = Box((2, -3, -3), (4, 3, -1.0))      # alt 1..3
    res = shortest_path([0, 0, -2], [6, 0, -2], [box], alt_min_m=0.8, push_m=1e-7)
    assert res.found
    assert np.all(res.path_ned_m[:, 2] <= -0.8 + 1e-9)
    free = shortest_path([0, 0, -2], [6, 0, -2], [box], push_m=1e-7)
    assert free.length_m <= res.length_m + 1e-9
