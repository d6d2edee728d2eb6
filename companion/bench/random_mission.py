"""Random missions for `companion bench --random`: seeded, deterministic, and solvable.

A mission is a square world `size_m` on a side with start and goal on opposite sides of its centre
(at a random bearing) and obstacles drawn until they cover `clutter` of its area: boxes, circles,
walls with a gap (two boxes in a line, the gap wide enough for the inflated vehicle to pass) and
U-traps (a U polygon, opening in any of four directions). No obstacle comes within the inflation +
a few cells of the start or goal. A draft is kept only if it is solvable: full-map A* on the inflated
grid with every obstacle known finds a path (what the planner's full-map baseline plans on); else
the next draft of the same random stream is tried, so mission (seed, index) is always the same.

Obstacles are not known beforehand (the planner senses them), unless the bench is run with --known-map.
Pure: no I/O, no clock; `random.Random` seeded with a string, which is stable across runs and versions.
"""

from __future__ import annotations

import math
import random
from typing import Any

from companion.bench.peers import grid_problem
from companion.planner.astar import astar
from companion.world import geometry
from companion.world.mission import Mission, parse_mission

KINDS = ("box", "circle", "wall", "u-trap")
_WEIGHTS = (3, 3, 2, 1)
MAX_DRAFTS = 40


def name_of(seed: int, index: int) -> str:
    return f"random-s{seed}-{index:04d}"


def random_mission(seed: int, index: int, size_m: float = 100.0, clutter: float = 0.12) -> Mission:
    """Mission `index` of the stream `seed`: the first solvable draft (ValueError if none in MAX_DRAFTS)."""
    if not (size_m >= 20.0):
        raise ValueError(f"--size {size_m} m is too small for a random mission (20 m or more)")
    if not (0.0 <= clutter < 0.6):
        raise ValueError(f"--clutter {clutter} must be a share of the area in [0, 0.6)")
    rng = random.Random(f"companion-random:{seed}:{index}")
    for draft in range(MAX_DRAFTS):
        data = _draft(rng, name_of(seed, index), size_m, clutter, draft)
        mission = parse_mission(data, source=data["name"])
        if solvable(mission):
            return mission
    raise ValueError(f"no solvable draft for {name_of(seed, index)} in {MAX_DRAFTS} (clutter {clutter} too high?)")


def solvable(mission: Mission) -> bool:
    """Full-map A* on the known inflated grid reaches every waypoint in order."""
    problem = grid_problem(mission)
    if not problem.legs:
        return False
    return all(astar(problem.occupied, leg.start, leg.goal).found for leg in problem.legs)


def _draft(rng: random.Random, name: str, size: float, clutter: float, draft: int) -> dict[str, Any]:
    c = size / 2.0
    bearing = rng.uniform(0.0, 2.0 * math.pi)
    reach = 0.42 * size
    start = (c + reach * math.cos(bearing), c + reach * math.sin(bearing))
    goal = (c - reach * math.cos(bearing) + rng.uniform(-0.05, 0.05) * size,
            c - reach * math.sin(bearing) + rng.uniform(-0.05, 0.05) * size)
    goal = (min(max(goal[0], 0.03 * size), 0.97 * size), min(max(goal[1], 0.03 * size), 0.97 * size))
    keep_off = 1.5 + 2.0  # the default inflation (radius + margin) and a few cells of room
    obstacles: list[dict[str, Any]] = []
    covered = 0.0
    tries = 0
    while covered < clutter * size * size and tries < 400:
        tries += 1
        kind = rng.choices(KINDS, _WEIGHTS)[0]
        parts = _propose(rng, kind, size)
        shapes = [_shape(p) for p in parts]
        if any(s.distance(p) < keep_off for s in shapes for p in (start, goal)):
            continue
        if any(not _inside(s, size) for s in shapes):
            continue
        obstacles.extend(parts)
        covered += sum(_area(s) for s in shapes)
    return {
        "name": name,
        "description": f"random mission (draft {draft}): {size:g} m square, {len(obstacles)} obstacles, "
                       f"{covered / (size * size):.0%} of the area",
        "start": [round(start[0], 2), round(start[1], 2)],
        "waypoints": [[round(goal[0], 2), round(goal[1], 2)]],
        "world": {"bounds": [[0, 0], [size, size]], "obstacles": obstacles},
    }


def _propose(rng: random.Random, kind: str, size: float) -> list[dict[str, Any]]:
    x, y = rng.uniform(0.05, 0.95) * size, rng.uniform(0.05, 0.95) * size
    if kind == "box":
        w, h = rng.uniform(0.03, 0.15) * size, rng.uniform(0.03, 0.15) * size
        return [_box(x - w / 2, y - h / 2, x + w / 2, y + h / 2, "box")]
    if kind == "circle":
        r = rng.uniform(0.015, 0.06) * size
        return [{"type": "circle", "center": [round(x, 2), round(y, 2)], "radius": round(r, 2), "name": "circle"}]
    if kind == "wall":
        length, thick = rng.uniform(0.3, 0.7) * size, rng.uniform(1.0, 2.0)
        gap = rng.uniform(5.0, 9.0)  # > 2 x (inflation + half a cell diagonal) + a cell: passable on the grid
        at = rng.uniform(0.1, 0.9) * (length - gap)
        along_x = rng.random() < 0.5
        a0, a1 = -length / 2, -length / 2 + at
        b0, b1 = a1 + gap, length / 2
        parts = []
        for lo, hi in ((a0, a1), (b0, b1)):
            if hi - lo < 0.5:
                continue
            if along_x:
                parts.append(_box(x + lo, y - thick / 2, x + hi, y + thick / 2, "wall"))
            else:
                parts.append(_box(x - thick / 2, y + lo, x + thick / 2, y + hi, "wall"))
        return parts
    # a U: width across the opening, depth into it, arms `t` thick, opening toward one of four directions
    w, d, t = rng.uniform(0.15, 0.35) * size, rng.uniform(0.15, 0.35) * size, rng.uniform(1.0, 2.5)
    local = [(0, 0), (d, 0), (d, w), (0, w), (0, w - t), (d - t, w - t), (d - t, t), (0, t)]  # open at u = 0
    turn = rng.randrange(4)
    cos_t, sin_t = round(math.cos(turn * math.pi / 2)), round(math.sin(turn * math.pi / 2))
    pts = [[round(x + (u - d / 2) * cos_t - (v - w / 2) * sin_t, 2),
            round(y + (u - d / 2) * sin_t + (v - w / 2) * cos_t, 2)] for u, v in local]
    return [{"type": "polygon", "points": pts, "name": "U-trap"}]


def _box(x0: float, y0: float, x1: float, y1: float, name: str) -> dict[str, Any]:
    return {"type": "box", "min": [round(x0, 2), round(y0, 2)], "max": [round(x1, 2), round(y1, 2)], "name": name}


def _shape(obstacle: dict[str, Any]) -> geometry.Shape:
    if obstacle["type"] == "circle":
        return geometry.Circle(tuple(obstacle["center"]), obstacle["radius"])
    if obstacle["type"] == "box":
        (x0, y0), (x1, y1) = obstacle["min"], obstacle["max"]
        return geometry.Polygon(((x0, y0), (x1, y0), (x1, y1), (x0, y1)))
    return geometry.Polygon(tuple(tuple(p) for p in obstacle["points"]))


def _inside(shape: geometry.Shape, size: float) -> bool:
    (x0, y0), (x1, y1) = shape.bbox
    return x0 >= 0 and y0 >= 0 and x1 <= size and y1 <= size


def _area(shape: geometry.Shape) -> float:
    if isinstance(shape, geometry.Circle):
        return math.pi * shape.radius ** 2
    return abs(geometry.polygon_area(shape.points))
