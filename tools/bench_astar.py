"""Benchmark of the grid searches: our A* and jump point search (compiled and pure Python) and pyastar2d.

    python tools/bench_astar.py [--runs 7] [--pure-runs 1] [--scenario-runs 3] [--out docs/bench-astar.md]

Not a test: it prints Markdown tables (and writes them with --out). Every map is searched corner to corner
by each kernel in turn, round after round (interleaved, so a noisy moment of a shared machine costs every
kernel alike), and the medians are reported with their ratio to pyastar2d. Times are the process's CPU time
(what the search costs, whatever else the machine runs) and wall time. Then the MovingAI scenario sets in
tests/data/movingai: every scenario by each kernel in turn, `--scenario-runs` times; a set's time is the sum
of its scenarios' medians, and "matched" counts the costs within the tolerance of the file's optimal length.

pyastar2d is a peer with another cost model: it cuts corners and prices a diagonal move like a straight
one, so it solves an easier problem; its path is priced here under ours too (octile length, corner cuts).
It does not report the cells it expanded. A kernel that is not installed is left out with a note.
JPS reports two counts: jump points expanded and cells touched (stepped onto by its scans, with repeats).

The JIT's first call is measured in fresh processes with an empty numba cache (cold: import and compile)
and again with the cache that run left (warm: import and load).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.bench.movingai import parse_map, parse_scenarios  # noqa: E402
from companion.planner import jps as jps_mod  # noqa: E402
from companion.planner.astar import astar_compiled, astar_py, compiled  # noqa: E402
from companion.planner.jps import jps_compiled, jps_py  # noqa: E402

MOVINGAI = ROOT / "tests" / "data" / "movingai"
PURE = ("ours, pure Python", "JPS, pure Python")

try:
    import pyastar2d
except ImportError:  # an optional peer
    pyastar2d = None


def random_grid(n: int, density: float, seed: int = 1) -> np.ndarray:
    occ = np.random.default_rng(seed).random((n, n)) < density
    occ[0, 0] = occ[-1, -1] = False
    return occ


def maze(n: int, seed: int = 1) -> np.ndarray:
    """A perfect maze (randomised depth-first search) of corridors one cell wide, walls one cell thick."""
    rng = np.random.default_rng(seed)
    m = (n - 1) // 2
    occ = np.ones((2 * m + 1, 2 * m + 1), dtype=bool)
    seen = np.zeros((m, m), dtype=bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    occ[1, 1] = False
    while stack:
        i, j = stack[-1]
        options = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
                   if 0 <= i + di < m and 0 <= j + dj < m and not seen[i + di, j + dj]]
        if not options:
            stack.pop()
            continue
        a, b = options[rng.integers(len(options))]
        seen[a, b] = True
        occ[2 * a + 1, 2 * b + 1] = False
        occ[i + a + 1, j + b + 1] = False  # the wall between the two cells
        stack.append((a, b))
    return occ


def our_cost(path: list[tuple[int, int]], occ: np.ndarray) -> tuple[float, int]:
    """A path's length in cells (1 straight, sqrt 2 diagonal) and how many of its diagonals cut a corner."""
    cost, cuts = 0.0, 0
    for (i, j), (a, b) in zip(path, path[1:], strict=False):
        diagonal = i != a and j != b
        cost += math.sqrt(2.0) if diagonal else 1.0
        cuts += diagonal and bool(occ[i, b] or occ[a, j])
    return cost, cuts


ARRAY = "JPS, compiled, path as array"


def timed(fn: Callable[[], object]) -> tuple[float, float, object]:
    c, w = time.process_time(), time.perf_counter()
    out = fn()
    return time.process_time() - c, time.perf_counter() - w, out


def path_list_s(path: list[tuple[int, int]], runs: int = 5) -> float:
    """CPU seconds our kernels spend turning a path's cell array into the list of tuples they return (the part
    of a call that grows with the path, not the search; pyastar2d returns the array)."""
    cells = np.array(path, dtype=np.int64)
    return statistics.median(timed(lambda: list(zip(cells[:, 0].tolist(), cells[:, 1].tolist(), strict=True)))[0]
                             for _ in range(runs))


def first_call_s(cache_dir: str, module: str = "astar", fn: str = "astar_compiled") -> float:
    """Seconds of the first compiled search in a fresh process (numba's import, then compile or cache load)."""
    code = ("import time, numpy as np; t = time.perf_counter();"
            f"from companion.planner.{module} import {fn};"
            f"{fn}(np.zeros((8, 8), bool), (0, 0), (7, 7)); print(time.perf_counter() - t)")
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def movingai_table(runs: int) -> list[str]:
    """The MovingAI sets: every scenario by each compiled kernel and pyastar2d in turn, `runs` times."""
    lines = ["", f"MovingAI scenario sets (tests/data/movingai): every scenario, each kernel in turn, medians of "
             f"{runs} runs summed over the set; CPU time; `x` = CPU time / pyastar2d's; matched = costs (priced "
             "under our rules) within the tolerance of the file's optimal length", "",
             "| set | scenarios | kernel | CPU ms | x pyastar2d | expanded | touched | matched |",
             "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |"]
    for scen in sorted(MOVINGAI.glob("*.map.scen")):
        occ = parse_map(scen.with_suffix("").read_text())
        scenarios = parse_scenarios(scen.read_text())
        weights = np.where(occ, np.inf, 1.0).astype(np.float32)
        kernels: dict[str, Callable] = {"ours, compiled": astar_compiled, "JPS, compiled": jps_compiled}
        if pyastar2d is not None:
            kernels["pyastar2d"] = lambda o, s, g, w=weights: pyastar2d.astar_path(w, s, g, allow_diagonal=True)
        cpu = dict.fromkeys(kernels, 0.0)
        expanded = dict.fromkeys(kernels, 0)
        touched = dict.fromkeys(kernels, 0)
        matched = dict.fromkeys(kernels, 0)
        for sc in scenarios:
            times: dict[str, list[float]] = {k: [] for k in kernels}
            out: dict[str, object] = {}
            for _ in range(runs):
                for k, fn in kernels.items():
                    c, _w, out[k] = timed(lambda f=fn, o=occ, a=sc.start, b=sc.goal: f(o, a, b))
                    times[k].append(c)
            for k in kernels:
                cpu[k] += statistics.median(times[k])
                res = out[k]
                if k == "pyastar2d":
                    cost = our_cost([tuple(p) for p in res.tolist()], occ)[0] if res is not None else math.inf
                else:
                    cost, expanded[k] = res.cost, expanded[k] + res.expanded
                    touched[k] += getattr(res, "touched", 0)
                matched[k] += abs(cost - sc.optimal_length) <= sc.tolerance
        ref = cpu.get("pyastar2d")
        for k in kernels:
            ratio = f"{cpu[k] / ref:.2f}" if ref else "-"
            counts = ("n/a", "n/a") if k == "pyastar2d" else (
                f"{expanded[k]:,}", f"{touched[k]:,}" if k.startswith("JPS") else "-")
            lines.append(f"| {scen.name.removesuffix('.map.scen')} | {len(scenarios)} | {k} | {cpu[k] * 1e3:.1f} | "
                         f"{ratio} | {counts[0]} | {counts[1]} | {matched[k]} / {len(scenarios)} |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=7, help="runs per map of the compiled kernels and pyastar2d")
    ap.add_argument("--pure-runs", type=int, default=1, help="runs per map of the pure-Python kernels (slow)")
    ap.add_argument("--scenario-runs", type=int, default=3, help="runs per MovingAI scenario of each compiled kernel")
    ap.add_argument("--out", type=Path, help="also write the Markdown here")
    args = ap.parse_args()
    notes = []
    if compiled() is None or jps_mod.compiled() is None:
        notes.append("the compiled kernels are unavailable (numba missing or COMPANION_PURE_ASTAR=1): left out")
    if pyastar2d is None:
        notes.append("pyastar2d is not installed (`pip install pyastar2d`): left out")

    maps = {
        "random 1000x1000, 20 %": random_grid(1000, 0.2),
        "maze 999x999": maze(1000),
        "empty 1000x1000": np.zeros((1000, 1000), dtype=bool),
        "empty 4000x4000": np.zeros((4000, 4000), dtype=bool),
    }
    lines = [f"Grid searches, corner to corner; medians of {args.runs} runs ({args.pure_runs} of the pure kernels), "
             f"interleaved; CPU time and wall time; `x` = CPU time / pyastar2d's", "",
             "| map | kernel | CPU ms | wall ms | x pyastar2d | of which path list ms | expanded | touched "
             "| path cost (ours) | corner cuts |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, occ in maps.items():
        n = occ.shape[0]
        goal = (n - 1, n - 1) if not occ[n - 1, n - 1] else (n - 2, n - 2)
        start = (0, 0) if not occ[0, 0] else (1, 1)
        weights = np.where(occ, np.inf, 1.0).astype(np.float32)  # built once: pyastar2d's input, not its time
        kernels: dict[str, Callable[[], object]] = {}
        if compiled() is not None and jps_mod.compiled() is not None:
            astar_compiled(occ, start, goal)  # compile (or load) and size the state outside the timing
            jps_compiled(occ, start, goal)
            kernels["ours, compiled"] = lambda o=occ, s=start, g=goal: astar_compiled(o, s, g)
            kernels["JPS, compiled"] = lambda o=occ, s=start, g=goal: jps_compiled(o, s, g)
            # the path as the kernel's (n, 2) array, as pyastar2d returns its path
            kernels[ARRAY] = lambda o=occ, s=start, g=goal: jps_compiled(o, s, g, path_as_array=True)
        kernels["ours, pure Python"] = lambda o=occ, s=start, g=goal: astar_py(o, s, g)
        kernels["JPS, pure Python"] = lambda o=occ, s=start, g=goal: jps_py(o, s, g)
        if pyastar2d is not None:
            kernels["pyastar2d"] = lambda w=weights, s=start, g=goal: pyastar2d.astar_path(w, s, g, allow_diagonal=True)
        times: dict[str, list[tuple[float, float]]] = {k: [] for k in kernels}
        results: dict[str, object] = {}
        for r in range(args.runs):
            for k, fn in kernels.items():
                if k in PURE and r >= args.pure_runs:
                    continue
                cpu, wall, results[k] = timed(fn)
                times[k].append((cpu, wall))
        ref = statistics.median(c for c, _ in times["pyastar2d"]) if "pyastar2d" in times else None
        for k in kernels:
            cpu = statistics.median(c for c, _ in times[k])
            wall = statistics.median(w for _, w in times[k])
            res = results[k]
            if k == "pyastar2d":
                path = [tuple(p) for p in res.tolist()] if res is not None else None
                expanded = "n/a"
            else:
                path, expanded = res.path, f"{res.expanded:,}"
                if isinstance(path, np.ndarray):
                    path = [tuple(p) for p in path.tolist()]
            touched = f"{res.touched:,}" if k.startswith("JPS") else "-"
            listing = ("none" if k == ARRAY else f"{path_list_s(path) * 1e3:.1f}" if k.endswith("compiled") and path
                       else "-")
            cost, cuts = our_cost(path, occ) if path else (math.inf, 0)
            ratio = f"{cpu / ref:.2f}" if ref else "-"
            lines.append(f"| {name} | {k} | {cpu * 1e3:.1f} | {wall * 1e3:.1f} | {ratio} | {listing} | {expanded} | "
                         f"{touched} | {cost:.2f} | {cuts} |")
    if compiled() is not None and jps_mod.compiled() is not None:
        lines += movingai_table(args.scenario_runs)
    # the fixed cost of a call: a search of two cells on a big grid costs what does not grow with the search
    if compiled() is not None:
        lines += ["", "Fixed cost of one call (a search to the next cell but one), medians of 200 calls:", "",
                  "| grid | kernel | CPU us |", "| --- | --- | ---: |"]
        for n in (1000, 4000):
            occ = np.zeros((n, n), dtype=bool)
            for k, fn in (("ours, compiled", astar_compiled), ("JPS, compiled", jps_compiled),
                          ("ours, pure Python", astar_py), ("JPS, pure Python", jps_py)):
                a, b = (n // 2, n // 2), (n // 2 + 2, n // 2 + 1)
                fn(occ, a, b)
                cpu = statistics.median(timed(lambda f=fn, o=occ, a=a, b=b: f(o, a, b))[0] for _ in range(200))
                lines.append(f"| empty {n}x{n} | {k} | {cpu * 1e6:.0f} |")
            if pyastar2d is not None:
                w = np.ones((n, n), dtype=np.float32)
                cpu = statistics.median(timed(lambda w=w, m=n: pyastar2d.astar_path(
                    w, (m // 2, m // 2), (m // 2 + 2, m // 2 + 1), allow_diagonal=True))[0] for _ in range(20))
                lines.append(f"| empty {n}x{n} | pyastar2d | {cpu * 1e6:.0f} |")
        for label, module, fn in (("A*", "astar", "astar_compiled"), ("JPS", "jps", "jps_compiled")):
            with tempfile.TemporaryDirectory() as cache:
                cold, warm = first_call_s(cache, module, fn), first_call_s(cache, module, fn)
            lines += ["", f"{label}: JIT first call in a fresh process (numba import + compile, or + cache load): "
                      f"cold cache {cold:.1f} s, warm cache {warm:.2f} s"]
    lines += [f"\nNote: {n}" for n in notes]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
