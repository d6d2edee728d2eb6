"""One grid search against world size: our compiled A*, pyastar2d and our D* Lite on the same full map.

    python tools/bench_world_searches.py                          # 250 500 1000 2000 m, 3 runs each
    python tools/bench_world_searches.py --sizes 250 500 --repeat 1 --no-docs

Issue 10 asks for time and memory against world size for ours, pyastar2d and D* Lite. Each world is a
`square` world of tools/worlds.py (50 obstacles a km^2, the 2 km one is `world-2km`), at its 0.5 m
cells (250 m: 0.25 M cells .. 2 km: 16 M). The grid is the one the full-map A* plans on with every
obstacle known: `peers.grid_problem` (the obstacles rasterised into `ObstacleMemory.inflated`, grown
by radius + margin + half a cell diagonal), one dense bool array of the whole world; the search is its
first leg, the start to waypoint 1 (0.76 of the world's side, corner to far quadrant).

Each algorithm then does, in its own fresh process:
1. `first`: the search start -> goal on that grid;
2. `after cut`: a new obstacle (a disc of 10 m, inflated as the planner would) lands on the middle of
   the first path while the vehicle has flown a quarter of it; the search from there to the goal.
   D* Lite repairs its first search (told the changed cells); A* and pyastar2d search afresh.
The times are the searches' own (`peers.run_peer`'s clock: pyastar2d's float weights are made before
it starts, as ours gets the bool grid as it is); the compiled kernel's JIT is loaded on a 3 x 3 grid
first, so `first` includes its sizing of its state to the grid, not the compile. Memory: the process's
RSS after the imports (`base`), after the grid is built (`grid`), and its peak (ru_maxrss) at the end;
`peak - grid` is what the searches added. Each case runs `--repeat` times in fresh processes,
interleaved (every world and algorithm once, then again), and the table shows the medians.

Path lengths are priced under our cost model (the polyline through the cell centres): pyastar2d cuts
corners and prices a diagonal as a straight move, so its path is longer under ours.

Writes a section of docs/bench-worlds.md (between its own markers; the rest is kept) and
docs/bench-worlds-searches.png unless --no-docs. A peer that is not installed is skipped with a note.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
ALGORITHMS = ("astar", "pyastar2d", "dstar")
LABELS = {"astar": "our A* (compiled)", "pyastar2d": "pyastar2d", "dstar": "our D* Lite (pure Python)"}
CUT_RADIUS_M = 10.0  # the new obstacle that cuts the first path


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def one(mission_path: str, algorithm: str, cut: list[int] | None = None) -> dict:
    """Run one case in this process: the first search and the one after the cut. `cut`: the cells where the
    vehicle is and where the obstacle lands (i, j, i, j), from our A*'s run of the same world; without it our
    A* finds them here."""
    import numpy as np

    from companion.commands.bench import peers
    from companion.planner.astar import compiled, warm_up
    from companion.planner.dstar import DStarLite
    from companion.world.geometry import Vec, path_length
    from companion.world.load import load_mission

    if algorithm == "astar":
        if compiled() is None:
            return {"skipped": "the compiled A* kernel is unavailable (numba missing or COMPANION_PURE_ASTAR=1)"}
        warm_up()
    if algorithm == "pyastar2d":
        why = peers.missing("pyastar2d")
        if why:
            return {"skipped": why}
        import pyastar2d  # noqa: F401  (its import in the baseline, not in the search)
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


def run_case(mission: Path, algorithm: str, timeout_s: float, cut: list[int] | None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    extra = ["--cut", *map(str, cut)] if cut else []
    try:
        out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--one", str(mission), algorithm, *extra],
                             env=env, capture_output=True, text=True, timeout=timeout_s, cwd=str(ROOT))
    except subprocess.TimeoutExpired:
        return {"algorithm": algorithm, "failure": f"timed out after {timeout_s:.0f} s"}
    if out.returncode != 0:
        return {"algorithm": algorithm, "failure": (out.stderr.strip().splitlines() or ["no output"])[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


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


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in collapse(rows) if "first_s" in r and "failure" not in r]
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.6))
    colours = {"astar": "tab:blue", "pyastar2d": "tab:orange", "dstar": "tab:green"}
    for alg in ALGORITHMS:
        pts = sorted((r["cells"], r) for r in rows if r["algorithm"] == alg)
        if not pts:
            continue
        xs = [c for c, _ in pts]
        a.plot(xs, [r["first_s"] * 1e3 for _, r in pts], "o-", color=colours[alg], label=f"{LABELS[alg]}: first search")
        a.plot(xs, [r["cut_s"] * 1e3 for _, r in pts], "s--", color=colours[alg],
               label=f"{LABELS[alg]}: after the cut ({'repair' if alg == 'dstar' else 'afresh'})")
        b.plot(xs, [max(r["peak_rss_mib"] - r["grid_rss_mib"], 0.1) for _, r in pts], "o-", color=colours[alg],
               label=f"{LABELS[alg]}: peak RSS - RSS with the grid built")
    if rows:
        pts = sorted((r["cells"], r["grid_rss_mib"] - r["base_rss_mib"]) for r in rows if r["algorithm"] == "astar")
        if pts:
            b.plot([c for c, _ in pts], [max(m, 0.1) for _, m in pts], "k:",
                   label="the grid problem itself (grid - base)")
    a.set(xscale="log", yscale="log", xlabel="cells in the world (0.5 m cells)", ylabel="search time, ms (median)")
    b.set(xscale="log", yscale="log", xlabel="cells in the world (0.5 m cells)", ylabel="memory the searches add, MiB")
    for ax in (a, b):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("One search start -> waypoint 1 on the full known map, against world size "
                 "(tools/bench_world_searches.py; shared 2-core machine)", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


BEGIN, END = "<!-- searches: tools/bench_world_searches.py -->", "<!-- end of searches -->"


def write_docs(rows: list[dict], how: str, notes: list[str]) -> None:
    """docs/bench-worlds-searches.png and this script's section of docs/bench-worlds.md (the rest is kept)."""
    plot(rows, ROOT / "docs" / "bench-worlds-searches.png")
    md = ROOT / "docs" / "bench-worlds.md"
    note = "".join(f"\nNote: {n}\n" for n in notes)
    sys.path.insert(0, str(HERE))
    from bench_worlds import write_block

    write_block(md, BEGIN, END, f"`python tools/bench_world_searches.py {how}`\n\n{table(rows)}\n{note}")
    print(f"wrote {md} and docs/bench-worlds-searches.png")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--one", nargs=2, metavar=("MISSION", "ALGORITHM"), help=argparse.SUPPRESS)
    ap.add_argument("--cut", nargs=4, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--sizes", nargs="+", type=float, default=[250.0, 500.0, 1000.0, 2000.0],
                    help="world sides, m (default 250 500 1000 2000)")
    ap.add_argument("--algorithms", nargs="+", default=list(ALGORITHMS), choices=ALGORITHMS)
    ap.add_argument("--repeat", type=int, default=3, help="fresh-process runs of each case (default 3)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds for one case (default 300)")
    ap.add_argument("--json", type=Path, help="also write the rows, one JSON object a line")
    ap.add_argument("--from-json", type=Path, help="write the docs from rows saved by --json, running nothing")
    ap.add_argument("--no-docs", action="store_true", help="print the table, do not write the docs")
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(*args.one, args.cut)))
        return 0
    if args.from_json:
        rows = [json.loads(line) for line in args.from_json.read_text().splitlines() if line.startswith("{")]
        write_docs(rows, f"(rows of {args.from_json.name})", _notes(rows))
        return 0
    if any(s <= 100 for s in args.sizes) or args.repeat < 1:
        print(f"bench_world_searches: error: --sizes must be over 100 m and --repeat >= 1 "
              f"(got {args.sizes}, {args.repeat})", file=sys.stderr)
        return 2
    sys.path.insert(0, str(HERE))
    from bench_worlds import worlds  # the sweep's own worlds, made the same way

    rows = []
    cuts: dict[float, list[int]] = {}  # per world, from our A*'s first run: the same cut for every algorithm
    with tempfile.TemporaryDirectory() as tmp:
        cases = worlds(args.sizes, False, Path(tmp))
        for _ in range(args.repeat):  # interleaved: a noisy moment of the shared machine hits every case alike
            for _, path, size in cases:
                for algorithm in args.algorithms:
                    r = run_case(path, algorithm, args.timeout, cuts.get(size))
                    if "cut" in r:
                        cuts.setdefault(size, r["cut"])
                    r.update(size_m=size, algorithm=algorithm)
                    r.setdefault("mission", path.stem)
                    rows.append(r)
                    print(json.dumps(r), flush=True)
    if args.json:
        args.json.write_text("".join(json.dumps(r) + "\n" for r in rows))
    if args.no_docs:
        print(table(rows))
    else:
        write_docs(rows, " ".join(argv if argv is not None else sys.argv[1:]), _notes(rows))
    return 0


def _notes(rows: list[dict]) -> list[str]:
    return sorted({f"{LABELS[r['algorithm']]} skipped: {r['skipped']}" for r in rows if "skipped" in r})


if __name__ == "__main__":
    sys.exit(main())
