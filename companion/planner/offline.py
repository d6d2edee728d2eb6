"""`companion plan`: the planner flown offline by an ideal point vehicle.

The vehicle reaches every target exactly and senses the mission's true world with the sim's
sensor model (`geometry.cast_scan`), so the planner sees what it would see in flight. This is
only a loop around `Planner.step`; the flight loop and replay drive the same object.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.planner import Event, Planner, PlannerMode
from companion.world import geometry
from companion.world.geometry import Vec
from companion.world.mission import Mission


@dataclass
class PlanResult:
    mission: str
    algorithm: str
    reached: bool
    waypoints_reached: int
    waypoints: int
    collided: bool
    collision: str | None
    failure: str | None
    path: list[tuple[float, float]]
    modes: list[str]  # the planner's mode at each path point
    path_length_m: float
    min_clearance_m: float
    cells_expanded: int
    astar_runs: int
    mode_switches: int
    planning_time_s: float
    steps: int  # steps of the loop, the coasted ones included (one step of `planner.step` length each)
    # the cells A* expanded, a bool mask over the planner's grid; only with keep_scanned (a plot needs it)
    scanned: np.ndarray | None = field(repr=False, default=None)
    events: list[Event] = field(default_factory=list)  # (t_s, text), t_s the simulated time of the step
    coasted_steps: int = 0  # of `steps`, those taken many at once in open space (see run_offline)
    # (t, x, y) at every step, moved or not, when the mission has moving obstacles (empty without: the path's
    # points say the same of standing ones): where the vehicle was when a moving one was where it was then
    track: list[tuple[float, float, float]] = field(repr=False, default_factory=list)

    def __repr__(self) -> str:
        """The outcome and its figures in a few lines; the per-step lists (path, modes, events, track) by length."""
        clearance = "inf" if math.isinf(self.min_clearance_m) else f"{self.min_clearance_m:.3f}"
        return (f"PlanResult(mission={self.mission!r}, algorithm={self.algorithm!r}, reached={self.reached}, "
                f"waypoints_reached={self.waypoints_reached}, waypoints={self.waypoints}, collided={self.collided},\n"
                f"           path_length_m={self.path_length_m:.3f}, min_clearance_m={clearance}, "
                f"astar_runs={self.astar_runs}, cells_expanded={self.cells_expanded}, "
                f"mode_switches={self.mode_switches},\n"
                f"           steps={self.steps}, coasted_steps={self.coasted_steps}, "
                f"planning_time_s={self.planning_time_s:.3f}, path=<{len(self.path)} points>, "
                f"events=<{len(self.events)}>, track=<{len(self.track)}>,\n"
                f"           failure={self.failure!r})")

    def to_json(self, with_path: bool = True) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k not in ("scanned", "modes", "path", "track")}
        out["min_clearance_m"] = None if math.isinf(self.min_clearance_m) else round(self.min_clearance_m, 3)
        out["path_length_m"] = round(self.path_length_m, 3)
        out["events"] = [{"t_s": round(t, 3), "text": text} for t, text in self.events]
        if with_path:
            out["path"] = [[round(x, 3), round(y, 3)] for x, y in self.path]
            out["modes"] = self.modes
        return out


def _min_clearance(legs: list[tuple[geometry.Scene, int, int]], path: list[Vec],
                   track: list[tuple[float, float, float]]) -> float:
    """The least clearance over the legs, each from its own truth: (truth, where in the path and the track the
    leg begins), in order (one entry for a one-altitude mission)."""
    best = math.inf
    for n, (scene, i, k) in enumerate(legs):
        end_i, end_k = (legs[n + 1][1] + 1, legs[n + 1][2] + 1) if n + 1 < len(legs) else (None, None)
        best = min(best, scene.min_clearance(track[k:end_k]) if scene.moving
                   else geometry.min_clearance(scene.index, path[i:end_i]))
    return best


COAST_STEPS = 64  # the most steps taken at once in open space (32 m at 0.5 m steps)


def open_space_m(truth: geometry.Scene, mission: Mission, position: Vec, within_m: float) -> float:
    """How far (up to within_m) the vehicle can go from `position`, any way, and neither sense nor hit
    anything: the distance to the nearest true obstacle less the sensor's range (or the vehicle's radius,
    if more). Every scan over that stretch reads nothing (`cast_scan` casts only against shapes within
    range) and no collision check fires.

    The one predicate of the truth's side of coasting: a mission whose obstacles move answers 0 here
    (they could come into range). The runner relies on it changing by no more than the vehicle moves
    (a distance to fixed shapes, less a constant), to skip asking while the answer cannot reach two steps.
    """
    if truth.moving:  # what moves may come into range whatever the distance now: never coast
        return 0.0
    reach = max(mission.sensor.range, mission.vehicle.radius)
    near = truth.index.near(position, reach + within_m)
    clear = min((s.distance(position) for s in near), default=math.inf) - reach - 1e-6
    return max(0.0, min(within_m, clear))


def run_offline(mission: Mission, known_map: bool = False, max_steps: int | None = None,
                clock: Callable[[], float] | None = None, keep_scanned: bool = False,
                coast: bool | None = None) -> PlanResult:
    """Fly the mission with an ideal vehicle; `clock` (e.g. time.perf_counter) times the planner;
    `keep_scanned` keeps the mask of the cells A* expanded (for a plot).

    `coast` (default on; COMPANION_COAST=0 turns it off): in open space, where the vehicle senses nothing
    (`open_space_m`) and the planner is sure of pure attraction (`Planner.open_steps`), take those steps in
    one `Planner.coast` call, without the scans, memory queries and collision checks whose answers are
    known: the same path point for point, the same modes, stats and outcome, at a fraction of the cost."""
    if coast is None:
        coast = os.environ.get("COMPANION_COAST", "1") != "0"
    # the true obstacles at flight altitude, indexed: each step's scan and collision check ask only the
    # shapes near the vehicle (a 2 km world of 200 obstacles: a few a step, not 200); the moving ones where
    # they are at the step's time (t = 0 at the start, step n at n * dt)
    # each leg's: what reaches the lowest altitude it flies through (the ideal vehicle is anywhere in its band)
    scenes: dict[float, geometry.Scene] = {}

    def leg_truth(wp: int) -> geometry.Scene:
        low = mission.leg_band(wp)[0]
        if low not in scenes:
            scenes[low] = mission.scene(altitude_m=low)
        return scenes[low]

    truth = leg_truth(0)
    legs = [(truth, 0, 0)]  # (the truth, where in path and in track the leg begins)
    planner = Planner(mission, known_map=known_map, max_advances=1, keep_scanned=keep_scanned)
    step = mission.planner.step
    dt = step / mission.vehicle.max_speed  # simulated time of one step at cruise speed
    straight = geometry.path_length([mission.start, *mission.waypoints])
    limit = max_steps or int(8 * straight / step) + 4000
    position = (float(mission.start[0]), float(mission.start[1]))
    path, modes, events = [position], [planner.mode.value], []
    track = [(0.0, *position)] if truth.moving else []  # a moving obstacle may come to a vehicle that did not move
    collision = None
    planning = 0.0
    n = coasted = coasted_to = 0
    asked: tuple[Vec, float] | None = None  # where the truth was last asked for open space, and its answer
    for n in range(1, limit + 1):
        # coasting: steps n .. coasted_to at once where nothing can be sensed or hit and the planner is sure
        # of pure attraction. Open space grows by at most the distance flown since it was asked: ask again
        # only once that could make it two steps (near an obstacle, most steps are not asked)
        if n <= coasted_to:
            continue  # taken by the coast
        if coast and (asked is None or asked[1] + math.dist(position, asked[0]) >= 2 * step):
            asked = (position, open_space_m(truth, mission, position, COAST_STEPS * step))
            k = min(int(asked[1] // step), limit - n + 1)
            if k > 1:
                t0 = clock() if clock else 0.0
                k = planner.open_steps(position, k)
                targets = planner.coast([(n + m) * dt for m in range(k)]) if k > 1 else []
                planning += (clock() - t0) if clock else 0.0
                if targets:
                    path.extend(targets)
                    modes.extend([PlannerMode.APF.value] * len(targets))
                    position = targets[-1]
                    coasted_to = n + len(targets) - 1
                    coasted += len(targets)
                    continue
        t = n * dt
        scan = geometry.cast_scan(truth.near(position, mission.sensor.range, t), position, 0.0,
                                  mission.sensor.sectors, mission.sensor.range, mission.sensor.min_range)
        t0 = clock() if clock else 0.0
        out = planner.step(t, position, 0.0, scan)
        planning += (clock() - t0) if clock else 0.0
        events.extend(out.events)
        if out.target != position:
            position = out.target
            path.append(position)
            modes.append(out.mode.value if out.mode in (PlannerMode.APF, PlannerMode.ASTAR) else modes[-1])
        if truth.moving:
            track.append((t, *position))
        if planner.wp < len(mission.waypoints) and leg_truth(planner.wp) is not truth:  # a leg at another altitude
            truth, asked = leg_truth(planner.wp), None
            legs.append((truth, len(path) - 1, max(len(track) - 1, 0)))
        d, shape = geometry.nearest(truth.near(position, mission.vehicle.radius, t), position)  # a collision is near
        if d < mission.vehicle.radius:
            collision = f"hit {shape.name} at ({position[0]:.2f}, {position[1]:.2f})"
            break
        if planner.done:
            break
    reached = planner.mode is PlannerMode.DONE and collision is None
    failure = collision or planner.stats.failure or (None if reached else f"gave up after {n} steps")
    return PlanResult(
        mission=mission.name, algorithm=planner.algorithm, reached=reached,
        waypoints_reached=planner.reached, waypoints=len(mission.waypoints),
        collided=collision is not None, collision=collision, failure=failure,
        path=path, modes=modes, path_length_m=geometry.path_length(path),
        min_clearance_m=_min_clearance(legs, path, track),
        cells_expanded=planner.stats.cells_expanded, astar_runs=planner.stats.astar_runs,
        mode_switches=planner.stats.mode_switches, planning_time_s=planning, steps=n,
        scanned=planner.stats.scanned, events=events, coasted_steps=coasted, track=track,
    )
