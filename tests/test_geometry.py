"""The shared geometry: distances, containment, rays, range scans (OBSTACLE_DISTANCE layout), grids."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.world.geometry import Circle, OccupancyGrid, Polygon, RangeScan, cast_scan

BOX = Polygon(((0.0, 0.0), (4.0, 0.0), (4.0, 2.0), (0.0, 2.0)), "box")
U = Polygon(((40, 35), (62, 35), (62, 65), (40, 65), (40, 62), (59, 62), (59, 38), (40, 38)), "U")


def test_signed_distances():
    assert BOX.distance((2.0, 1.0)) == pytest.approx(-1.0)  # inside: to the nearest edge
    assert BOX.distance((7.0, 1.0)) == pytest.approx(3.0)
    assert BOX.distance((7.0, 6.0)) == pytest.approx(5.0)  # to the corner (4, 2): 3-4-5
    c = Circle((10.0, 10.0), 2.0)
    assert c.distance((13.0, 14.0)) == pytest.approx(3.0)
    assert c.distance((10.5, 10.0)) == pytest.approx(-1.5)


def test_concave_polygon_containment():
    assert U.contains((50, 36.5)) and U.contains((60.5, 50))
    assert not U.contains((50, 50))  # inside the pocket is free


@settings(max_examples=60, deadline=None)
@given(st.floats(30, 70), st.floats(30, 70))
def test_scalar_and_vectorised_distances_agree(x, y):
    assert U.distance((x, y)) == pytest.approx(float(U.distances(np.array([x]), np.array([y]))[0]), abs=1e-9)


def test_rays_hit_the_near_face():
    assert BOX.ray((-3.0, 1.0), (1.0, 0.0)) == pytest.approx(3.0)
    assert BOX.ray((-3.0, 1.0), (-1.0, 0.0)) == math.inf
    assert Circle((0.0, 5.0), 1.0).ray((0.0, 0.0), (0.0, 1.0)) == pytest.approx(4.0)
    assert math.isinf(cast_scan([BOX], (-3.0, 1.0), 0.0, 72, 2.5).ranges_m[0])  # beyond max range


def test_scan_sees_an_obstacle_at_the_right_sector_and_range():
    # a circle 10 m east of the vehicle: bearing 90 degrees = sector 18 of 72 (5 degrees each)
    scan = cast_scan([Circle((0.0, 10.0), 1.0)], (0.0, 0.0), 0.0, 72, 15.0)
    r = np.asarray(scan.ranges_m)
    assert np.argmin(r) == 18 and r[18] == pytest.approx(9.0, abs=0.05)
    assert np.isinf(r[0]) and np.isinf(r[54])
    # yawed 90 degrees right, the same obstacle is dead ahead in the body frame
    yawed = cast_scan([Circle((0.0, 10.0), 1.0)], (0.0, 0.0), math.pi / 2, 72, 15.0)
    assert np.argmin(yawed.ranges_m) == 0


def test_obstacle_distance_encoding_round_trip():
    scan = RangeScan(tuple([math.inf] * 70 + [3.25, math.nan]), math.radians(5), 15.0, 0.2)
    f = scan.to_obstacle_distance()
    assert f["distances"][0] == 1501  # max_distance + 1: nothing in range
    assert f["distances"][70] == 325 and f["distances"][71] == 65535
    assert f["increment"] == 5 and f["max_distance"] == 1500 and f["min_distance"] == 20
    back = RangeScan.from_obstacle_distance(f["distances"], f["increment"], f["min_distance"], f["max_distance"],
                                            f["increment_f"])
    assert back.ranges_m[70] == pytest.approx(3.25) and math.isinf(back.ranges_m[0]) and math.isnan(back.ranges_m[71])


def test_hit_points_are_in_the_world_frame():
    scan = cast_scan([BOX], (2.0, -5.0), 0.0, 72, 15.0)
    pts = scan.hit_points((2.0, -5.0), 0.0)
    assert len(pts) > 0
    assert all(abs(BOX.distance(p)) < 0.3 for p in pts)


def test_rasterise_inflates_and_segment_test_is_conservative():
    grid = OccupancyGrid.empty(((-5, -5), (10, 10)), 0.5)
    grid.rasterise([BOX], 1.0)
    assert not grid.is_free((2.0, 1.0)) and not grid.is_free((4.8, 1.0))
    assert grid.is_free((5.5, 1.0))
    assert not grid.segment_free((-3.0, 1.0), (8.0, 1.0))
    assert grid.segment_free((-3.0, 5.0), (8.0, 5.0))
    assert not grid.segment_free((0.0, 0.0), (20.0, 0.0))  # leaves the grid


@settings(max_examples=80, deadline=None)
@given(st.floats(-4.9, 9.9), st.floats(-4.9, 9.9), st.floats(-4.9, 9.9), st.floats(-4.9, 9.9))
def test_segment_traversal_visits_every_cell_a_dense_sampling_does(ax, ay, bx, by):
    grid = OccupancyGrid.empty(((-5, -5), (10, 10)), 0.5)
    cells = set(grid.cells_on_segment((ax, ay), (bx, by)))
    for t in np.linspace(0.0, 1.0, 400):
        assert grid.cell_of((ax + t * (bx - ax), ay + t * (by - ay))) in cells


@pytest.mark.parametrize("ay, by", [(0.0, -1.5e-15), (1e-15, -2.5e-16), (-1.5e-15, 0.0)])
def test_a_segment_along_a_cell_line_counts_the_cells_on_both_sides(ay, by):
    # its ends a rounding error either side of the line y = 0: points along it fall in either row
    grid = OccupancyGrid.empty(((-5, -5), (10, 10)), 0.5)
    for a, b in (((-3.0, ay), (8.0, by)), ((ay, -3.0), (by, 8.0))):
        cells = set(grid.cells_on_segment(a, b))
        for t in np.linspace(0.0, 1.0, 400):
            assert grid.cell_of((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))) in cells


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 40), st.floats(0, 40)), min_size=1, max_size=30),
       st.tuples(st.integers(0, 70), st.integers(0, 70), st.integers(1, 30), st.integers(1, 30)))
def test_discs_stamped_within_a_window_are_the_per_point_discs_there_and_nothing_outside(pts, w):
    # the obstacle memory rebuilds one window after forgetting a cell: every disc at once, only that window
    i0, j0, di, dj = w
    win = (i0, j0, i0 + di, j0 + dj)
    every = OccupancyGrid.empty(((0, 0), (40, 40)), 0.5)
    every.stamp_discs(np.array(pts), 1.85)
    inside = OccupancyGrid.empty(((0, 0), (40, 40)), 0.5)
    inside.stamp_discs(np.array(pts), 1.85, within=win)
    expected = np.zeros(every.shape, dtype=bool)
    a0, b0, a1, b1 = every.clip(win)
    expected[a0:a1, b0:b1] = every.window((a0, b0, a1, b1))
    assert np.array_equal(np.asarray(inside.occupied), expected)


def test_a_grid_of_another_dtype_holds_values_in_the_same_sparse_tiles():
    g = OccupancyGrid.empty(((0, 0), (1000, 1000)), 0.5).like(np.int8)
    assert not g.has_tiles_in((0, 0, 2000, 2000))
    g.put(np.array([10, 1500]), np.array([20, 30]), np.array([3, 5]))
    g.put(np.array([700]), np.array([700]), 0)  # a zero into a missing tile allocates nothing
    assert len(g.tiles) == 2 and g.nbytes == 2 * 64 * 64
    assert g.lookup(np.array([10, 1500, 11]), np.array([20, 30, 20])).tolist() == [3, 5, 0]
    assert g.has_tiles_in((0, 0, 64, 64)) and not g.has_tiles_in((64, 0, 128, 64))
    pts = OccupancyGrid.empty(((0, 0), (1000, 1000)), 0.5).like((np.float32, (2,)))
    pts.put(np.array([1]), np.array([2]), np.array([[0.25, 0.125]]))
    assert pts.lookup(np.array([1]), np.array([2])).tolist() == [[0.25, 0.125]] and pts.nbytes == 64 * 64 * 8
