"""Planning cost against world size: `companion plan` (hybrid and full-map A*) on generated kilometre worlds.

    python tools/bench_worlds.py                       # the 2 km world, the 10 km corridor, the sweep
    python tools/bench_worlds.py --before /work/main   # the same cases with another checkout too, side by side
    python tools/bench_worlds.py --sweep 250 500 1000 2000 --no-corridor --json out.jsonl

Each case runs in a fresh process (`--one`), so its peak memory is its own: the process's peak RSS
(ru_maxrss) and, beside it, the RSS after the imports, before the mission is loaded (the interpreter,
numpy, pydantic). Then (unless --no-command) `companion plan MISSION --algorithm A` itself runs in another
fresh process, as a user runs it: the cmd_* columns are its wall time from spawn to exit, its CPU time
(user + system, the compile thread's included: less hurt by the machine's load than wall time), the
planning time it prints and its peak RSS (wait4's ru_maxrss). Wall time is `run_offline` end to end
(planner, sensor and collision checks, clearance);
planning time is the planner's own (`PlanResult.planning_time_s`). Each A* run is timed where the
planner calls it (`_astar_in_window`, or `astar` in a checkout without it: the window's copy plus the
search). The worlds come from companion/bench/worlds.py: `square` worlds at 50 obstacles a km^2 for the sweep
(2 km: the issue's 200 obstacles), and the 10 km corridor at 0.5 m cells.

Writes docs/bench-worlds.md (the tables) and docs/bench-worlds.png (time and memory against world
size) unless --no-docs. The machine is shared: read ratios side by side, not absolute figures;
`--repeat N` runs each case N times, interleaved, and the table and plot show the median run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DENSITY_PER_KM2 = 50  # obstacles a square km in the sweep: the 2 km world's 200


def one(mission_path: str, algorithm: str) -> dict:
    """Run one case in this process (imports from whichever checkout PYTHONPATH points at)."""
    try:  # the module whose A* calls are timed: planner/search.py, or hybrid.py in a checkout before it
        from companion.planner import search as hybrid
    except ImportError:
        from companion.planner import hybrid
    from companion.planner.offline import run_offline
    from companion.world.load import load_mission

    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    runs: list[float] = []
    name = "_astar_in_window" if hasattr(hybrid, "_astar_in_window") else "astar"
    inner = getattr(hybrid, name)

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            runs.append(time.perf_counter() - t0)

    setattr(hybrid, name, timed)
    planners = []
    import companion.planner.offline as offline

    class Recorded(offline.Planner):  # keeps the planner, to read its obstacle memory afterwards
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            planners.append(self)

    offline.Planner = Recorded
    m = load_mission(mission_path).with_algorithm(algorithm)
    t0, c0 = time.perf_counter(), time.process_time()
    r = run_offline(m, clock=time.perf_counter)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    mem = planners[0].memory
    # the forgetting memory's evidence and marking points are tiled grids too (absent in older memories)
    grids = [mem.hits, mem.inflated, *(g for g in (getattr(mem, "evidence", None), getattr(mem, "_marked_at", None))
                                       if g is not None)]
    grid_bytes = sum(g.nbytes if hasattr(g, "tiles") else g.occupied.nbytes for g in grids)
    return {
        "mission": m.name, "algorithm": algorithm, "reached": r.reached, "failure": r.failure,
        "cells": mem.inflated.shape[0] * mem.inflated.shape[1], "path_m": round(r.path_length_m, 1),
        "steps": r.steps, "coasted_steps": getattr(r, "coasted_steps", 0), "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3), "planning_s": round(r.planning_time_s, 3),
        "astar_runs": r.astar_runs, "astar_calls": len(runs), "cells_expanded": r.cells_expanded,
        "astar_median_ms": round(statistics.median(runs) * 1e3, 2) if runs else None,
        "astar_max_ms": round(max(runs) * 1e3, 2) if runs else None,
        "grid_mib": round(grid_bytes / 2**20, 2),
        "base_rss_mib": round(base_rss, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
    }


def run_case(mission: Path, algorithm: str, checkout: Path, timeout_s: float, extra_env: dict | None = None,
             command: bool = True) -> dict:
    env = dict(os.environ, PYTHONPATH=str(checkout), **(extra_env or {}))
    try:
        out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--one", str(mission), algorithm],
                             env=env, capture_output=True, text=True, timeout=timeout_s, cwd=str(checkout))
    except subprocess.TimeoutExpired:
        return {"mission": mission.stem, "algorithm": algorithm, "failure": f"timed out after {timeout_s:.0f} s"}
    if out.returncode != 0:
        return {"mission": mission.stem, "algorithm": algorithm, "failure": out.stderr.strip().splitlines()[-1]}
    row = json.loads(out.stdout.strip().splitlines()[-1])
    if command:
        row.update(run_command(mission, algorithm, env, checkout, timeout_s))
    return row


def run_command(mission: Path, algorithm: str, env: dict, checkout: Path, timeout_s: float) -> dict:
    """`companion plan MISSION` itself, as a user runs it, in a fresh process: its wall time from the spawn to
    the exit (the interpreter's start, the imports, numba's cache load, the run, the printing), the planning
    time it prints and the process's own peak RSS (its ru_maxrss, from wait4)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "companion", "plan", str(mission), "--algorithm", algorithm],
                            env=env, cwd=str(checkout), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    killer = threading.Timer(timeout_s, proc.kill)  # a run past the timeout is ended by its own pid
    killer.start()
    try:
        stdout = proc.stdout.read()  # to the end: the child closes it as it exits
        _, status, usage = os.wait4(proc.pid, 0)  # reaped here, not by Popen: its own rusage, not the children's sum
    finally:
        killer.cancel()
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stdout.close()
    if proc.returncode < 0:
        return {"cmd_failure": f"ended by signal {-proc.returncode} (timeout {timeout_s:.0f} s)"}
    planning = re.search(r"planning time ([0-9.]+) ms", stdout)
    return {"cmd_wall_s": round(wall, 3), "cmd_cpu_s": round(usage.ru_utime + usage.ru_stime, 3),
            "cmd_exit": proc.returncode,
            "cmd_planning_s": round(float(planning.group(1)) / 1e3, 3) if planning else None,
            "cmd_peak_rss_mib": round(usage.ru_maxrss / 1024.0, 1)}


def worlds(sweep: list[float], corridor: bool, tmp: Path) -> list[tuple[str, Path, float | None]]:
    # here, not at the top: a --one run must import companion from the checkout PYTHONPATH names (--before)
    sys.path.insert(0, str(ROOT))
    from companion.bench import worlds as w

    out = []
    for size in sweep:
        n = int(round(DENSITY_PER_KM2 * (size / 1000.0) ** 2))
        doc = w.world_2km() if size == 2000 else w.square(size, n, name=f"square-{int(size)}m-{n}")
        path = tmp / f"{doc['name']}.json"
        path.write_text(json.dumps(doc))
        out.append(("sweep", path, size))
    if corridor:
        path = tmp / "corridor-10km.json"
        path.write_text(json.dumps(w.corridor()))
        out.append(("corridor", path, 10_000.0))
    return out


# cmd_*: `companion plan` itself (run_command); the rest: run_offline in the --one process (one())
COLUMNS = ("runs", "steps", "coasted_steps", "cmd_wall_s", "cmd_cpu_s", "cmd_planning_s", "cmd_peak_rss_mib",
           "wall_s", "cpu_s", "planning_s", "astar_runs", "astar_median_ms", "astar_max_ms", "peak_rss_mib",
           "grid_mib")
MB = 1e6 / 2**20  # the targets are in MB (10^6 bytes); RSS is shown in MiB


def collapse(rows: list[dict]) -> list[dict]:
    """One row per (version, mission, algorithm): of repeated runs, the one with the median wall time (of
    `companion plan` itself where every run has it, else of run_offline)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["version"], r["mission"], r["algorithm"]), []).append(r)
    out = []
    for group in groups.values():
        timed = [r for r in group if "wall_s" in r]
        key = "cmd_wall_s" if all("cmd_wall_s" in r for r in timed) else "wall_s"
        timed.sort(key=lambda r: r[key])
        pick = dict(timed[(len(timed) - 1) // 2] if timed else group[0])
        pick["runs"] = len(group)
        out.append(pick)
    return out


def table(rows: list[dict]) -> str:
    rows = sorted(collapse(rows), key=lambda r: (r["algorithm"] != "hybrid", r.get("size_m", 0), r["mission"],
                                                  r["version"] != "this"))
    head = "| version | mission | algorithm | cells in bounds | reached | path m | " + " | ".join(COLUMNS) + " |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        vals = [str(r.get(c, "")) for c in COLUMNS]
        reached = "yes" if r.get("reached") else f"no: {r.get('failure')}"
        lines.append(f"| {r['version']} | {r['mission']} | {r['algorithm']} | {r.get('cells', '')} | {reached} | "
                     f"{r.get('path_m', '')} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def plot(rows: list[dict], out: Path) -> None:
    """Time and memory of `companion plan` against world size: its wall time and planning time, the wall time
    per step, and its peak RSS (the 10 km corridor as a star), with issue 21's targets dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = collapse(rows)
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(15, 4.2))
    styles = {("this", "hybrid"): ("o-", "tab:blue"), ("before", "hybrid"): ("o--", "tab:orange"),
              ("this", "astar"): ("s-", "tab:green"), ("before", "astar"): ("s--", "tab:red")}
    for (version, algorithm), (style, colour) in styles.items():
        done = [r for r in rows if r["version"] == version and r["algorithm"] == algorithm and "wall_s" in r]
        pts = sorted((r["size_m"], r) for r in done if r.get("kind") == "sweep")
        label = f"{algorithm} ({version})"
        wall = "cmd_wall_s" if all("cmd_wall_s" in r for _, r in pts) else "wall_s"  # rows of an older run: none
        planning = "cmd_planning_s" if wall == "cmd_wall_s" else "planning_s"
        rss = "cmd_peak_rss_mib" if wall == "cmd_wall_s" else "peak_rss_mib"
        if pts:
            xs = [s / 1000.0 for s, _ in pts]
            a.plot(xs, [r[wall] for _, r in pts], style, color=colour, label=f"wall, {label}")
            a.plot(xs, [r[planning] for _, r in pts], style[0] + ":", color=colour, alpha=0.7,
                   label=f"planning, {label}")
            b.plot(xs, [r["wall_s"] / r["steps"] * 1e3 for _, r in pts], style, color=colour, label=label)
            c.plot(xs, [r[rss] for _, r in pts], style, color=colour, label=label)
        for r in done:
            if r.get("kind") == "corridor":
                c.plot([r["size_m"] / 1000.0], [r.get(rss, r["peak_rss_mib"])], "*", ms=12, color=colour,
                       label=f"10 km corridor, {label}")
    for ax, value, text in ((a, 2.0, "target: wall < 2 s (2 km)"), (a, 1.0, "target: planning < 1 s (2 km)"),
                            (c, 250 * MB, "target: < 250 MB (2 km)"), (c, 300 * MB, "target: < 300 MB (corridor)")):
        ax.axhline(value, color="grey", ls=":", lw=1)
        ax.text(0.25, value, text, fontsize=7, color="grey", va="bottom")
    a.set(xlabel="world side, km (50 obstacles a km²)", ylabel="`companion plan`: wall and planning time, s",
          yscale="log")
    b.set(xlabel="world side, km", ylabel="run_offline wall time per step (0.5 m of path), ms", yscale="log")
    c.set(xlabel="world side, km (★: the 10 km corridor, 0.5 m cells)",
          ylabel="peak RSS of `companion plan`, MiB", xscale="log")
    for ax in (a, b, c):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("`companion plan` against world size (tools/bench_worlds.py; a shared 2-core machine)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--one", nargs=2, metavar=("MISSION", "ALGORITHM"), help=argparse.SUPPRESS)
    ap.add_argument("--sweep", nargs="*", type=float, default=[250.0, 500.0, 1000.0, 2000.0],
                    help="world sides, m (default 250 500 1000 2000)")
    ap.add_argument("--no-corridor", action="store_true", help="skip the 10 km corridor")
    ap.add_argument("--algorithms", nargs="+", default=["hybrid", "astar"], choices=["hybrid", "astar"])
    ap.add_argument("--before", type=Path, help="another checkout to run the same cases with, side by side")
    ap.add_argument("--before-max-m", type=float, default=2000.0,
                    help="run the --before checkout only on worlds up to this side (default 2000 m)")
    ap.add_argument("--no-coast-too", action="store_true",
                    help="run this checkout's hybrid cases with COMPANION_COAST=0 as well (version 'this, no coast')")
    ap.add_argument("--no-command", action="store_true",
                    help="skip timing `companion plan` itself in a fresh process (the cmd_* columns)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each case; the table shows the median (default 1)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds for one case (default 900)")
    ap.add_argument("--json", type=Path, help="also write the rows, one JSON object a line")
    ap.add_argument("--no-docs", action="store_true", help="do not write docs/bench-worlds.md and .png")
    ap.add_argument("--from-json", type=Path, help="write the docs from rows saved by --json (or this script's "
                    "output), running nothing")
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(*args.one)))
        return 0
    if args.from_json:
        rows = [json.loads(line) for line in args.from_json.read_text().splitlines() if line.startswith("{")]
        write_docs(rows, f"(rows of {args.from_json.name})")
        return 0
    if args.before and not any((args.before / "companion" / f).is_file() for f in ("offline.py", "planner/offline.py")):
        print(f"bench_worlds: error: --before {args.before} is not a companion checkout", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = worlds(args.sweep, not args.no_corridor, Path(tmp))
        # every hybrid case first, then full-map A* (whose pure-Python search takes minutes on the big worlds)
        for algorithm, (kind, path, size) in ((a, c) for a in args.algorithms for c in cases):
            if kind == "corridor" and algorithm == "astar":
                continue  # full-map A* on 400 M cells: not the case the target is about
            versions = [("this", ROOT, None)]
            if args.no_coast_too and algorithm == "hybrid":
                versions.append(("this, no coast", ROOT, {"COMPANION_COAST": "0"}))
            if args.before and size <= args.before_max_m:
                versions.append(("before", args.before, None))
            for version, checkout, extra in versions * max(args.repeat, 1):  # interleaved: noise hits all alike
                r = run_case(path, algorithm, checkout, args.timeout, extra, command=not args.no_command)
                r.update(version=version, kind=kind, size_m=size)
                rows.append(r)
                print(json.dumps(r), flush=True)
    if args.json:
        args.json.write_text("".join(json.dumps(r) + "\n" for r in rows))
    if not args.no_docs:
        write_docs(rows, " ".join(argv if argv is not None else sys.argv[1:]))
    else:
        print(table(rows))
    return 0


def write_docs(rows: list[dict], how: str) -> None:
    """docs/bench-worlds.png and the table in docs/bench-worlds.md, between its markers (the prose round
    them is kept)."""
    (ROOT / "docs").mkdir(exist_ok=True)
    plot(rows, ROOT / "docs" / "bench-worlds.png")
    md = ROOT / "docs" / "bench-worlds.md"
    write_block(md, "<!-- table: tools/bench_worlds.py -->", "<!-- end of table -->",
                f"`python tools/bench_worlds.py {how}`\n\n{table(rows)}\n")
    print(f"wrote {md} and docs/bench-worlds.png")


def write_block(md: Path, begin: str, end: str, body: str) -> None:
    """Put body between the begin and end markers of md (appended with them when absent); the rest is kept,
    so each tool rewrites only its own section of a page the others write too."""
    block = f"{begin}\n{body}{end}"
    text = md.read_text() if md.is_file() else "# Planning cost against world size\n"
    if begin in text and end in text:
        text = text[:text.index(begin)] + block + text[text.index(end) + len(end):]
    else:
        text += "\n" + block + "\n"
    md.write_text(text)


if __name__ == "__main__":
    sys.exit(main())
