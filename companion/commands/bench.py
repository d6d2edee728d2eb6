"""`companion bench`: the paper's claims as numbers, the planners side by side on the same maps, against
an exact shortest path and against other grid A* implementations.

For each mission and algorithm it runs the offline planner `--runs` times and reports the median
planning time (the planner's own time, not the sensor simulation around it) with cells expanded,
A* runs, path length and success, which are the same on every run (the planner is deterministic).
Ratios are against full-map A* measured in the same run, interleaved, so machine noise hits all alike.

Every row also has `path_ratio`: its path length over the exact shortest path among the inflated
obstacles (`companion.world.exact_path`; None, with a `notes` saying why, for a mission with moving obstacles: the
exact path is one among obstacles that stand still), and `peak_mem_kib`: the peak of Python allocations (tracemalloc)
during one extra, untimed run (tracemalloc slows allocation, so the timed runs go without it).
Peer rows (`kind: peer`, `companion.bench.peers`) solve the same legs on the inflated known map with our A*
kernel, a textbook heapq A*, pyastar2d and python-pathfinding (the last two from the `bench` extra).

`--random N` benches N generated solvable missions (`companion.bench.random_mission`) and ends with one summary
row per algorithm. `--workers N` spreads missions over N local processes and `--ray ADDRESS` over a Ray
cluster; the same task function runs everywhere, so every figure but the timings and peak memory is the
same whatever runs it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import sys
import time
import tracemalloc
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

from companion.bench.peers import PEERS, grid_problem, missing, run_peer
from companion.bench.random_mission import random_mission
from companion.commands.builtin import fly_builtin
from companion.commands.options import add_verbosity_arguments, bad_input, warm_up_astar
from companion.exitcode import ExitCode
from companion.flight.report import percentile as _percentile
from companion.outputs import Verbosity
from companion.planner.offline import run_offline
from companion.world.exact_path import reference
from companion.world.load import load_mission, not_a_mission
from companion.world.mission import Mission, MissionError, PlannerConfig

# the algorithms the planner offers, from the mission model's one declaration (a new one joins the bench)
ALGORITHMS: tuple[str, ...] = tuple(get_args(PlannerConfig.model_fields["algorithm"].annotation))
BASELINE = "astar"  # ratios are to full-map A*
# fields that are measurements of this machine at this moment: everything else is the same on any run
MEASURED = frozenset({"planning_time_ms_median", "time_vs_astar", "time_vs_ours", "peak_mem_kib",
                      "time_ms_median", "time_ms_p90", "peak_mem_kib_median"})


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1 (`--runs 0` would leave nothing to take a median of)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not a positive number of runs (use 1 or more)")
    return value


def _size(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of metres") from None
    if not (20.0 <= value <= 5000.0):
        raise argparse.ArgumentTypeError(f"{value:g} m is outside 20..5000 m")
    return value


def _clutter(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (0.0 <= value < 0.6):
        raise argparse.ArgumentTypeError(f"{value:g} is not a share of the area in [0, 0.6)")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="the planners and peer A*s on the same maps: cells, time, path vs exact",
                       allow_abbrev=False)
    p.add_argument("missions", nargs="*", help="mission files (default: every mission in ./missions)")
    p.add_argument("--runs", type=positive_int, default=None,
                   help="timed runs per mission and algorithm, median reported (default 5; 1 with --random)")
    p.add_argument("--known-map", action="store_true", help="every obstacle known before take-off")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--random", type=positive_int, metavar="N", help="instead: N generated solvable missions")
    p.add_argument("--seed", type=int, default=0, help="--random: the seed of the mission stream (default 0)")
    p.add_argument("--size", type=_size, default=100.0, metavar="M", help="--random: world side, m (default 100)")
    p.add_argument("--clutter", type=_clutter, default=0.12, metavar="F",
                   help="--random: share of the area covered by obstacles (default 0.12)")
    p.add_argument("--workers", type=positive_int, default=1, help="local processes to spread missions over")
    p.add_argument("--ray", metavar="ADDRESS", help="run the missions on a Ray cluster ('auto', 'local', "
                   "ray://host:10001; needs the ray extra)")
    p.add_argument("--no-peers", action="store_true", help="skip the peer A* rows")
    p.add_argument("--no-memory", action="store_true",
                   help="skip the untimed tracemalloc run that measures peak memory (halves the work at --runs 1)")
    p.add_argument("--from-json", metavar="FILE", help="instead: print the tables of a saved --json run")
    p.add_argument("--flights", action="store_true",
                   help="instead: fly each mission against the built-in sim (loopback UDP) and report the flight")
    p.add_argument("--autopilot", nargs="+", default=["px4", "ardupilot"], choices=["px4", "ardupilot"])
    p.add_argument("--speedup", nargs="+", type=float, default=[5.0, 10.0])
    add_verbosity_arguments(p)
    p.set_defaults(func=run)


FLIGHT_FIELDS = ("reached", "min_clearance_m", "path_length_m", "flight_time_s", "min_time_s", "time_ratio",
                 "mean_speed_m_s", "max_speed_m_s", "setpoint_rate_hz",
                 "max_setpoint_gap_s", "latency_p50_ms", "latency_p99_ms", "astar_runs", "cells_expanded")


def bench_flight(path: str | Path, autopilot: str, speedup: float) -> dict:
    """One `companion fly` against the built-in sim, in-process, no log; returns its report.

    Latency is measured by the flight itself: from the wall-clock moment the relay received a
    LOCAL_POSITION_NED to the moment the setpoint computed from it was sent.
    """
    from companion.flight.shell import FlyOptions  # noqa: PLC0415 - the asyncio shell: when a flight starts (cli.py)

    mission = load_mission(path)
    options = FlyOptions(url="", mission_file=str(path), echo=False)
    flight = asyncio.run(fly_builtin(mission, options, autopilot, speedup, quiet=True, arm_delay_s=1.0))
    report = flight.report.model_dump()
    return {"mission": report["mission"], "autopilot": autopilot, "speedup": speedup,
            **{k: report[k] for k in FLIGHT_FIELDS}, "failure": report["reason"]}


def run_flights(paths: list[Path], args: argparse.Namespace) -> int:
    if not args.json:
        print(f"{'mission':14} {'autopilot':9} {'x':>3} {'reached':7} {'clear m':>7} {'path m':>7} {'time s':>6} "
              f"{'ratio':>5} {'mean':>4} {'max':>4} {'sp Hz':>6} {'gap s':>6} {'p50 ms':>6} {'p99 ms':>6}")
    failed = 0
    for path in paths:
        for autopilot in args.autopilot:
            for speedup in args.speedup:
                row = bench_flight(path, autopilot, speedup)
                failed += not row["reached"]
                if args.json:
                    print(json.dumps(row), flush=True)
                    continue
                print(f"{row['mission']:14} {autopilot:9} {speedup:3g} {str(row['reached']):7} "
                      f"{row['min_clearance_m'] or 0:7.2f} {row['path_length_m']:7.1f} {row['flight_time_s']:6.1f} "
                      f"{row['time_ratio'] or 0:5.2f} {row['mean_speed_m_s']:4.1f} {row['max_speed_m_s']:4.1f} "
                      f"{row['setpoint_rate_hz']:6.1f} {row['max_setpoint_gap_s']:6.3f} "
                      f"{row['latency_p50_ms'] or 0:6.2f} {row['latency_p99_ms'] or 0:6.2f}"
                      + (f"  {row['failure']}" if row["failure"] else ""), flush=True)
    return ExitCode.OK if failed == 0 else ExitCode.FAILED


# ---------------------------------------------------------------------------------------------
# one mission: planner rows and peer rows


@dataclass(frozen=True)
class Task:
    """One mission to bench, small and picklable: what a worker process or a Ray task is handed."""

    path: str | None = None  # a mission file, or None for random mission (seed, index)
    seed: int = 0
    index: int = 0
    size_m: float = 100.0
    clutter: float = 0.12
    runs: int = 1
    known_map: bool = False
    peers: tuple[str, ...] = ()
    memory: bool = True

    def mission(self) -> Mission:
        if self.path is not None:
            return load_mission(self.path)
        return random_mission(self.seed, self.index, self.size_m, self.clutter)


def run_task(task: Task) -> list[dict[str, Any]]:
    """The rows of one mission (module level, so process pools and Ray can ship it by name)."""
    mission = task.mission()
    rows = bench_rows(mission, task.runs, task.known_map, task.peers, task.memory)
    if task.path is None:
        for row in rows:
            row.update(seed=task.seed, index=task.index)
    return rows


def bench_mission(path: str | Path, runs: int, known_map: bool = False, peers: Iterable[str] = ()) -> list[dict]:
    """The rows of one mission file (planner rows, then peer rows if any peers are named)."""
    return bench_rows(load_mission(path), runs, known_map, tuple(peers))


def _peak(fn: Any) -> tuple[Any, int]:
    """Run fn() under tracemalloc; its result and the peak of what it allocated, bytes."""
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    out = fn()
    return out, max(tracemalloc.get_traced_memory()[1] - base, 0)


def bench_rows(mission: Mission, runs: int, known_map: bool = False, peers: tuple[str, ...] = (),
               memory: bool = True) -> list[dict[str, Any]]:
    exact = math.nan if mission.has_moving else reference(mission).length_m  # no static reference: NO_EXACT
    problem = grid_problem(mission) if peers else None
    peaks: dict[str, int] = {}
    if memory:  # one untimed run of each under tracemalloc (it slows every allocation); also a warm-up
        tracing = tracemalloc.is_tracing()
        if not tracing:
            tracemalloc.start()
        try:
            for algorithm in ALGORITHMS:
                _, peaks[algorithm] = _peak(lambda a=algorithm: run_offline(mission.with_algorithm(a), known_map))
            for peer in peers:
                _, peaks["peer:" + peer] = _peak(lambda p=peer: run_peer(p, problem))
        finally:
            if not tracing:
                tracemalloc.stop()
    times: dict[str, list[float]] = {a: [] for a in ALGORITHMS}
    peer_times: dict[str, list[float]] = {p: [] for p in peers}
    results, peer_results = {}, {}
    for _ in range(runs):
        for algorithm in ALGORITHMS:  # interleaved: a noisy moment costs every algorithm alike
            r = run_offline(mission.with_algorithm(algorithm), known_map=known_map, clock=time.perf_counter)
            times[algorithm].append(r.planning_time_s)
            results[algorithm] = r
        for peer in peers:
            pr = run_peer(peer, problem, clock=time.perf_counter)
            peer_times[peer].append(pr.time_s)
            peer_results[peer] = pr
    rows = [_planner_row(mission, a, results, times, exact, peaks.get(a), runs, known_map) for a in ALGORITHMS]
    rows += [_peer_row(mission, p, peer_results, peer_times, exact, peaks.get("peer:" + p), runs) for p in peers]
    if mission.has_moving:
        for row in rows:
            row["notes"] = NO_EXACT + ("; " + PEERS_STATIC if peers else "")
    return rows


NO_EXACT = ("path_ratio None: the mission has moving obstacles, and the exact shortest path is one among obstacles "
            "that stand still")
PEERS_STATIC = "the peers search the map of the standing obstacles only (a moving one is on no map)"


def _ratio(a: float | None, b: float | None, digits: int = 3) -> float | None:
    if a is None or b is None or not math.isfinite(a) or not math.isfinite(b) or b <= 0:
        return None
    return round(a / b, digits)


def _kib(n: int | None) -> float | None:
    return None if n is None else round(n / 1024.0, 1)


def _planner_row(mission: Mission, algorithm: str, results: dict, times: dict, exact: float, peak: int | None,
                 runs: int, known_map: bool) -> dict[str, Any]:
    r, base = results[algorithm], results.get(BASELINE)
    median = statistics.median(times[algorithm])
    return {
        "kind": "planner", "mission": mission.name, "algorithm": algorithm, "known_map": known_map,
        "reached": r.reached, "cells_expanded": r.cells_expanded, "astar_runs": r.astar_runs,
        "path_length_m": round(r.path_length_m, 2),
        "exact_m": round(exact, 3) if math.isfinite(exact) else None,
        "path_ratio": _ratio(r.path_length_m, exact, 4) if r.reached else None,
        "min_clearance_m": round(r.min_clearance_m, 3) if math.isfinite(r.min_clearance_m) else None,
        "planning_time_ms_median": round(median * 1e3, 2),
        "cells_vs_astar": _ratio(r.cells_expanded, base.cells_expanded) if base and base.cells_expanded else None,
        "time_vs_astar": _ratio(median, statistics.median(times[BASELINE])) if base else None,
        "peak_mem_kib": _kib(peak), "runs": runs,
    }


def _peer_row(mission: Mission, peer: str, results: dict, times: dict, exact: float, peak: int | None,
              runs: int) -> dict[str, Any]:
    r, ours = results[peer], results.get("ours")
    median = statistics.median(times[peer])
    return {
        "kind": "peer", "mission": mission.name, "algorithm": peer, "known_map": True, "reached": r.reached,
        "cells_expanded": r.cells_expanded, "path_length_m": round(r.path_length_m, 2) if r.reached else None,
        "own_cost_m": round(r.own_cost_m, 2) if r.reached else None, "corner_cuts": r.corner_cuts,
        "exact_m": round(exact, 3) if math.isfinite(exact) else None,
        "path_ratio": _ratio(r.path_length_m, exact, 4) if r.reached else None,
        "planning_time_ms_median": round(median * 1e3, 3),
        "cells_vs_ours": _ratio(r.cells_expanded, ours.cells_expanded) if ours and ours.cells_expanded else None,
        "time_vs_ours": _ratio(median, statistics.median(times["ours"])) if ours else None,
        "peak_mem_kib": _kib(peak), "runs": runs,
    }


# ---------------------------------------------------------------------------------------------
# many missions: local processes or Ray, in task order


def execute(tasks: list[Task], workers: int = 1, ray_address: str | None = None) -> Iterator[list[dict[str, Any]]]:
    """Each task's rows, in the order of the tasks, whoever runs them."""
    if ray_address is not None:
        import ray  # noqa: PLC0415 - the optional extra (pip install -e '.[ray]'), checked by run()

        if not ray.is_initialized():
            ray.init(address=ray_address)
        remote = ray.remote(run_task)
        refs = [remote.remote(t) for t in tasks]
        for ref in refs:
            yield ray.get(ref)
    elif workers > 1 and len(tasks) > 1:
        with ProcessPoolExecutor(min(workers, len(tasks))) as pool:
            yield from pool.map(run_task, tasks)
    else:
        for t in tasks:
            yield run_task(t)


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (kind, algorithm): success rate, and median / p90 of path ratio (over the missions it
    reached), cells expanded and planning time (over all missions)."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        if r.get("kind") in ("planner", "peer"):
            groups.setdefault((r["kind"], r["algorithm"]), []).append(r)
    out = []
    for (kind, algorithm), rs in groups.items():
        ratios = [r["path_ratio"] for r in rs if r["reached"] and r["path_ratio"] is not None]
        cells = [r["cells_expanded"] for r in rs if r["cells_expanded"] is not None]
        times = [r["planning_time_ms_median"] for r in rs]
        mems = [r["peak_mem_kib"] for r in rs if r.get("peak_mem_kib") is not None]

        def rnd(x: float | None, d: int) -> float | None:
            return None if x is None else round(x, d)

        out.append({
            "kind": "summary", "of": kind, "algorithm": algorithm, "missions": len(rs),
            "reached": sum(r["reached"] for r in rs), "success_rate": round(sum(r["reached"] for r in rs) / len(rs), 4),
            "path_ratio_median": rnd(_percentile(ratios, 50), 4), "path_ratio_p90": rnd(_percentile(ratios, 90), 4),
            "cells_median": rnd(_percentile(cells, 50), 1), "cells_p90": rnd(_percentile(cells, 90), 1),
            "time_ms_median": rnd(_percentile(times, 50), 3), "time_ms_p90": rnd(_percentile(times, 90), 3),
            "peak_mem_kib_median": rnd(_percentile(mems, 50), 1),
        })
    return out


# ---------------------------------------------------------------------------------------------
# the tables


def _f(value: Any, spec: str, width: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{width}{spec}}"


PLANNER_HEAD = (f"{'mission':16} {'algorithm':9} {'reached':7} {'cells':>7} {'vs A*':>6} {'A* runs':>7} "
                f"{'path m':>7} {'ratio':>6} {'time ms':>8} {'vs A*':>6} {'mem KiB':>8}")
PEER_HEAD = (f"{'mission':16} {'peer':11} {'reached':7} {'cells':>7} {'vs ours':>7} {'path m':>7} {'ratio':>6} "
             f"{'own m':>7} {'cuts':>4} {'time ms':>8} {'vs ours':>7} {'mem KiB':>8}")
SUMMARY_HEAD = (f"{'':7} {'algorithm':11} {'missions':>8} {'success':>7} {'ratio p50':>9} {'ratio p90':>9} "
                f"{'cells p50':>9} {'cells p90':>9} {'ms p50':>8} {'ms p90':>8} {'KiB p50':>8}")


def planner_line(r: dict[str, Any]) -> str:
    return (f"{r['mission']:16} {r['algorithm']:9} {str(r['reached']):7} {r['cells_expanded']:7d} "
            f"{_f(r['cells_vs_astar'], '.3f', 6)} {r['astar_runs']:7d} {r['path_length_m']:7.1f} "
            f"{_f(r['path_ratio'], '.3f', 6)} {r['planning_time_ms_median']:8.2f} {_f(r['time_vs_astar'], '.2f', 6)} "
            f"{_f(r['peak_mem_kib'], '.0f', 8)}")


def peer_line(r: dict[str, Any]) -> str:
    return (f"{r['mission']:16} {r['algorithm']:11} {str(r['reached']):7} {_f(r['cells_expanded'], 'd', 7)} "
            f"{_f(r['cells_vs_ours'], '.3f', 7)} {_f(r['path_length_m'], '.1f', 7)} {_f(r['path_ratio'], '.3f', 6)} "
            f"{_f(r['own_cost_m'], '.1f', 7)} {r['corner_cuts']:4d} {r['planning_time_ms_median']:8.2f} "
            f"{_f(r['time_vs_ours'], '.3f', 7)} {_f(r['peak_mem_kib'], '.0f', 8)}")


def summary_line(r: dict[str, Any]) -> str:
    return (f"{r['of']:7} {r['algorithm']:11} {r['missions']:8d} {r['success_rate']:7.1%} "
            f"{_f(r['path_ratio_median'], '.3f', 9)} {_f(r['path_ratio_p90'], '.3f', 9)} "
            f"{_f(r['cells_median'], '.0f', 9)} {_f(r['cells_p90'], '.0f', 9)} {_f(r['time_ms_median'], '.2f', 8)} "
            f"{_f(r['time_ms_p90'], '.2f', 8)} {_f(r['peak_mem_kib_median'], '.0f', 8)}")


def tables(rows: list[dict[str, Any]], per_mission: bool = True) -> str:
    """The text tables of a run's rows (what the non-JSON bench prints, and --from-json re-prints)."""
    out = []
    planners = [r for r in rows if r.get("kind", "planner") == "planner" and "algorithm" in r]
    peers = [r for r in rows if r.get("kind") == "peer"]
    summaries = [r for r in rows if r.get("kind") == "summary"]
    if per_mission and planners:
        out += [PLANNER_HEAD, *map(planner_line, planners)]
    if per_mission and peers:
        out += ["", "peers on the inflated known map (every leg, raw grid path):", PEER_HEAD, *map(peer_line, peers)]
    if summaries:
        out += ["" if out else "", SUMMARY_HEAD, *map(summary_line, summaries)]
    if per_mission:
        notes = dict.fromkeys((r["mission"], r["notes"]) for r in planners + peers if r.get("notes"))
        out += ["", *(f"note, {m}: {n}" for m, n in notes)] if notes else []
    return "\n".join(out).lstrip("\n")


# ---------------------------------------------------------------------------------------------
# the command


def progress(text: str, last: bool) -> None:
    """A step of a long run on stderr: one line redrawn on a terminal; piped (a CI log), one line per step, so
    the steps never run together in one line of \r."""
    if sys.stderr.isatty():
        print(f"\r{text}", end="\n" if last else "", file=sys.stderr, flush=True)
    else:
        print(text, file=sys.stderr, flush=True)


def _peers_here(no_peers: bool) -> tuple[str, ...]:
    if no_peers:
        return ()
    here = []
    for peer in PEERS:
        if why := missing(peer):
            print(f"companion: note: skipping peer {why}", file=sys.stderr)
        else:
            here.append(peer)
    return tuple(here)


def run(args: argparse.Namespace) -> int:
    if args.from_json:
        return _from_json(args.from_json)
    if args.random is not None and (args.missions or args.flights):
        return bad_input("--random generates its missions: give no mission files and no --flights")
    if args.ray is not None:
        try:
            import ray  # noqa: F401, PLC0415 - the optional extra: is it installed?
        except ModuleNotFoundError:
            return bad_input("--ray needs ray (pip install -e '.[ray]')")
    if args.random is None:
        paths = args.missions or sorted(Path("missions").glob("*.json"))
        for p in list(paths):
            if reason := not_a_mission(p):
                print(f"companion: note: skipping {p}: {reason}", file=sys.stderr)
                paths.remove(p)
        if not paths:
            return bad_input("no missions given and none in ./missions")
        if args.flights:
            return run_flights([Path(p) for p in paths], args)
        for p in paths:
            load_mission(p)  # a broken mission is bad input (exit 2) before any work starts
    peers = _peers_here(args.no_peers)
    if args.random is not None:
        runs = args.runs or 1
        tasks = [Task(None, args.seed, i, args.size, args.clutter, runs, args.known_map, peers, not args.no_memory)
                 for i in range(args.random)]
    else:
        runs = args.runs or 5
        tasks = [Task(str(p), runs=runs, known_map=args.known_map, peers=peers, memory=not args.no_memory)
                 for p in paths]
    rows: list[dict[str, Any]] = []
    warm_up_astar("astar", Verbosity.QUIET if args.json else args.verbosity)
    if not args.json and args.random is None:
        print(PLANNER_HEAD, flush=True)
    try:
        for k, task_rows in enumerate(execute(tasks, args.workers, args.ray), start=1):
            rows += task_rows
            if args.json:
                for row in task_rows:
                    print(json.dumps(row), flush=True)
            elif args.random is None:
                for row in task_rows:
                    if row["kind"] == "planner":
                        print(planner_line(row), flush=True)
            elif args.verbosity >= Verbosity.NORMAL:
                progress(f"{k}/{len(tasks)} missions", last=k == len(tasks))
    except (MissionError, ValueError) as err:
        return bad_input(str(err))
    summaries = summarise(rows) if args.random is not None else []
    if args.json:
        for row in summaries:
            print(json.dumps(row))
    else:
        peer_rows = [r for r in rows if r["kind"] == "peer"]
        if peer_rows:
            print(("\n" if args.random is None else "") + tables(peer_rows))
        if summaries:
            print(("\n" if args.random is None else "") + tables(summaries))
    return ExitCode.OK


def _from_json(path: str) -> int:
    rows = []
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        return bad_input(f"--from-json {path}: cannot be read ({err})")
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            return bad_input(f"--from-json {path}: line {n} is not JSON")
        if not isinstance(row, dict) or "algorithm" not in row:
            return bad_input(f"--from-json {path}: line {n} is not a bench row")
        rows.append(row)
    if any("seed" in r for r in rows) and not any(r.get("kind") == "summary" for r in rows):
        rows += summarise([r for r in rows if "seed" in r])  # random missions of a run cut short: sum them up
    print(tables(rows))
    return ExitCode.OK
