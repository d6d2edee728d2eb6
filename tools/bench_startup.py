"""How fast `companion` starts and how much memory a flight holds before take-off, against a bare interpreter.

    python tools/bench_startup.py --label after --out docs/bench-startup.md
    python tools/bench_startup.py --tree /tmp/main-copy --label before --out docs/bench-startup.md

It measures one tree (--tree, default this checkout) in fresh processes, PYTHONPATH pointing at it: `python -c
pass`, `companion --version` and `companion plan missions/paper-fig6.json`, interleaved run by run so that the
machine's load hits each alike, after one warm-up run of each (byte code written, numba's cache filled: issue 21
asks for the times "after the first run"). Byte code goes to a folder of its own (PYTHONPYCACHEPREFIX, nothing
written into the tree) even where PYTHONDONTWRITEBYTECODE is set, as an installed package has it. Each command is
timed from the fork to its exit (wall), with its peak RSS (os.wait4's ru_maxrss); the ratio is the median over
the median of `python -c pass` in the same run. Each companion run also says which of the heavy packages it
imported (numba, llvmlite, pydantic, numpy, pymavlink, mavsdk, grpc, matplotlib, the sim's and the flight's
shells): issue 21 item 5, "imports only what the command uses".

Then --flights flights of paper-fig6 as issue 23 item 8 measured them: `companion sim --lockstep` in a process of
its own and `companion fly --connect ... --lockstep --no-log` against it, the companion's VmRSS read from /proc
when it says "arming ..." (before take-off) with the private part of it (smaps_rollup), and its peak RSS at the
end; once with the compiled kernels and once with COMPANION_PURE_ASTAR=1 (no numba, no LLVM), interleaved. And
what that memory is made of: a fresh process takes a flight's imports one at a time and reads its memory after each.

With --out it writes its section (between `<!-- bench_startup LABEL -->` markers; another label's section stays)
into that Markdown page, else it prints the section. Not a test: it measures, on the machine it runs on.
"""

from __future__ import annotations

import argparse
import datetime
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MISSION = "missions/paper-fig6.json"
# what issue 21 item 5 asks of each command: its time over a bare interpreter's, at most
TARGETS = {"companion --version": 8.0, f"companion plan {MISSION}": 25.0}
# the heavy packages a command may load, as sys.modules names them
WATCHED = ("numba", "llvmlite", "pydantic", "numpy", "pymavlink", "mavsdk", "grpc", "matplotlib",
           "companion.sim.shell", "companion.flight.shell")
MODULES_MARK = "bench_startup modules:"
# run the command line as `python -m companion` does (runpy), then say on stderr which WATCHED modules it loaded
RUN_COMPANION = ("import atexit, runpy, sys\n"
                 f"atexit.register(lambda: print({MODULES_MARK!r}, *[m for m in {WATCHED!r} if m in sys.modules], "
                 "file=sys.stderr))\n"
                 "sys.argv = ['companion', *sys.argv[1:]]\n"
                 "runpy.run_module('companion', run_name='__main__', alter_sys=True)\n")
FLIGHT_TIMEOUT_S = 600.0


def environment(tree: Path, pycache: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPATH")}
    return {**env, "PYTHONPATH": str(tree), "PYTHONPYCACHEPREFIX": str(pycache), **extra}


def timed(argv: list[str], cwd: Path, env: dict[str, str]) -> tuple[float, float, str]:
    """(wall seconds, peak RSS MiB, stderr) of one fresh process, which must exit 0."""
    with tempfile.TemporaryFile(mode="w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        text = err.read()
    if proc.returncode != 0:
        raise SystemExit(f"bench_startup: {' '.join(argv)} exited {proc.returncode}: {text.strip()[-500:]}")
    return wall, usage.ru_maxrss / 1024.0, text


def loaded(stderr: str) -> list[str]:
    line = next((x for x in stderr.splitlines() if x.startswith(MODULES_MARK)), MODULES_MARK)
    return line[len(MODULES_MARK):].split()


PURE = "COMPANION_PURE_ASTAR=1"  # the switch to the pure-Python kernels: no numba, no LLVM


def startup(tree: Path, pycache: Path, runs: int) -> list[dict]:
    """Each command's median wall time, its ratio to `python -c pass`, its peak RSS and what it loaded; `plan` also
    on the pure-Python kernels, for what numba's start costs it."""
    env = environment(tree, pycache)
    cases = {"python -c pass": [sys.executable, "-c", "pass"],
             "companion --version": [sys.executable, "-c", RUN_COMPANION, "--version"],
             f"companion plan {MISSION}": [sys.executable, "-c", RUN_COMPANION, "plan", MISSION],
             f"{PURE} companion plan {MISSION}": [sys.executable, "-c", RUN_COMPANION, "plan", MISSION]}
    envs = {name: environment(tree, pycache, COMPANION_PURE_ASTAR="1") if name.startswith(PURE) else env
            for name in cases}
    samples: dict[str, list[tuple[float, float, str]]] = {name: [] for name in cases}
    for name, argv in cases.items():  # the first run: byte code and numba's cache written, not counted
        timed(argv, tree, envs[name])
    for _ in range(runs):
        for name, argv in cases.items():
            samples[name].append(timed(argv, tree, envs[name]))
    bare = statistics.median(s[0] for s in samples["python -c pass"])
    rows = []
    for name, runs_of in samples.items():
        wall = statistics.median(s[0] for s in runs_of)
        rows.append({"command": name, "median_s": wall, "ratio": wall / bare, "target": TARGETS.get(name),
                     "rss_mib": statistics.median(s[1] for s in runs_of),
                     "loads": loaded(runs_of[-1][2]) if "companion" in name else None})
    return rows


def numba_cache_use(tree: Path, pycache: Path) -> tuple[int, int]:
    """(kernels loaded from numba's cache, kernels compiled and saved to it) by one more `companion plan`: what
    numba says of its cache with NUMBA_DEBUG_CACHE=1 (on stdout)."""
    out = subprocess.run([sys.executable, "-m", "companion", "plan", MISSION], cwd=tree, capture_output=True,
                         text=True, env=environment(tree, pycache, NUMBA_DEBUG_CACHE="1"), timeout=FLIGHT_TIMEOUT_S)
    said = out.stdout + out.stderr
    return said.count("[cache] data loaded"), said.count("[cache] data saved")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def memory_mib(pid: int) -> tuple[float, float]:
    """(RSS, private) MiB of a live process, from /proc/PID/smaps_rollup: private is its own pages (Private_Clean +
    Private_Dirty), RSS those and the shared ones it touched, such as the code of the libraries it runs."""
    fields = {line.split(":")[0]: int(line.split()[1]) for line in
              Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]}
    return fields["Rss"] / 1024.0, (fields["Private_Clean"] + fields["Private_Dirty"]) / 1024.0


def flight(tree: Path, pycache: Path, **extra: str) -> dict:
    """One paper-fig6 flight against `companion sim` in its own process: the companion's RSS before take-off (at
    its "arming ..." line) and at its peak, and what it loaded."""
    env = environment(tree, pycache, **extra)
    port = free_udp_port()
    sim = subprocess.Popen([sys.executable, "-m", "companion", "sim", "--mission", MISSION, "--out",
                            f"udpout:127.0.0.1:{port}", "--speedup", "20", "--lockstep"], cwd=tree, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with tempfile.TemporaryFile(mode="w+") as err:
        fly = subprocess.Popen([sys.executable, "-c", RUN_COMPANION, "fly", MISSION, "--connect",
                                f"udpin://127.0.0.1:{port}", "--lockstep", "--no-log"], cwd=tree, env=env,
                               stdout=subprocess.PIPE, stderr=err, text=True)
        before_takeoff = None
        try:
            deadline = time.monotonic() + FLIGHT_TIMEOUT_S
            for line in fly.stdout:  # type: ignore[union-attr]
                if before_takeoff is None and re.search(r"\] arming \.\.\.", line):
                    before_takeoff = memory_mib(fly.pid)
                if time.monotonic() > deadline:
                    break
            _, status, usage = os.wait4(fly.pid, 0)
            fly.returncode = os.waitstatus_to_exitcode(status)
        finally:
            if fly.returncode is None:
                fly.kill()
                fly.wait()
            sim.terminate()
            try:
                sim.wait(timeout=60)
            except subprocess.TimeoutExpired:
                sim.kill()
        err.seek(0)
        text = err.read()
    if fly.returncode != 0 or before_takeoff is None:
        raise SystemExit(f"bench_startup: the flight exited {fly.returncode} (arming seen: "
                         f"{before_takeoff is not None}): {text.strip()[-500:]}")
    return {"before_takeoff_mib": before_takeoff[0], "private_mib": before_takeoff[1],
            "peak_mib": usage.ru_maxrss / 1024.0, "loads": loaded(text)}


def flights(tree: Path, pycache: Path, runs: int) -> list[dict]:
    kinds = {"compiled kernels (numba)": {}, f"{PURE} (no numba)": {"COMPANION_PURE_ASTAR": "1"}}
    samples: dict[str, list[dict]] = {name: [] for name in kinds}
    for _ in range(runs):
        for name, extra in kinds.items():
            samples[name].append(flight(tree, pycache, **extra))
    return [{"flight": name, **{k: statistics.median(r[k] for r in rs) for k in ("before_takeoff_mib", "private_mib",
                                                                                "peak_mib")},
             "loads": rs[-1]["loads"]} for name, rs in samples.items() if rs]


# what a flight's memory is made of: a fresh process takes a flight's imports one step at a time, in the order a
# flight meets them, and says its memory after each; the last step is what --plot would add
COMPOSITION = (
    ("numpy", "import numpy"),
    ("pydantic and the mission model", "import companion.world.mission"),
    ("pymavlink (its dialect: the codec's messages)", "import pymavlink.dialects.v20.ardupilotmega"),
    ("the flight's shell, machine, planner and link", "import companion.commands.fly, companion.flight.shell"),
    ("MAVSDK (its modules and C++ library; its threads and buffers come with the connection)",
     "import mavsdk.asyncio, mavsdk.asyncio.plugins.action"),
    ("numba imported", "import numba"),
    ("the A* kernel loaded from numba's cache (LLVM and numba's CPU target set up)",
     "from companion.planner import astar; astar.warm_up()"),
    ("the hybrid step's kernels loaded", "from companion.planner import hybrid_kernels; hybrid_kernels.warm_up()"),
    ("(not in a flight: matplotlib, for --plot)", "import companion.plot, matplotlib.pyplot"),
)
# COMPOSITION's steps in one fresh process, memory_mib (this file's) read after each
PROBE = ("import os, sys\n"
         "sys.path.insert(0, sys.argv[1])\n"
         "from bench_startup import memory_mib\n"
         "print(*memory_mib(os.getpid()), flush=True)\n"
         "for step in sys.argv[2:]:\n"
         "    exec(step)\n"
         "    print(*memory_mib(os.getpid()), flush=True)\n")


def composition(tree: Path, pycache: Path) -> list[tuple[str, float, float]]:
    """(step, RSS MiB, private MiB) after the interpreter's start and after each step of COMPOSITION."""
    out = subprocess.run([sys.executable, "-c", PROBE, str(Path(__file__).resolve().parent),
                          *(code for _, code in COMPOSITION)], cwd=tree,
                         env=environment(tree, pycache), capture_output=True, text=True, timeout=FLIGHT_TIMEOUT_S)
    if out.returncode != 0:
        raise SystemExit(f"bench_startup: the memory probe failed: {out.stderr.strip()[-500:]}")
    figures = [tuple(float(x) for x in line.split()) for line in out.stdout.splitlines()]
    return [(name, rss, private) for name, (rss, private) in zip(["the interpreter"] + [n for n, _ in COMPOSITION],
                                                                  figures, strict=True)]


def commit_of(tree: Path) -> str:
    out = subprocess.run(["git", "-C", str(tree), "log", "-1", "--format=%h %s"], capture_output=True, text=True)
    return out.stdout.strip()[:90] if out.returncode == 0 else "(not a git checkout)"


def section(label: str, tree: Path, runs: int, rows: list[dict], cache: tuple[int, int], flown: list[dict],
            flight_runs: int, parts: list[tuple[str, float, float]]) -> str:
    load = " / ".join(f"{x:.2f}" for x in os.getloadavg())
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [f"<!-- bench_startup {label} -->", f"### {label}", "",
             f"Tree `{tree.name}` at `{commit_of(tree)}`; {when}, load average {load} (2 cores), Python "
             f"{sys.version.split()[0]}; medians of {runs} interleaved fresh processes after a warm-up run.", "",
             "| command | median wall | x `python -c pass` | target | peak RSS | imports (of the heavy ones) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        target = "" if r["target"] is None else (f"<= {r['target']:g}x: " + ("met" if r["ratio"] <= r["target"]
                                                                             else "missed"))
        loads = "" if r["loads"] is None else (", ".join(r["loads"]) or "none")
        lines.append(f"| `{r['command']}` | {r['median_s'] * 1e3:.0f} ms | {r['ratio']:.1f} | {target} | "
                     f"{r['rss_mib']:.0f} MiB | {loads} |")
    lines += ["", f"numba's cache in one more `companion plan {MISSION}` (NUMBA_DEBUG_CACHE=1): {cache[0]} "
              f"kernels loaded from it, {cache[1]} compiled."]
    if flown:
        lines += ["", f"paper-fig6 flown by `companion fly --connect ... --lockstep --no-log` against `companion sim "
                  f"--lockstep --speedup 20` in its own process; medians of {flight_runs}:", "",
                  "| companion | RSS before take-off | of it private | peak RSS | imports (of the heavy ones) |",
                  "|---|---|---|---|---|"]
        lines += [f"| {f['flight']} | {f['before_takeoff_mib']:.0f} MiB | {f['private_mib']:.0f} MiB | "
                  f"{f['peak_mib']:.0f} MiB | {', '.join(f['loads']) or 'none'} |" for f in flown]
    if parts:
        lines += ["", "What a flight's memory is made of: its imports one step at a time in a fresh process (private: "
                  "the process's own pages; the rest of RSS is shared library code it touched, such as LLVM's):", "",
                  "| step | RSS after | added | private after | added |", "|---|---|---|---|---|"]
        previous = (0.0, 0.0)
        for name, rss, private in parts:
            lines.append(f"| {name} | {rss:.1f} MiB | {rss - previous[0]:+.1f} | {private:.1f} MiB | "
                         f"{private - previous[1]:+.1f} |")
            previous = (rss, private)
    return "\n".join([*lines, f"<!-- /bench_startup {label} -->"])


HEADER = """# Start-up time and a flight's memory

Generated by `python tools/bench_startup.py --label LABEL --out docs/bench-startup.md` (tools/bench_startup.py
says how it measures); each section is one tree measured against a bare `python -c pass` in the same run.
Issue 21 item 5's targets: `companion --version` <= 8x a bare interpreter's start and `companion plan
missions/paper-fig6.json` <= 25x, after the first run, fresh processes, medians of 5. Issue 23 item 8: a
companion's RSS for a flight well under 200 MiB. Peak RSS is the process's ru_maxrss, counted from the fork: a
process smaller than the bench itself (`python -c pass`) reads as the bench's ~15 MiB.
"""


def write(out: Path, label: str, text: str) -> None:
    page = out.read_text(encoding="utf-8") if out.exists() else HEADER
    block = re.compile(rf"<!-- bench_startup {re.escape(label)} -->.*?<!-- /bench_startup {re.escape(label)} -->",
                       re.S)
    page = block.sub(lambda _: text, page) if block.search(page) else page.rstrip("\n") + "\n\n" + text + "\n"
    out.write_text(page, encoding="utf-8")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", type=Path, default=ROOT, help="the checkout to measure (default: this one)")
    ap.add_argument("--label", default="this tree", help="the section's title in the page (default: this tree)")
    ap.add_argument("--runs", type=int, default=5, help="fresh processes of each command (default 5)")
    ap.add_argument("--flights", type=int, default=1, help="flights of each kind (default 1; 0: none)")
    ap.add_argument("--out", type=Path, help="the Markdown page to write the section into (docs/bench-startup.md)")
    args = ap.parse_args()
    tree = args.tree.resolve()
    with tempfile.TemporaryDirectory(prefix="bench-startup-pyc-") as pycache:
        rows = startup(tree, Path(pycache), args.runs)
        cache = numba_cache_use(tree, Path(pycache))
        parts = []
        if args.flights:
            # a flight's modules compiled to byte code first (the compile of pymavlink's dialect alone leaves tens
            # of MiB behind in the process that does it): then what is measured is what an installed package does
            composition(tree, Path(pycache))
            parts = composition(tree, Path(pycache))
        flown = flights(tree, Path(pycache), args.flights)
    text = section(args.label, tree, args.runs, rows, cache, flown, args.flights, parts)
    if args.out:
        write(args.out, args.label, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
