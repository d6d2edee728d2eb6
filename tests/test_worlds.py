"""Kilometre worlds in bounded memory: the tiled occupancy grid answers as a dense one would, the spatial
index as asking every shape would, and a mission in 10 km bounds allocates only the tiles it sensed."""

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from companion.bench import worlds
from companion.planner import Planner
from companion.planner.astar import astar
from companion.planner.memory import ObstacleMemory
from companion.planner.search import shortest_of_all
from companion.world import geometry
from companion.world.geometry import Circle, OccupancyGrid, Polygon, ShapeIndex
from companion.world.mission import parse_mission
from sim.sensor import TrueWorld

BOUNDS = ((-7.3, -4.1), (31.0, 22.6))  # not a whole number of tiles either way
CELL = 0.5

coord = st.floats(-10.0, 35.0)
points = st.lists(st.tuples(coord, coord), min_size=0, max_size=12)


@st.composite
def shapes(draw, max_size=6, lo=-8.0, hi=32.0, big=12.0):
    out = []
    for k in range(draw(st.integers(0, max_size))):
        x, y = draw(st.floats(lo, hi)), draw(st.floats(lo, hi))
        kind = draw(st.sampled_from(["box", "circle", "triangle"]))
        if kind == "circle":
            out.append(Circle((x, y), draw(st.floats(0.2, big / 2)), f"c{k}"))
        elif kind == "box":
            w, h = draw(st.floats(0.2, big)), draw(st.floats(0.2, big))
            out.append(Polygon(((x, y), (x + w, y), (x + w, y + h), (x, y + h)), f"b{k}"))
        else:
            a, b = draw(st.floats(0.5, big)), draw(st.floats(0.5, big))
            out.append(Polygon(((x, y), (x + a, y + 0.3 * b), (x + 0.2 * a, y + b)), f"t{k}"))
    return out


def dense_reference(grid, rasters, stamps):
    """The dense grid the planner used before tiles: one bool array over the bounds, marked the same way."""
    ref = np.zeros(grid.shape, dtype=bool)
    xs, ys = grid.centers()
    newly = []
    for shape_list, inflation in rasters:
        for s in shape_list:
            ref |= s.distances(xs, ys) <= inflation
    for pts, radius in stamps:
        n = 0
        for px, py in pts:
            disc = np.hypot(xs - px, ys - py) <= radius
            # the old stamp_discs marked a window round each point: the same cells as the whole disc
            w = grid.window_around((px - radius, py - radius), (px + radius, py + radius))
            inside = np.zeros_like(disc)
            inside[w[0]:w[2], w[1]:w[3]] = True
            disc &= inside
            n += int(np.count_nonzero(disc & ~ref))
            ref |= disc
        newly.append(n)
    return ref, newly


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shapes(), st.floats(0.0, 2.5), points, st.floats(0.1, 3.0), st.sampled_from([4, 8, 64]),
       st.lists(st.tuples(coord, coord, coord, coord), min_size=1, max_size=8))
def test_the_tiled_grid_answers_as_the_dense_one(shape_list, inflation, pts, radius, tile, queries):
    grid = OccupancyGrid.empty(BOUNDS, CELL, tile=tile)
    grid.rasterise(shape_list, inflation)
    newly = grid.stamp_discs(np.asarray(pts, dtype=float).reshape(-1, 2), radius)
    ref, ref_newly = dense_reference(grid, [(shape_list, inflation)], [(pts, radius)])

    assert np.array_equal(np.asarray(grid.occupied), ref)
    assert newly == ref_newly[0]
    assert grid.any() == ref.any() and grid.occupied.any() == ref.any()
    # only tiles holding a marked cell are allocated
    marked_tiles = {(i // tile, j // tile) for i, j in zip(*np.nonzero(ref), strict=True)}
    assert set(grid.tiles) == marked_tiles
    for ax, ay, bx, by in queries:
        assert grid.is_free((ax, ay)) == (grid.contains((ax, ay)) and not ref[grid.cell_of((ax, ay))])
        expect = (grid.contains((ax, ay)) and grid.contains((bx, by))
                  and not any(ref[c] for c in grid.cells_on_segment((ax, ay), (bx, by))))
        assert grid.segment_free((ax, ay), (bx, by)) == expect
        w = grid.window_around((min(ax, bx), min(ay, by)), (max(ax, bx), max(ay, by)))
        assert np.array_equal(grid.window(w), ref[w[0]:w[2], w[1]:w[3]])
        assert grid.any_in(w) == ref[w[0]:w[2], w[1]:w[3]].any()
        ci, cj = np.array([w[0], w[2] - 1, w[0]]), np.array([w[1], w[1], w[3] - 1])
        assert np.array_equal(grid.occupied[ci, cj], ref[ci, cj])


def test_a_window_in_one_tile_is_a_read_only_view_and_writes_go_through_the_grid():
    grid = OccupancyGrid.empty(((0, 0), (100, 100)), 0.5, tile=64)
    grid.set((3, 4))
    view = grid.window((0, 0, 10, 10))
    assert view[3, 4] and view.base is not None
    with pytest.raises(ValueError):
        view[0, 0] = True
    grid.occupied[5:7, 60:70] = True  # across two tiles
    assert grid.window((5, 60, 7, 70)).all() and not grid.get((4, 60)) and len(grid.tiles) == 2
    assert grid.set((3, 4), False) and not grid.get((3, 4))
    with pytest.raises(IndexError):
        grid.get((200, 0))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shapes(max_size=4, lo=0.0, hi=25.0, big=8.0), points, st.tuples(coord, coord))
def test_the_memory_answers_as_a_dense_one(shape_list, pts, seed):
    mem = ObstacleMemory(BOUNDS, CELL, 1.5, shape_list)
    scan_pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    ref_hits, _ = dense_reference(mem.hits, [(shape_list, CELL / 2)], [])
    first = {}
    for p in scan_pts:  # the hits of a scan: the first point in each free cell inside the grid
        if mem.hits.contains(p) and not ref_hits[mem.hits.cell_of(p)] and mem.hits.cell_of(p) not in first:
            first[mem.hits.cell_of(p)] = p
    marks = mem.hits.mark_points(scan_pts)
    assert [tuple(p) for p in scan_pts[marks]] == [tuple(p) for p in first.values()]
    for c in first:
        ref_hits[c] = True
    assert np.array_equal(np.asarray(mem.hits.occupied), ref_hits)

    xs, ys = mem.hits.centers()
    near = np.hypot(xs - seed[0], ys - seed[1]) < 4.0
    expect = np.column_stack([xs[ref_hits & near], ys[ref_hits & near]])
    got = mem.obstacle_points(seed, 4.0)
    assert sorted(map(tuple, got)) == sorted(map(tuple, expect))

    # same_obstacle: an 8-way flood fill of the inflated cells from the seed's, inside the box
    lo, hi = (seed[0] - 12.0, seed[1] - 9.0), (seed[0] + 10.0, seed[1] + 14.0)
    w = mem.inflated.window_around(lo, hi)
    occ = np.asarray(mem.inflated.occupied)[w[0]:w[2], w[1]:w[3]]
    comp = np.zeros_like(occ)
    i, j = mem.inflated.cell_of(seed)
    if w[0] <= i < w[2] and w[1] <= j < w[3] and occ[i - w[0], j - w[1]]:
        todo = deque([(i - w[0], j - w[1])])
        comp[todo[0]] = True
        while todo:
            a, b = todo.popleft()
            for da in (-1, 0, 1):
                for db in (-1, 0, 1):
                    u, v = a + da, b + db
                    if 0 <= u < occ.shape[0] and 0 <= v < occ.shape[1] and occ[u, v] and not comp[u, v]:
                        comp[u, v] = True
                        todo.append((u, v))
    assert np.array_equal(mem.same_obstacle(seed, lo, hi), comp)


# -- the spatial index ---------------------------------------------------------------------------


def brute_nearest(shape_list, p, where=None):
    best, which = math.inf, None
    for s in shape_list:
        d = s.distance(p) if where is None or where(s) else math.inf
        if d < best:
            best, which = d, s
    return best, which


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shapes(max_size=25, lo=-50.0, hi=250.0, big=40.0), st.lists(st.tuples(st.floats(-80, 300),
       st.floats(-80, 300)), min_size=1, max_size=12), st.sampled_from([None, 1.0, 3.0, 50.0]),
       st.sampled_from([4096, 2]))
def test_the_spatial_index_equals_asking_every_shape(shape_list, queries, bucket, max_buckets):
    index = ShapeIndex(shape_list, bucket_m=bucket, max_buckets_per_shape=max_buckets)
    tall = {id(s) for s in shape_list[::2]}
    for p in queries:
        assert index.nearest(p) == brute_nearest(shape_list, p)
        assert geometry.nearest(index, p) == geometry.nearest(shape_list, p)
        assert index.nearest(p, where=lambda s: id(s) in tall) == brute_nearest(shape_list, p, lambda s: id(s) in tall)
        r = 15.0
        brute = [s for s in shape_list if s.bbox[0][0] <= p[0] + r and s.bbox[1][0] >= p[0] - r
                 and s.bbox[0][1] <= p[1] + r and s.bbox[1][1] >= p[1] - r]
        assert index.near(p, r) == brute
        a, b = geometry.cast_scan(index, p, 0.3, 72, r), geometry.cast_scan(shape_list, p, 0.3, 72, r)
        assert a.ranges_m == b.ranges_m
    track = [tuple(q) for q in queries]
    brute_min = min((s.distance(q) for s in shape_list for q in track), default=math.inf)
    assert geometry.min_clearance(index, track) == pytest.approx(brute_min, abs=1e-12)


def test_the_sims_sensor_and_collision_check_equal_asking_every_obstacle():
    rng = np.random.default_rng(3)
    obstacles = []
    for _ in range(60):
        x, y = rng.uniform(0, 400, 2)
        if rng.random() < 0.5:
            obstacles.append({"type": "circle", "center": [x, y], "radius": float(rng.uniform(0.5, 6)),
                              "height": float(rng.choice([5.0, 30.0]))})
        else:
            w, h = rng.uniform(0.5, 20, 2)
            obstacles.append({"type": "box", "min": [x, y], "max": [x + w, y + h],
                              "height": float(rng.choice([5.0, 30.0]))})
    m = parse_mission({"name": "random", "start": [-20, -20], "waypoints": [[426, 426]],
                       "world": {"bounds": [[-30, -30], [430, 430]], "obstacles": obstacles}})
    world = TrueWorld(m)
    everything = m.all_shapes()
    for x, y in rng.uniform(-20, 420, (300, 2)):
        for alt in (3.0, 10.0):
            n, e = x - world.spawn[0], y - world.spawn[1]
            standing = geometry.standing_at(everything, alt)
            touching = [s for s in standing if s.distance((x, y)) <= world.radius_m]
            contact = world.collision(n, e, alt, 0.0)
            assert (contact.obstacle if contact else None) == (touching[0].name if touching else None)
            d, _ = brute_nearest(standing, (x, y))
            assert world.clearance_m(n, e, alt, 0.0) == d - world.radius_m
            brute = geometry.cast_scan(standing, (x, y), 0.7, world.sectors, world.range_m, world.min_range_m)
            assert world.scan(n, e, alt, 0.7, 0.0) == brute


# -- full-map A* on a window -------------------------------------------------------------------


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.35), st.integers(0, 6))
def test_a_window_proven_shortest_gives_the_whole_grids_cost(seed, density, margin):
    rng = np.random.default_rng(seed)
    occ = rng.random((30, 24)) < density
    free = np.argwhere(~occ)
    assume(len(free) >= 2)
    s, g = (tuple(int(v) for v in free[k]) for k in rng.choice(len(free), 2, replace=False))
    whole = astar(occ, s, g)
    w = (max(min(s[0], g[0]) - margin, 0), max(min(s[1], g[1]) - margin, 0),
         min(max(s[0], g[0]) + margin + 1, 30), min(max(s[1], g[1]) + margin + 1, 24))
    local = astar(occ, s, g, w)
    # about three examples in four find a path in the window and prove it shortest (the rest are drawn again)
    assume(local.found and shortest_of_all(w, s, g, local.cost, occ.shape))
    assert local.cost == pytest.approx(whole.cost, abs=1e-9)


def test_full_map_astar_in_wide_bounds_searches_a_window_not_the_world(monkeypatch):
    # 2 km x 2 km bounds at 0.5 m cells: 16 M cells; a 60 m leg round a known box
    m = parse_mission({"name": "wide", "start": [1000, 1000], "waypoints": [[1060, 1000]],
                       "world": {"bounds": [[0, 0], [2000, 2000]],
                                 "obstacles": [{"type": "box", "min": [1025, 990], "max": [1035, 1010]}]},
                       "planner": {"algorithm": "astar"}})
    sizes = []
    original = OccupancyGrid.window

    def window(self, w=None):
        out = original(self, w)
        sizes.append(out.size)
        return out

    monkeypatch.setattr(OccupancyGrid, "window", window)
    p = Planner(m, max_advances=1)
    out = p.step(0.0, m.start)
    assert p.stats.astar_runs == 1 and out.mode.value == "A*"
    assert max(sizes) < 100_000  # the leg's box and its margin, not 16 M cells
    grid = p.memory.inflated
    assert grid.nbytes <= 4 * 64 * 64  # the box covers a few tiles of the 3,969 the bounds hold


# -- a mission in 10 km bounds -----------------------------------------------------------------


def test_a_mission_in_10km_bounds_allocates_only_the_tiles_round_what_it_sensed():
    half = 20.0
    obstacles = [{"type": "box", "min": [x, 5000 + half], "max": [x + 50, 5000 + half + 2]} for x in (0, 60)]
    obstacles += [{"type": "box", "min": [x, 5000 - half - 2], "max": [x + 50, 5000 - half]} for x in (0, 60)]
    obstacles += [{"type": "box", "min": [50, 4990], "max": [58, 5010]}]
    m = parse_mission({"name": "corridor", "start": [10, 5000], "waypoints": [[100, 5000]],
                       "world": {"bounds": [[0, 0], [10000, 10000]], "obstacles": obstacles},
                       "planner": {"cell_size": 0.5}})
    p = Planner(m, max_advances=1)
    truth = ShapeIndex(m.shapes())
    pos, path = tuple(m.start), [tuple(m.start)]
    for n in range(2000):
        scan = geometry.cast_scan(truth, pos, 0.0, m.sensor.sectors, m.sensor.range, m.sensor.min_range)
        pos = p.step(n * 0.1, pos, 0.0, scan).target
        path.append(pos)
        if p.done:
            break
    assert p.mode.value == "DONE"
    # every allocated tile lies within sensor range (and the inflation) of the flown path
    reach = m.sensor.range + p.memory.grow_m + 64 * 0.5
    xs, ys = np.array(path).T
    # (and the forgetting memory's evidence and marking points, in tiles of the same grid)
    for grid in (p.memory.hits, p.memory.inflated, p.memory.evidence, p.memory._marked_at):
        assert grid.shape == (20000, 20000)  # 400 M cells in the bounds
        for ti, tj in grid.tiles:
            cx, cy = grid.center_of((ti * 64 + 32, tj * 64 + 32))
            assert np.min(np.hypot(xs - cx, ys - cy)) <= reach, (ti, tj)
        assert 0 < len(grid.tiles) <= 40 and grid.nbytes <= 40 * 64 * 64 * grid.dtype.itemsize  # of 97,969 tiles


def test_the_generated_worlds_are_valid_missions_and_the_same_for_a_seed():
    w2 = parse_mission(worlds.world_2km())
    assert w2.world.bounds == ((0.0, 0.0), (2000.0, 2000.0)) and len(w2.world.obstacles) == 200
    corridor = parse_mission(worlds.corridor())
    assert corridor.world.bounds == ((0.0, 0.0), (10000.0, 10000.0)) and corridor.planner.cell_size == 0.5
    assert worlds.world_2km() == worlds.world_2km() and worlds.square(500, 10, seed=2) != worlds.square(500, 10)


def test_companion_plan_keeps_its_start_up_out_of_the_collections_and_hands_the_collector_back(monkeypatch):
    """`companion plan`'s run sees the start-up's objects (numba's, pydantic's) frozen, so no collection walks
    them (they cost 0.26-0.43 s of a 2 km plan); a program that plans in process gets its collector back as it
    had it, and one that set its collector up itself is left alone."""
    import gc

    from companion.commands.cli import main
    from companion.planner import offline
    from tests.conftest import MISSIONS

    seen = []
    run = offline.run_offline

    def recorded(*a, **k):
        seen.append((gc.isenabled(), gc.get_freeze_count() > 0))
        return run(*a, **k)

    monkeypatch.setattr(offline, "run_offline", recorded)
    fig6 = str(MISSIONS / "paper-fig6.json")
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert main(["plan", fig6]) == 0
    assert seen == [(True, True)]  # the run: collecting, the start-up frozen
    assert gc.isenabled() and gc.get_freeze_count() == 0  # the caller's collector as it was
    gc.disable()
    try:
        assert main(["plan", fig6]) == 0
        assert seen[-1] == (False, False) and not gc.isenabled() and gc.get_freeze_count() == 0
    finally:
        gc.enable()
