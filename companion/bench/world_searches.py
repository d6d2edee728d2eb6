"""One grid search against world size: our compiled A*, pyastar2d and our D* Lite on the same full map.

The cases tools/bench_world_searches.py runs, each in a fresh process, and the table it writes into
docs/bench-worlds.md (its docstring says what is measured and how). Each world is a `square` world of
companion/bench/worlds.py; the grid is the one the full-map A* plans on with every obstacle known
(`peers.grid_problem`), and the search is its first leg. `one` runs the first search and, after a new
obstacle cuts its path, the second (D* Lite repairs; A* and pyastar2d search afresh).
"""

from __future__ import annotations

import resource
import statistics
import time

import numpy as np

from companion.bench import peers
from companion.planner.astar import compiled, warm_up
from companion.planner.dstar import DStarLite
from companion.world.geometry import Vec, path_length
from companion.world.load import load_mission

ALGORITHMS = ("astar", "pyastar2d", "dstar")
LABELS = {"astar": "our A* (compiled)", "pyastar2d": "pyastar2d", "dstar": "our D* Lite (pure Python)"}
CUT_RADIUS_M = 10.0  # the new obstacle that cuts the first path


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def one(mission_path: str, algorithm: str, cut: list[int] | None = None) -> dict:
    """Run one case in this process: the first search and the one after the cut. `cut`: the cells where the
    vehicle is and where the obstacle lands (i, j, i, j), from our A*'s run of the same world; without it our
    A* finds them here."""
    if algorithm == "astar":
        if compiled() is None:
            return {"skipped": "the compiled A* kernel is unavailable (numba missing or COMPANION_PURE_ASTAR=1)"}
        warm_up()
    if algorithm == "pyastar2d":
        why = peers.missing("pyastar2d")
        if why:
            return {"skipped": why}
        import pyastar2d  # noqa: F401, PLC0415 - the optional peer, imported in the baseline, not in the search
    base = _rss_mib()
    mission = load_mission(mission_path)
    problem = peers.grid_problem(mission)
    grid_rss = _rss_mib()
    occ, memory, leg = problem.occupied, problem.memory, problem.legs[0]

    def priced(path: list[tuple[int, int]] | None, start_point: Vec, goal_point: Vec) -> float | None:
        if path is None:
            return None
        grid = memory.inflated
        return round(path_length([start_point, *(grid.center_of(c) for c in path[1:-1]), goal_point]), 2)

    # 1. the first search
    t0 = time.perf_counter()
    if algorithm == "dstar":
        d = DStarLite(occ, leg.goal)
        r = d.replan(leg.start)
        first_s = time.perf_counter() - t0
        path, expanded = r.path, r.expanded
    else:
        run = peers.run_peer("ours" if algorithm == "astar" else "pyastar2d",
                             peers.GridProblem(occ, memory, [leg]), time.perf_counter)
        first_s = run.time_s
        path, expanded = (run.paths[0] if run.paths else None), run.cells_expanded
    out = {"mission": mission.name, "algorithm": algorithm, "cells": int(occ.size),
           "first_s": round(first_s, 5), "first_expanded": expanded,
           "first_path_m": priced(path, leg.start_point, leg.goal_point)}
    if path is None:
        out.update(failure="no path on the first search")
        return out
    # 2. the cut: the vehicle is a quarter along, a new obstacle lands on the middle of the path. The same
    # cut for every algorithm: the cells of our A*'s path (each process finds the same one)
    if cut is None:
        ref = path if algorithm == "astar" else peers.run_peer("ours", peers.GridProblem(occ, memory, [leg])).paths[0]
        cut = [*ref[len(ref) // 4], *ref[len(ref) // 2]]
    grid = memory.inflated
    at, mid = (int(cut[0]), int(cut[1])), (int(cut[2]), int(cut[3]))
    grid.stamp_discs(np.array([grid.center_of(mid)]), CUT_RADIUS_M + memory.grow_m)
    occ2 = np.ascontiguousarray(grid.window())
    changed = np.argwhere(occ2 != occ)
    at_point = grid.center_of(at)
    t0 = time.perf_counter()
    if algorithm == "dstar":
        r = d.replan(at, occ2, changed)
        cut_s = time.perf_counter() - t0
        path2, expanded2 = r.path, r.expanded
    else:
        run = peers.run_peer("ours" if algorithm == "astar" else "pyastar2d",
                             peers.GridProblem(occ2, memory, [peers.Leg(at, leg.goal, at_point, leg.goal_point)]),
                             time.perf_counter)
        cut_s = run.time_s
        path2, expanded2 = (run.paths[0] if run.paths else None), run.cells_expanded
    out.update(cut=[*at, *mid], cut_s=round(cut_s, 5), cut_expanded=expanded2,
               cut_path_m=priced(path2, at_point, leg.goal_point), cut_cells_changed=int(len(changed)),
               base_rss_mib=round(base, 1), grid_rss_mib=round(grid_rss, 1), peak_rss_mib=round(_rss_mib(), 1))
    return out


TIMED = ("first_s", "cut_s", "base_rss_mib", "grid_rss_mib", "peak_rss_mib")


def collapse(rows: list[dict]) -> list[dict]:
    """One row per (world, algorithm): the median of each timed column over its runs."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["size_m"], r["algorithm"]), []).append(r)
    out = []
    for _, group in sorted(groups.items(), key=lambda kv: (kv[0][0], ALGORITHMS.index(kv[0][1]))):
        done = [r for r in group if "first_s" in r and "failure" not in r]
        pick = dict(done[0] if done else group[0])
        for c in TIMED:
            vals = [r[c] for r in done if r.get(c) is not None]
            if vals:
                pick[c] = statistics.median(vals)
        pick["runs"] = len(done)
        out.append(pick)
    return out


def table(rows: list[dict]) -> str:
    head = ("| world | cells | algorithm | runs | first ms | expanded | path m | after cut ms | expanded | path m "
            "| base MiB | grid MiB | peak MiB | peak - grid MiB |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in collapse(rows):
        if "skipped" in r or "failure" in r:
            lines.append(f"| {r.get('mission', r['size_m'])} | {r.get('cells', '')} | {LABELS[r['algorithm']]} | 0 | "
                         f"{r.get('skipped') or r.get('failure')} |" + " |" * 10)
            continue
        exp1 = "n/a" if r["first_expanded"] is None else f"{r['first_expanded']:,}"
        exp2 = "n/a" if r["cut_expanded"] is None else f"{r['cut_expanded']:,}"
        lines.append(
            f"| {r['mission']} | {r['cells']:,} | {LABELS[r['algorithm']]} | {r['runs']} | {r['first_s'] * 1e3:.1f} | "
            f"{exp1} | {r['first_path_m']} | {r['cut_s'] * 1e3:.1f} | {exp2} | {r['cut_path_m']} | "
            f"{r['base_rss_mib']:.1f} | {r['grid_rss_mib']:.1f} | {r['peak_rss_mib']:.1f} | "
            f"{r['peak_rss_mib'] - r['grid_rss_mib']:.1f} |")
    return "\n".join(lines)


def notes(rows: list[dict]) -> list[str]:
    return sorted({f"{LABELS[r['algorithm']]} skipped: {r['skipped']}" for r in rows if "skipped" in r})
