"""The live view's data: the flight's state as JSON frames, with no socket and no clock (sans-I/O).

    FlightMachine --view_of()--> FlightView --Feed.step()--> "state" frame: what changed since the last one
    Planner + PlannerOutput --view_of_planner()--^                 |
                                                                   v
                                         Picture.apply(): everything so far, for a browser that joins late

Three kinds of frame, each one JSON object (`type`):
- "map": once per client, on connect: bounds, the memory's grid (origin, cell, shape), start, waypoints and
  the obstacles that are truth: the mission's known ones always; its others only where they are the world
  the vehicle senses (the built-in sim, --virtual-sensor), flagged `known: false` and drawn faintly.
- "state": time, phase, planner mode, the autopilot's mode, vehicle, setpoint, the committed path, the rest
  of the A* plan, a guarded flight's mission (`guard`: its legs by the vehicle's seqs, the current item, the path
  the guard watches, each takeover's start, block, rejoin point and hand-back), and only what is new since the last
  frame of the memory (hit and inflated cells, as flat
  indices i * ny + j on the memory's grid), of the A* scan, of the flown track and of the events. A
  catch-up frame (`full: true`, from `Picture`) carries everything so far in the same fields.
- "end": the flight (or its replay) is over, with the verdict.

The fly shell calls the feed on the flight machine's thread between two batches of inputs, so it reads a
machine that is not moving; replay calls it between two records of the log. The A* scan is read through
`ScanReader` alone: the planner gives the cells expanded as a mask over its memory's grid whenever it keeps them
(`Planner(keep_scanned=True)`: replay always does, and a flight shell must whenever a view observes it, not only
for --plot), and the count always; a list of cells is read too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.flight.vocabulary import TAKEN_OVER
from companion.world.geometry import OccupancyGrid
from companion.world.mission import BoxObstacle, CircleObstacle, Mission

if TYPE_CHECKING:
    from companion.flight.machine import FlightMachine
    from companion.planner import Planner, PlannerOutput

Vec = tuple[float, float]
EVENTS_KEPT = 60  # events a catch-up frame carries (the page shows the last few)
TRACK_STEP_M = 0.25  # the flown track is sent at this spacing: finer than the drawing, far coarser than 30 Hz
TRACK_KEPT = 20000  # points a catch-up frame carries at most (thinned beyond: an hour of flight at 5 m/s)


def _r(v: float) -> float | None:
    """Centimetres are plenty for a drawing, and JSON has no NaN."""
    return round(float(v), 2) if math.isfinite(v) else None


def _pts(points: Sequence[Sequence[float]]) -> list[list[float | None]]:
    return [[_r(p[0]), _r(p[1])] for p in points]


@dataclass(frozen=True)
class FlightView:
    """What the page shows of a flight at one moment, mission frame (x north, y east), whatever drives it."""

    t_s: float
    phase: str
    planner: Planner  # its memory and its A* statistics
    mode: str  # the planner's: APF, A*, DONE, FAILED
    position: Vec | None = None
    yaw_rad: float = 0.0
    altitude_m: float = 0.0
    velocity: Vec = (0.0, 0.0)
    autopilot_mode: str = ""
    setpoint: tuple[float, float, float, float, str] | None = None  # x, y, vx, vy, its mode
    path: tuple[Vec, ...] = ()  # the committed path ahead of the vehicle
    plan: tuple[Vec, ...] = ()  # the rest of the A* path beyond it
    waypoint_index: int = 0
    track: Sequence[tuple[float, float, float]] = ()  # (t_s, x, y) flown so far; the feed sends the new part
    events: Sequence[tuple[float, str]] = ()  # every event so far; the feed sends the new ones
    obstacle_t_s: float | None = None  # the time a moving obstacle's motion counts in (None: t_s)
    guard: dict[str, Any] | None = None  # a guarded flight's mission and takeovers (guard_of), as the frame sends it


def _astar_plan(planner: Planner) -> tuple[Vec, ...]:
    """The A* path not yet walked by the reference (the planner's route; none outside A* mode)."""
    path, i = planner.route, planner.route_i
    if planner.mode.value != "A*" or not path:
        return ()
    return tuple(path[i:])


def _path_ahead(planner: Planner, pos: Vec | None) -> tuple[Vec, ...]:
    if pos is None or planner.ref is None:
        return ()
    return tuple(planner.path_ahead(pos))


def guard_of(m: FlightMachine) -> dict[str, Any] | None:
    """A guarded flight as the page draws it (None: not guarded): the mission's legs (each item that flies
    somewhere: its seq on the vehicle and its point), the item the vehicle flies to (MISSION_CURRENT), the path the
    guard watches ahead of the vehicle while the autopilot flies (its watch distance of the predicted path), and
    each takeover: where the vehicle was when it began, where the path was blocked and by what, the rejoin point,
    and where it handed back and to which item (None while it lasts, or when it never did)."""
    g = m.guard
    if g is None:
        return None
    current = m.vehicle.mission_current
    watched: list[Vec] = []
    if m.phase.value == "guarding" and m.position is not None:
        seq = current if current is not None else g.steps[0].seq
        watched = [p.at for p in g.predicted_path(m.position, seq, g.watch_m(math.hypot(*m.velocity)))]
    takeovers = []
    for k, d in enumerate(g.takeovers):
        back = g.handbacks[k] if k < len(g.handbacks) else None
        takeovers.append({"began": _pts([d.vehicle_at])[0], "blocked": _pts([d.blocked.at])[0], "by": d.blocked.by,
                          "rejoin": _pts([g.avoiding.rejoin if g.avoiding is not None and back is None
                                          and k == len(g.takeovers) - 1 else d.rejoin])[0],
                          "ended": None if back is None else _pts([back.at])[0],
                          "to": None if back is None else back.seq, "t": _r(d.t_s)})
    return {"items": [[s.seq, _r(s.point[0]), _r(s.point[1])] for s in g.steps if s.point is not None],
            "current": current, "resume": g.resume_seq, "watched": _pts(watched), "takeovers": takeovers,
            "reached": list(m.vehicle.items_reached)}


def view_of(m: FlightMachine) -> FlightView:
    """The flight machine as the page shows it (read between two inputs, on the machine's thread)."""
    sp = None
    if m.setpoint is not None and m.anchor is not None:
        (sx, sy), (ax, ay, _) = m.mission.start, m.anchor
        s = m.setpoint
        sp = (s.north_m - ax + sx, s.east_m - ay + sy, s.vn_m_s, s.ve_m_s, s.mode)
    p = m.planner
    path, plan = _path_ahead(p, m.position), _astar_plan(p)
    if m.guard is not None and m.phase not in TAKEN_OVER:  # the autopilot flies: the last takeover's plan is no
        sp, path, plan = None, (), ()  # path of the vehicle's, nor its last hold a target (the legs are)
    return FlightView(m._t, m.phase.value, p, p.mode.value, m.position, m.yaw_rad, m.altitude_m, m.velocity,
                      m.mode, sp, path, plan, min(p.wp, len(p.waypoints)),
                      m.record.airborne, m.record.events, m.obstacle_time(m._t), guard_of(m))


def view_of_planner(t_s: float, planner: Planner, out: PlannerOutput, position: Sequence[float],
                    yaw_rad: float = 0.0, track: Sequence[tuple[float, float, float]] = (),
                    events: Sequence[tuple[float, str]] = ()) -> FlightView:
    """One planner step as the page shows it (an ideal vehicle at `position`, the target as its setpoint)."""
    pos = (float(position[0]), float(position[1]))
    return FlightView(t_s, "planning", planner, out.mode.value, pos, yaw_rad,
                      setpoint=(out.target[0], out.target[1], 0.0, 0.0, out.mode.value), path=tuple(out.path),
                      plan=_astar_plan(planner), waypoint_index=out.waypoint_index, track=track, events=events)


class ScanReader:
    """The A* scan, whatever form the planner's statistics give it in: (cells expanded, new cells).

    - a boolean mask (`scanned` as an array, today's PlannerStats when the planner keeps it; or `scanned_mask`,
      `scan_mask`), full-size or coarse: the cells set since the last read, on the mask's own grid (its cell size
      is the map's extent over its shape). Before the first A* run `scanned` is still None: the count alone;
    - `scanned` a list of cells in expansion order: the new ones, on the memory's grid;
    - a count only (`cells_expanded`, or `scanned` as an int): the count, no cells.
    """

    def __init__(self, grid_shape: tuple[int, int], cell_m: float):
        self.grid_shape, self.cell_m = grid_shape, cell_m
        self._seen = 0  # list form: cells already read
        self._mask: np.ndarray | None = None  # mask form: the mask as last read

    def read(self, stats: Any) -> dict[str, Any]:
        """{"count": cells expanded, "shape": the scan's grid, "cell": its cell (m), "new": flat indices}."""
        scanned = getattr(stats, "scanned", None)
        mask = next((m for m in (getattr(stats, "scanned_mask", None), getattr(stats, "scan_mask", None), scanned)
                     if isinstance(m, np.ndarray) and m.ndim == 2), None)
        count = getattr(stats, "cells_expanded", None)
        out: dict[str, Any] = {"shape": list(self.grid_shape), "cell": self.cell_m, "new": []}
        if mask is not None:
            mask = mask.astype(bool, copy=False)
            if self._mask is None or self._mask.shape != mask.shape:
                self._mask = np.zeros_like(mask)
            out["new"] = np.flatnonzero(mask & ~self._mask).tolist()
            self._mask = mask.copy()
            out["shape"] = list(mask.shape)
            out["cell"] = self.cell_m * self.grid_shape[0] / mask.shape[0]
            count = count if count is not None else int(mask.sum())
        elif isinstance(scanned, Sequence) and not isinstance(scanned, str):
            if len(scanned) < self._seen:  # a new planner (a fresh flight): start again
                self._seen = 0
            ny = self.grid_shape[1]
            out["new"] = [int(i) * ny + int(j) for i, j in scanned[self._seen:]]
            self._seen = len(scanned)
            count = count if count is not None else len(scanned)
        elif isinstance(scanned, int | np.integer) and count is None:
            count = int(scanned)
        out["count"] = int(count or 0)
        return out


class Feed:
    """The frames of one flight: the map, then a delta each `step`. Pure: handed views, hands back dicts."""

    def __init__(self, mission: Mission, truth: bool, source: str = "fly"):
        self.mission, self.truth, self.source = mission, truth, source
        cfg = mission.planner
        grid = OccupancyGrid.empty(mission.world.bounds, cfg.cell_size)  # the memory's grid, as memory.py builds it
        self.grid_origin, self.cell_m, self.grid_shape = grid.origin, grid.cell_size, grid.shape
        self.scan = ScanReader(self.grid_shape, self.cell_m)
        self._hits = np.zeros(self.grid_shape, dtype=bool)
        self._inflated = np.zeros(self.grid_shape, dtype=bool)
        self._memory_version = -1
        # what was sent of the record, by keys that survive its thinning (issue 23.8 bounds it: a track of
        # TRACK_KEPT samples whose stride doubles, events whose middle goes): the newest sample's time, and the
        # number of events ever appended (the ones kept plus the record's `dropped`)
        self._track_t = -math.inf
        self._track_last: Vec | None = None
        self._events_seen = 0
        self._seq = 0
        # the moving obstacles the page draws where they are (with the truth only: they are never known)
        self._moving = [o.motion.to_geometry() for o in mission.world.obstacles if o.motion] if truth else []

    def map_frame(self) -> dict[str, Any]:
        m = self.mission
        obstacles = []
        for o in m.world.obstacles:
            if not (o.known or self.truth):
                continue  # not known and no truth to show: the page shows only what was sensed of it
            item: dict[str, Any] = {"known": o.known, "name": o.name or o.type,
                                    "below": o.height is not None and o.height < m.altitude}
            if isinstance(o, CircleObstacle):
                item.update(shape="circle", center=_pts([o.center])[0], radius=_r(o.radius))
            elif isinstance(o, BoxObstacle):
                (x0, y0), (x1, y1) = o.min, o.max
                item.update(shape="polygon", points=_pts([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]))
            else:
                item.update(shape="polygon", points=_pts(o.points))
            if o.motion is not None:  # drawn where it is at t = 0; each state frame says how far it has moved
                item.update(moving=True, way=_pts(o.motion.path) if o.motion.path else None,
                            velocity=_pts([o.motion.velocity])[0] if o.motion.velocity else None)
            obstacles.append(item)
        return {"type": "map", "mission": m.name, "description": m.description, "source": self.source,
                "bounds": _pts(m.world.bounds), "altitude": m.altitude, "start": _pts([m.start])[0],
                "waypoints": _pts(m.waypoints), "inflation_m": m.inflation_m, "truth": self.truth,
                "grid": {"origin": _pts([self.grid_origin])[0], "cell": self.cell_m, "shape": list(self.grid_shape)},
                "obstacles": obstacles}

    def step(self, v: FlightView) -> dict[str, Any]:
        """The "state" frame for this moment: the whole small state, and only what is new of the large."""
        self._seq += 1
        memory = v.planner.memory
        hits: list[int] = []
        inflated: list[int] = []
        hits_cleared: list[int] = []
        inflated_cleared: list[int] = []
        if memory.version != self._memory_version:  # a cell became occupied or free since the last frame
            self._memory_version = memory.version
            hits, hits_cleared = self._changed_cells(memory.hits.occupied, self._hits)
            inflated, inflated_cleared = self._changed_cells(memory.inflated.occupied, self._inflated)
        stats = v.planner.stats
        frame: dict[str, Any] = {
            "type": "state", "seq": self._seq, "full": False, "t": _r(v.t_s), "phase": v.phase, "mode": v.mode,
            "autopilot_mode": v.autopilot_mode, "waypoint": v.waypoint_index,
            "vehicle": None if v.position is None else {
                "x": _r(v.position[0]), "y": _r(v.position[1]), "yaw": _r(v.yaw_rad), "alt": _r(v.altitude_m),
                "vx": _r(v.velocity[0]), "vy": _r(v.velocity[1])},
            "setpoint": None if v.setpoint is None else {
                "x": _r(v.setpoint[0]), "y": _r(v.setpoint[1]), "vx": _r(v.setpoint[2]), "vy": _r(v.setpoint[3]),
                "mode": v.setpoint[4]},
            "path": _pts(v.path), "plan": _pts(v.plan),
            "cells": {"hits": hits, "inflated": inflated},
            # the cells the memory forgot since the last frame (later readings saw through them): the page erases them
            "cleared": {"hits": hits_cleared, "inflated": inflated_cleared},
            "scan": self.scan.read(stats),
            "stats": {"astar_runs": stats.astar_runs, "mode_switches": stats.mode_switches},
            "track": self._new_track(v.track),
            "events": [[_r(t), text] for t, text in self._new_events(v.events)],
        }
        if v.guard is not None:  # small: the legs, the current item, the watched path and the takeovers, whole
            frame["guard"] = v.guard
        if self._moving:  # each moving obstacle's offset from where the map frame drew it, in the map's order
            t = v.t_s if v.obstacle_t_s is None else v.obstacle_t_s
            frame["moving"] = [[_r(dx), _r(dy)] for dx, dy in (m.offset(t) for m in self._moving)]
        return frame

    @staticmethod
    def _changed_cells(now: np.ndarray, sent: np.ndarray) -> tuple[list[int], list[int]]:
        """The cells occupied now and not yet sent, and those sent that are free now (flat indices); `sent`
        is brought up to date."""
        now = np.asarray(now)
        new, gone = now & ~sent, sent & ~now
        sent[:] = now
        return np.flatnonzero(new).tolist(), np.flatnonzero(gone).tolist()

    def _new_events(self, events: Sequence[tuple[float, str]]) -> Sequence[tuple[float, str]]:
        """The events appended since the last frame: the newest ones, counted by every event ever appended (a
        capped record keeps its newest last and counts the ones it let go in `dropped`)."""
        seen = len(events) + getattr(events, "dropped", 0)
        new, self._events_seen = seen - self._events_seen, seen
        return events[len(events) - min(new, len(events)):] if new > 0 else []

    def _new_track(self, track: Sequence[tuple[float, float, float]]) -> list[list[float | None]]:
        """The samples newer than the last one sent, read back from the newest (a thinned track keeps the newest
        last, so no index into it stays valid)."""
        k = len(track)
        while k > 0 and track[k - 1][0] > self._track_t:
            k -= 1
        out = []
        for t, x, y in track[k:]:
            self._track_t = t
            if self._track_last is None or math.dist(self._track_last, (x, y)) >= TRACK_STEP_M:
                self._track_last = (x, y)
                out.append([_r(x), _r(y)])
        return out


def end_frame(t_s: float, phase: str, verdict: str) -> dict[str, Any]:
    return {"type": "end", "t": _r(t_s), "phase": phase, "verdict": verdict}


@dataclass
class Picture:
    """Every state frame so far folded into one: what a browser that connects mid-flight is sent first."""

    grid_shape: tuple[int, int]
    last: dict[str, Any] | None = None
    events: list[list[Any]] = field(default_factory=list)
    track: list[list[float | None]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.hits = np.zeros(self.grid_shape, dtype=bool)
        self.inflated = np.zeros(self.grid_shape, dtype=bool)
        self.scan: np.ndarray | None = None
        self.scan_cell: float | None = None

    def apply(self, frame: dict[str, Any]) -> None:
        if frame.get("type") != "state":
            return
        cleared = frame.get("cleared", {})
        self.hits.flat[cleared.get("hits", [])] = False
        self.inflated.flat[cleared.get("inflated", [])] = False
        self.hits.flat[frame["cells"]["hits"]] = True
        self.inflated.flat[frame["cells"]["inflated"]] = True
        scan = frame["scan"]
        shape = tuple(scan["shape"])
        if self.scan is None or self.scan.shape != shape:
            self.scan = np.zeros(shape, dtype=bool)
        self.scan.flat[scan["new"]] = True
        self.scan_cell = scan["cell"]
        self.events = (self.events + frame["events"])[-EVENTS_KEPT:]
        self.track += frame["track"]
        if len(self.track) > TRACK_KEPT:
            self.track = self.track[::2]
        self.last = frame

    def frame(self) -> dict[str, Any] | None:
        """A catch-up "state" frame (`full: true`), or None before the first state."""
        if self.last is None:
            return None
        scan = {**self.last["scan"], "new": np.flatnonzero(self.scan).tolist()}
        return {**self.last, "full": True, "scan": scan, "events": self.events, "track": self.track,
                "cells": {"hits": np.flatnonzero(self.hits).tolist(),
                          "inflated": np.flatnonzero(self.inflated).tolist()},
                "cleared": {"hits": [], "inflated": []}}
