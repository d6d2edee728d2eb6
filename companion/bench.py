"""`companion bench`: the paper's claims as numbers, the three planners side by side on the same maps.

For each mission and algorithm it runs the offline planner `--runs` times and reports the median
planning time (the planner's own time, not the sensor simulation around it) with cells expanded,
A* runs, path length and success, which are the same on every run (the planner is deterministic).
Ratios are against full-map A* measured in the same run, interleaved, so machine noise hits all alike.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

ALGORITHMS = ("hybrid", "astar", "apf")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="hybrid vs A* vs APF on the same maps: cells, time, path, success")
    p.add_argument("missions", nargs="*", help="mission files (default: every mission in ./missions)")
    p.add_argument("--runs", type=int, default=5, help="runs per mission and algorithm (median reported)")
    p.add_argument("--known-map", action="store_true", help="every obstacle known before take-off")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.set_defaults(func=run)


def bench_mission(path: str | Path, runs: int, known_map: bool = False) -> list[dict]:
    from companion.mission import load_mission
    from companion.offline import run_offline

    mission = load_mission(path)
    times: dict[str, list[float]] = {a: [] for a in ALGORITHMS}
    results = {}
    for _ in range(runs):
        for algorithm in ALGORITHMS:  # interleaved: a noisy moment costs every algorithm alike
            r = run_offline(mission.with_algorithm(algorithm), known_map=known_map, clock=time.perf_counter)
            times[algorithm].append(r.planning_time_s)
            results[algorithm] = r
    full = results["astar"]
    rows = []
    for algorithm in ALGORITHMS:
        r = results[algorithm]
        median = statistics.median(times[algorithm])
        rows.append({
            "mission": mission.name, "algorithm": algorithm, "reached": r.reached,
            "cells_expanded": r.cells_expanded, "astar_runs": r.astar_runs,
            "path_length_m": round(r.path_length_m, 2), "min_clearance_m": round(r.min_clearance_m, 3),
            "planning_time_ms_median": round(median * 1e3, 2),
            "cells_vs_astar": round(r.cells_expanded / full.cells_expanded, 3) if full.cells_expanded else None,
            "time_vs_astar": round(median / statistics.median(times["astar"]), 3),
            "runs": runs,
        })
    return rows


def run(args: argparse.Namespace) -> int:
    paths = args.missions or sorted(p for p in Path("missions").glob("*.json") if p.name != "schema.json")
    if not paths:
        print("companion: error: no missions given and none in ./missions")
        return 2
    if not args.json:
        print(f"{'mission':14} {'algorithm':9} {'reached':7} {'cells':>7} {'vs A*':>6} {'A* runs':>7} "
              f"{'path m':>7} {'time ms':>8} {'vs A*':>6}")
    for path in paths:
        for row in bench_mission(path, args.runs, args.known_map):
            if args.json:
                print(json.dumps(row))
            else:
                print(f"{row['mission']:14} {row['algorithm']:9} {str(row['reached']):7} {row['cells_expanded']:7d} "
                      f"{row['cells_vs_astar'] if row['cells_vs_astar'] is not None else '-':>6} "
                      f"{row['astar_runs']:7d} {row['path_length_m']:7.1f} {row['planning_time_ms_median']:8.2f} "
                      f"{row['time_vs_astar']:6.2f}")
    return 0
