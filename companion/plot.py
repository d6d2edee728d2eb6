"""Figures: the map from above, as the paper's figures 4-7 show it.

North (x) points up and east (y) to the right, as on a map. Obstacles are drawn true (solid) and
inflated by the vehicle radius + safety margin (dashed); known obstacles are hatched; a moving one
is drawn red where it stands at t = 0, the way it moves dashed; the cells A* expanded are grey; the
path is blue where APF produced it and orange where A* did.

Each figure states what happened: an obstacle is "known" only when the run had it on its map before take-off
(the mission's flag, or every one with --known-map); a flown track is coloured by the planner mode that produced
the path each setpoint lay on, not the mode at the moment the vehicle passed (the planner commits up to its
horizon ahead, so those differ by ~10 m); and a figure quotes one count of the A* work, the cells expanded as the
console summary and the report count them (a cell expanded in two runs counts twice; the grey area shows each once).
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle as CirclePatch  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from companion.outputs import clearance_text  # noqa: E402
from companion.world import geometry  # noqa: E402
from companion.world.mission import Mission  # noqa: E402

MODE_COLOURS = {"APF": "tab:blue", "A*": "tab:orange"}


def draw_map(ax: plt.Axes, mission: Mission) -> None:
    """Bounds, obstacles (true and inflated), start and waypoints, north up."""
    (x0, y0), (x1, y1) = mission.world.bounds
    ax.add_patch(PolygonPatch([(y0, x0), (y1, x0), (y1, x1), (y0, x1)], fill=False, ec="0.4", lw=1))
    shapes = mission.all_shapes()
    standing = set(map(id, geometry.standing_at(shapes, mission.altitude)))
    motions = mission.motions()
    for is_known, shape, motion in zip(mission.known_flags(), shapes, motions, strict=True):  # fence: known
        low = id(shape) not in standing
        if motion is not None:
            _draw_moving(ax, mission, shape, motion, low)
            continue
        style = {"fc": "0.85" if low else "0.3", "ec": "k", "alpha": 0.5 if low else 0.9,
                 "hatch": "//" if is_known else None}
        if isinstance(shape, geometry.Circle):
            cx, cy = shape.center
            ax.add_patch(CirclePatch((cy, cx), shape.radius, **style))
            if not low:
                ax.add_patch(CirclePatch((cy, cx), shape.radius + mission.inflation_m, fill=False,
                                         ls="--", ec="0.5", lw=0.8))
        else:
            ax.add_patch(PolygonPatch([(y, x) for x, y in shape.points], **style))
            if not low:
                _inflated_outline(ax, shape, mission.inflation_m)
    _legend_marks(ax, mission, shapes, standing)
    sx, sy = mission.start
    ax.plot(sy, sx, "g^", ms=10, label="start")
    wx = [w[0] for w in mission.waypoints]
    wy = [w[1] for w in mission.waypoints]
    ax.plot(wy, wx, "r*", ms=13, label="waypoints")
    for k, (x, y) in enumerate(mission.waypoints):
        ax.annotate(str(k + 1), (y, x), textcoords="offset points", xytext=(6, 6), fontsize=9, color="r")
    ax.set_xlim(y0 - 1, y1 + 1)
    ax.set_ylim(x0 - 1, x1 + 1)
    ax.set_aspect("equal")
    ax.set_xlabel("east y (m)")
    ax.set_ylabel("north x (m)")


def _legend_marks(ax: plt.Axes, mission: Mission, shapes: Sequence[geometry.Shape], standing: set[int]) -> None:
    """Legend entries for the map's marks, only for those the map shows (empty artists carry the labels)."""
    motions = mission.motions()
    kinds = {(id(s) in standing, known) for known, s, m in zip(mission.known_flags(), shapes, motions, strict=True)
             if m is None}
    if any(m is not None for m in motions):
        ways = [w for w, there in (("back and forth", any(m and m.path for m in motions)),
                                   ("at constant velocity", any(m and m.velocity for m in motions))) if there]
        ax.fill([], [], fc="tab:red", ec="darkred", alpha=0.5, label="moving obstacle, where it is at t = 0")
        ax.plot([], [], "--", color="tab:red", lw=1.2, label=f"its way ({', '.join(ways)})")
    if (True, False) in kinds:
        ax.fill([], [], fc="0.3", ec="k", alpha=0.9, label="obstacle (sensed in flight)")
    if (True, True) in kinds:
        ax.fill([], [], fc="0.3", ec="k", alpha=0.9, hatch="//", label="known obstacle (on the map before take-off)")
    if any(not up for up, _ in kinds):
        ax.fill([], [], fc="0.85", ec="k", alpha=0.5, label=f"below the flight altitude ({mission.altitude:g} m)")
    if any(up for up, _ in kinds):
        ax.plot([], [], "--", color="0.5", lw=0.8,
                label=f"inflated by radius + margin ({mission.inflation_m:.2f} m)")


def _draw_moving(ax: plt.Axes, mission: Mission, shape: geometry.Shape, motion: geometry.Motion, low: bool) -> None:
    """A moving obstacle where it stands at t = 0 and its way dashed: the path its reference point rides, or a
    ray along its velocity to the edge of the world."""
    style = {"fc": "tab:red", "ec": "darkred", "alpha": 0.25 if low else 0.5}
    if isinstance(shape, geometry.Circle):
        ax.add_patch(CirclePatch((shape.center[1], shape.center[0]), shape.radius, **style))
    else:
        ax.add_patch(PolygonPatch([(y, x) for x, y in shape.points], **style))
    if motion.path:
        way = np.asarray(motion.path, dtype=float)
    else:
        (bx0, by0), (bx1, by1) = shape.bbox
        (x0, y0), (x1, y1) = mission.world.bounds
        centre = np.array([(bx0 + bx1) / 2.0, (by0 + by1) / 2.0])
        reach = float(np.hypot(x1 - x0, y1 - y0))  # far enough to leave the world
        v = np.asarray(motion.velocity, dtype=float)
        way = np.array([centre, centre + v / np.hypot(*v) * reach])
        ax.annotate("", (way[0, 1] + v[1] / np.hypot(*v) * 3.0, way[0, 0] + v[0] / np.hypot(*v) * 3.0),
                    (way[0, 1], way[0, 0]), arrowprops={"arrowstyle": "->", "color": "tab:red"})
    ax.plot(way[:, 1], way[:, 0], "--", color="tab:red", lw=1.2)


def _inflated_outline(ax: plt.Axes, shape: geometry.Polygon, inflation: float) -> None:
    (bx0, by0), (bx1, by1) = shape.bbox
    pad = inflation + 1.0
    xs, ys = np.meshgrid(np.linspace(bx0 - pad, bx1 + pad, 120), np.linspace(by0 - pad, by1 + pad, 120),
                         indexing="ij")
    ax.contour(ys, xs, shape.distances(xs, ys), levels=[inflation], colors="0.5", linestyles="--",
               linewidths=0.8)


SCANNED_LABEL = "cells A* expanded"  # no count here: the title's is the figure's one count (see the docstring)


def draw_scanned(ax: plt.Axes, mission: Mission, mask: np.ndarray | None) -> None:
    """The cells A* expanded, grey, as in the paper's figures: `mask` is over the planner's grid
    (`PlannerStats.scanned`), None when the planner was not asked to keep it."""
    if mask is None or not mask.any():
        return
    grid = geometry.OccupancyGrid.empty(mission.world.bounds, mission.planner.cell_size)
    if mask.shape != grid.shape:
        raise ValueError(f"scanned mask is {mask.shape}, the mission's grid {grid.shape}")
    idx = np.argwhere(mask)
    lo, hi = idx.min(axis=0), idx.max(axis=0) + 1  # an image of the scanned cells' box only
    mask = mask[lo[0]:hi[0], lo[1]:hi[1]]
    c = grid.cell_size
    x0, y0 = grid.origin[0] + lo[0] * c, grid.origin[1] + lo[1] * c
    extent = (y0, y0 + mask.shape[1] * c, x0, x0 + mask.shape[0] * c)
    ax.imshow(np.where(mask, 1.0, np.nan), origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=2.5,
              alpha=0.6, interpolation="nearest")
    ax.plot([], [], "s", color="0.7", label=SCANNED_LABEL)


def draw_path(ax: plt.Axes, path: Sequence[Sequence[float]], modes: Sequence[str], label: str = "path",
              lw: float = 2.0) -> None:
    """The path, coloured by the planner mode that produced each part."""
    pts = np.asarray(path, dtype=float).reshape(-1, 2)
    seen = set()
    start = 0
    for k in range(1, len(pts) + 1):
        if k == len(pts) or modes[k] != modes[start]:
            mode = modes[start]
            colour = MODE_COLOURS.get(mode, "tab:purple")
            tag = f"{label} ({mode})" if mode not in seen else None
            seen.add(mode)
            seg = pts[max(start - 1, 0):k]
            ax.plot(seg[:, 1], seg[:, 0], "-", color=colour, lw=lw, label=tag)
            start = k


def save(fig: plt.Figure, out: str | Path, tight_layout: bool = True, **savefig) -> Path:
    """Write a figure (PNG or SVG by the file's suffix), making its folder; frees the figure."""
    if tight_layout:
        fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    savefig.setdefault("bbox_inches", "tight")  # a legend outside the axes stays in the picture
    fig.savefig(out, dpi=savefig.pop("dpi", 110), **savefig)
    plt.close(fig)
    return out


def as_run(mission: Mission, known_map: bool) -> Mission:
    """The mission as the run knew it: with --known-map every standing obstacle is on its map (hatched, "known")."""
    return mission.with_known_map() if known_map else mission


def a_star_work(astar_runs: int, cells_expanded: int) -> str:
    """The figure's one count of the A* work, in the console summary's words."""
    return f"A* runs {astar_runs}, cells expanded {cells_expanded}"


# how far along the planner's trace a setpoint may match ahead of the previous match, in planner horizons: past the
# stretch a cut-back discards (up to a horizon and three steps), short of any way back over the same ground
MATCH_HORIZONS = 3.0


def modes_as_produced(track: Sequence[tuple[float, float, float, str]], trace: Sequence[tuple[float, float, str]],
                      setpoints: Sequence[tuple[float, float, float]] | None, reach_m: float) -> list[str]:
    """The planner mode that produced what the vehicle flew, at each point of `track`.

    `track` [(t_s, x, y, mode)] is the flight record's, its mode the planner's as the vehicle passed (HOLD where it
    held); `trace` [(x, y, mode)] the reference points in the order the planner produced them, each with the mode
    that produced it (`PlannerStats.trace`); `setpoints` [(t_s, x, y)] as sent (None: the track's own positions
    stand in, a tracking lag behind). Each setpoint is matched to the nearest trace point at most `reach_m` of trace
    ahead of the previous match (the trace is flown in order), and each track point takes the mode of the last
    setpoint sent at or before its time. HOLD stays HOLD: those setpoints held the vehicle where it was."""
    if not track or not trace:
        return [m for *_, m in track]
    produced: list[str] = []
    for *_, mode in trace:  # the point that ends a leg is stamped DONE (or FAILED): the mode before produced it
        produced.append(mode if mode in MODE_COLOURS or not produced else produced[-1])
    xy = np.asarray([(x, y) for x, y, _ in trace], dtype=float)
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    points = setpoints if setpoints is not None else [(t, x, y) for t, x, y, _ in track]
    times, modes, k = [], [], 0
    for t_s, x, y in points:
        hi = int(np.searchsorted(along, along[k] + reach_m, side="right"))
        k += int(np.argmin(np.hypot(xy[k:hi, 0] - x, xy[k:hi, 1] - y)))
        times.append(t_s)
        modes.append(produced[k])
    out = []
    for t_s, _, _, mode in track:
        i = bisect.bisect_right(times, t_s) - 1
        out.append(mode if mode == "HOLD" or i < 0 else modes[i])
    return out


def plot_plan(mission: Mission, result, out: str | Path, known_map: bool = False) -> Path:
    """One figure of an offline plan (`companion plan --plot`); `known_map` as the plan was run."""
    fig, ax = plt.subplots(figsize=(10.5, 7.5))
    draw_scanned(ax, mission, result.scanned)
    draw_map(ax, as_run(mission, known_map))
    draw_path(ax, result.path, result.modes)  # the ideal vehicle is at the reference: each point's own mode
    verdict = "reached" if result.reached else f"FAILED: {result.failure}"
    ax.set_title(f"{mission.name} - {result.algorithm}{', known map' if known_map else ''}: {verdict}\n"
                 f"path {result.path_length_m:.1f} m, min clearance {clearance_text(result.min_clearance_m)}, "
                 f"{a_star_work(result.astar_runs, result.cells_expanded)}", fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, framealpha=0.85)  # never over the map
    return save(fig, out)


def plot_flight(mission: Mission, controller, out: str | Path) -> Path:
    """The flown track over the map (`companion fly --plot`), coloured by the mode that produced it.

    `controller` is the flight machine after the flight. The title's path and clearance are the report's
    (flight/report.py defines them, a layer above this one: tests/test_plot.py holds the two equal)."""
    rec, stats = controller.record, controller.planner.stats
    fig, ax = plt.subplots(figsize=(10.5, 7.5))
    draw_scanned(ax, mission, stats.scanned)
    draw_map(ax, as_run(mission, controller.options.known_map))
    modes = modes_as_produced(rec.track, stats.trace, None, MATCH_HORIZONS * controller.planner.replan_horizon)
    draw_path(ax, [(x, y) for _, x, y, _ in rec.track], modes, label="flown")
    for _, x, y in rec.holds:
        ax.plot(y, x, "kx", ms=9)
    # rounded to the millimetre first, as the report is, so that the title reads as the summary printed above it
    length = round(geometry.path_length([(x, y) for _, x, y, _ in rec.track]), 3)
    clearance = controller.obstacles.min_clearance_m
    clearance = round(clearance, 3) if np.isfinite(clearance) else None
    ax.set_title(f"{mission.name}: flown track ({controller.phase.value})\n"
                 f"path {length:.1f} m, min clearance {clearance_text(clearance)}, "
                 f"{a_star_work(stats.astar_runs, stats.cells_expanded)}", fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, framealpha=0.85)  # never over the map
    return save(fig, out)


def plot_replay(mission: Mission, replay, out: str | Path, title: str = "") -> Path:
    """A replayed flight (`companion replay --plot`): the map from above, and north/east against time.

    `replay` is a `companion.replay.summary.PlotView` (duck-typed here so plot.py does not import the replay):
    `track` [(t, x, y, mode)] while the companion flew, `positions` [(t, x, y)] from arming on,
    `setpoints` [(t, x, y)] as sent, `planned` [(x, y, mode)] the planner's reference path,
    `scanned` the mask of the cells A* expanded (or None), `holds` [(t, x, y)], `phases` [(t, label)]; all in
    the mission frame; `known_map` as the flight was flown, `horizon_m` the planner's replan horizon.
    """
    fig = plt.figure(figsize=(10.0, 12.0))
    grid = fig.add_gridspec(3, 1, height_ratios=[3.2, 1, 1], hspace=0.32)
    ax = fig.add_subplot(grid[0])
    draw_scanned(ax, mission, replay.scanned)
    draw_map(ax, as_run(mission, replay.known_map))
    if replay.positions:  # climb and landing too, thin: the vehicle was not under the planner then
        p = np.asarray([(x, y) for _, x, y in replay.positions])
        ax.plot(p[:, 1], p[:, 0], "-", color="0.55", lw=0.8, label="flown outside offboard")
    modes = modes_as_produced(replay.track, replay.planned, replay.setpoints, MATCH_HORIZONS * replay.horizon_m)
    if replay.track:
        draw_path(ax, [(x, y) for _, x, y, _ in replay.track], modes, label="flown", lw=2.4)
    if replay.planned:  # on top, thin: where the flown path left the plan shows
        q = np.asarray([(x, y) for x, y, _ in replay.planned])
        ax.plot(q[:, 1], q[:, 0], ":", color="k", lw=1.1, label="planned (planner reference)")
    for k, (_, x, y) in enumerate(replay.holds):
        ax.plot(y, x, "kX", ms=10, label="held (stale readings)" if k == 0 else None)
    ax.set_title(title or f"{mission.name}: replay", fontsize=10)
    # outside the map, so it never hides a waypoint or an obstacle
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, framealpha=0.85)

    # below: where it was and where it was told to go, against time, shaded by the mode that produced it
    shade = {"A*": ("tab:orange", "A* leg"), "HOLD": ("0.6", "holding")}
    for row, (axis, name) in enumerate(((0, "north x (m)"), (1, "east y (m)"))):
        tax = fig.add_subplot(grid[row + 1])
        if replay.positions:
            t = [s[0] for s in replay.positions]
            tax.plot(t, [s[1 + axis] for s in replay.positions], "-", color="tab:blue", lw=1.4, label="position")
        if replay.setpoints:
            t = [s[0] for s in replay.setpoints]
            tax.plot(t, [s[1 + axis] for s in replay.setpoints], "--", color="tab:red", lw=1.0, label="setpoint sent")
        labelled = set()
        start = 0
        track = replay.track
        for k in range(1, len(track) + 1):
            if k == len(track) or modes[k] != modes[start]:
                mode = modes[start]
                if mode in shade:
                    colour, text = shade[mode]
                    tax.axvspan(track[start][0], track[k - 1][0], color=colour, alpha=0.25,
                                label=text if mode not in labelled else None)
                    labelled.add(mode)
                start = k
        for t_s, label in _merge_marks(replay.phases):
            tax.axvline(t_s, color="0.3", ls=":", lw=0.8)
            if row == 0:
                tax.annotate(label, (t_s, 1.0), xycoords=("data", "axes fraction"), xytext=(2, -4),
                             textcoords="offset points", fontsize=7, rotation=90, va="top", color="0.25")
        tax.set_ylabel(name)
        tax.grid(alpha=0.3)
        tax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, framealpha=0.85)
        if row == 1:
            tax.set_xlabel("vehicle time since the flight started (s)")
    return save(fig, out, tight_layout=False, dpi=100, bbox_inches="tight")


def _merge_marks(marks: Sequence[tuple[float, str]]) -> list[tuple[float, str]]:
    """Phase marks closer than 2 % of the time span share one line, so their labels do not overprint."""
    if not marks:
        return []
    ordered = sorted(marks)
    near = 0.02 * max(ordered[-1][0] - ordered[0][0], 1e-9)
    out = [ordered[0]]
    for t_s, label in ordered[1:]:
        if t_s - out[-1][0] < near:
            out[-1] = (out[-1][0], f"{out[-1][1]}, {label}")
        else:
            out.append((t_s, label))
    return out
