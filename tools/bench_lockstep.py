"""Lockstep at --speedup max: paper-fig6 flown with the codec's fast path and without it, side by side.

    python tools/bench_lockstep.py [--runs 3] [--autopilot px4 ardupilot] [--profile] [--out docs/bench-lockstep.md]

Not a test: it prints a Markdown page (and writes it with --out). Each round flies
`companion fly missions/paper-fig6.json --speedup max` once per flavour and codec, the codecs' order swapped
every round (interleaved, so a noisy moment of the shared machine costs both alike); "pymavlink" is the same
command with COMPANION_PURE_CODEC=1 (the codec on pymavlink alone), "fast path" without it. Each flight writes
its log, as `companion fly` does by default, and the figures come from its report and its log:

- speedup: the report's (vehicle seconds per wall second over the whole flight, first frame to last);
- in control: the same over the stretch the companion streams setpoints (first to last setpoint sent, vehicle
  time from their tags): the lockstep proper, where the sim waits for each answer;
- free: the rest (discovery, arming, take-off, landing): the sim paces itself there (sim/lockstep.py's
  FREE_SPEEDUP for discovery and arming, 1x while armed on the ground, unpaced for the autopilot's own take-off
  and landing), so it bounds the whole flight's speedup whatever the lockstep does: "ceiling" is the speedup the
  flight would reach if the stretch in control took no wall time at all;
- wall ms a step: the stretch in control's wall time over the setpoints sent in it (one a position answered);
- CPU: user + system seconds of the flight's process (the companion and the sim inside it; mavsdk_server too
  when it is reaped), start-up included; CPU / wall: of one core, over the process's whole life.

--free-speedup N adds a what-if, "fast path, free N x": the same flight with the sim's free pace raised to N (patched
into sim/lockstep.py's Lockstep in the flight's process, nothing else changed), to measure how far that bound
moves and whether the flight still ends the same; its rows also give the pace's slip (the vehicle seconds the sim's
gate asked for but could not step in time: Lockstep.slipped_s, read in the flight's process).

--profile adds one py-spy recording a flavour and codec (py-spy must be installed: `pip install py-spy`), its
samples put in the shares of the table (the innermost frame of ours or of a library that each sample is in).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.link.ids import LINK_SENT  # noqa: E402
from companion.link.tlog import read_tlog  # noqa: E402

MISSION = "missions/paper-fig6.json"
CODECS = {"pymavlink": {"COMPANION_PURE_CODEC": "1"}, "fast path": {"COMPANION_PURE_CODEC": "0"}}
# the what-if: `companion fly` with the sim's free pace raised (its one Lockstep is built with keywords only)
FREE_PACE = """import atexit, json, sys
from companion.sim import lockstep
from companion.commands.cli import main
built, gates = lockstep.Lockstep.__init__, []
def faster(self, *args, **kwargs):
    kwargs.setdefault("free_speedup", {pace})
    built(self, *args, **kwargs)
    gates.append(self)
lockstep.Lockstep.__init__ = faster
atexit.register(lambda: gates and print("lockstep-stats " + json.dumps(dict(slipped_s=gates[0].slipped_s,
                                         guard_trips=gates[0].guard_trips)), file=sys.stderr))
sys.exit(main(sys.argv[1:]))
"""
TARGET = 50.0

# (share, where): the first rule a sample matches names its share. Start-up and waiting look at the whole stack and
# at the leaf; the rest at the innermost frame in one of these places (so pymavlink called by the sim is pymavlink's).
STARTUP = ("importlib", "numba/", "llvmlite/", "argparse.py")
WAITING_LEAVES = ("EpollSelector.select", "_worker", "Condition.wait", "Event.wait")
SYSCALL_LEAVES = ("UdpEndpoint.sendto", "UdpEndpoint._drain", "TlogWriter.write")
PLACES = [
    ("pymavlink (encode, decode)", ("pymavlink/",)),
    ("codec and fast path (ours)", ("companion/link/codec.py", "companion/link/fastpath.py")),
    ("MAVSDK (Python side, gRPC)", ("mavsdk/", "grpc/")),
    ("sim: physics (vehicle, position control, sensor)", ("sim/vehicle.py", "sim/position_control.py",
                                                          "sim/sensor.py", "sim/truth.py")),
    ("sim: autopilot, protocol, lockstep, shell", ("sim/",)),
    ("planner (and the world it reads)", ("companion/planner/", "companion/world/")),
    ("flight machine (and drive loop)", ("companion/flight/machine.py", "companion/flight/frames.py",
                                         "companion/flight/flying.py", "companion/flight/requests.py",
                                         "companion/flight/drive.py",
                                         "companion/flight/offboard.py", "companion/flight/journal.py",
                                         "companion/flight/report.py")),
    ("flight shell (asyncio side)", ("companion/flight/",)),
    ("link: relay, log, clock", ("companion/link/",)),
    ("asyncio and thread hand-offs", ("asyncio/", "concurrent/", "threading.py", "selectors.py", "queue.py")),
]


def share_of(stack: list[tuple[str, str]]) -> str:
    """The share one sample (its frames root first, each (function, file)) counts in."""
    if any(pattern in file for _, file in stack for pattern in STARTUP):
        return "start-up (imports, numba's cache, arguments)"
    leaf = stack[-1][0] if stack else ""
    if leaf in WAITING_LEAVES:
        return "waiting (select, the machine thread's queue)"
    if leaf in SYSCALL_LEAVES:
        return "UDP and log syscalls (sendto, recvfrom, write)"
    for _, file in reversed(stack):
        for name, places in PLACES:
            if any(place in file for place in places):
                return name
    return "other"


def shares(speedscope: Path) -> Counter:
    doc = json.loads(speedscope.read_text())
    frames = [(f["name"], f.get("file", "")) for f in doc["shared"]["frames"]]
    counts: Counter = Counter()
    for profile in doc["profiles"]:
        for sample in profile["samples"]:
            counts[share_of([frames[i] for i in sample])] += 1
    return counts


def log_figures(tlog: Path) -> dict:
    """From the flight's log: the vehicle seconds its frames span, and the stretch in control (first to last
    setpoint sent) in vehicle seconds (the setpoints' tags) and wall seconds (their log stamps)."""
    first = last = None
    boots = []
    steps = 0
    for rec in read_tlog(tlog):
        kind = rec.msg.get_type()
        if rec.link == LINK_SENT:
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                point = (rec.msg.time_boot_ms / 1000.0, rec.t_s)
                steps += 1
                first = first or point
                last = point
        elif kind != "BAD_DATA" and hasattr(rec.msg, "time_boot_ms"):
            boots.append(rec.msg.time_boot_ms)
    if first is None or last is None or last[1] <= first[1] or not boots:
        return {}
    return {"vehicle_s": (max(boots) - min(boots)) / 1000.0, "control_vehicle_s": last[0] - first[0],
            "control_wall_s": last[1] - first[1], "steps": steps}


def fly(autopilot: str, codec: str, workdir: Path, profile: Path | None = None, free_pace: float | None = None) -> dict:
    report, tlog = workdir / "report.json", workdir / "flight.tlog"
    for p in (report, tlog):
        p.unlink(missing_ok=True)
    launch = ["-m", "companion"] if free_pace is None else ["-c", FREE_PACE.format(pace=float(free_pace))]
    cmd = [sys.executable, *launch, "fly", MISSION, "--speedup", "max", "--autopilot", autopilot,
           "--log", str(tlog), "--report", str(report)]
    if profile is not None:
        cmd = ["py-spy", "record", "--rate", "200", "--format", "speedscope", "-o", str(profile), "--", *cmd]
    env = dict(os.environ, PYTHONPATH=str(ROOT), **CODECS["fast path" if codec not in CODECS else codec])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0 or not report.exists():
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    r = json.loads(report.read_text())
    out = {"speedup": r["speedup"], "ending": r["ending"], "path_m": r["path_length_m"], "process_wall_s": wall,
           "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), **log_figures(tlog)}
    for line in done.stderr.splitlines():
        if line.startswith("lockstep-stats "):
            out.update(json.loads(line.removeprefix("lockstep-stats ")))
    if "vehicle_s" in out and r["speedup"]:
        out["flight_wall_s"] = out["vehicle_s"] / r["speedup"]
        out["free_vehicle_s"] = out["vehicle_s"] - out["control_vehicle_s"]
        out["free_wall_s"] = max(out["flight_wall_s"] - out["control_wall_s"], 1e-9)
    return out


def med(runs: list[dict], key: str) -> float:
    values = [r[key] for r in runs if key in r]
    return statistics.median(values) if values else float("nan")


def table(results: dict[tuple[str, str], list[dict]], flavours: list[str], variants: list[str]) -> list[str]:
    rows = ["| flavour | codec | speedup (report) | in control | wall ms a step in control | free stretch "
            "(vehicle s at x) | the pace's slip (vehicle s) | ceiling | CPU s | process wall s | CPU / wall | "
            "flights |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for flavour in flavours:
        for codec in variants:
            runs = results[(flavour, codec)]
            control = med(runs, "control_vehicle_s") / med(runs, "control_wall_s")
            step_ms = 1000 * med(runs, "control_wall_s") / med(runs, "steps")
            free_x = med(runs, "free_vehicle_s") / med(runs, "free_wall_s")
            ceiling = med(runs, "vehicle_s") / med(runs, "free_wall_s")
            endings = Counter(r["ending"] for r in runs)
            each = ", ".join(f"{r['speedup']:.1f}" for r in runs)
            slip = f"{med(runs, 'slipped_s'):.1f}" if any("slipped_s" in r for r in runs) else "not read"
            rows.append(f"| {flavour} | {codec} | **{med(runs, 'speedup'):.1f}x** ({each}) | {control:.1f}x | "
                        f"{step_ms:.2f} | {med(runs, 'free_vehicle_s'):.1f} s at {free_x:.1f}x | {slip} | "
                        f"{ceiling:.0f}x | "
                        f"{med(runs, 'cpu_s'):.2f} | {med(runs, 'process_wall_s'):.1f} | "
                        f"{med(runs, 'cpu_s') / med(runs, 'process_wall_s'):.0%} | "
                        f"{', '.join(f'{n} {e}' for e, n in endings.items())} |")
    return rows


def paired(results: dict[tuple[str, str], list[dict]], flavours: list[str], variants: list[str]) -> list[str]:
    """Each variant against pymavlink flown in the same round (the machine's load drifts between rounds)."""
    lines = ["Paired by round (the median over the rounds of each flight's ratio to pymavlink's flight of the same "
             "round):", ""]
    for flavour in flavours:
        base = results[(flavour, "pymavlink")]
        for codec in variants[1:]:
            runs = results[(flavour, codec)]
            ratio = statistics.median(r["speedup"] / b["speedup"] for r, b in zip(runs, base, strict=True))
            control = [(r["control_vehicle_s"] / r["control_wall_s"]) / (b["control_vehicle_s"] / b["control_wall_s"])
                       for r, b in zip(runs, base, strict=True) if "control_wall_s" in r and "control_wall_s" in b]
            lines.append(f"- {flavour}, {codec}: {ratio:.2f}x the speedup"
                         + (f", {statistics.median(control):.2f}x in control" if control else ""))
    return lines


def share_table(profiles: dict[tuple[str, str], Counter], flavours: list[str]) -> list[str]:
    names = sorted({n for c in profiles.values() for n in c}, key=lambda n: -sum(c[n] for c in profiles.values()))
    cols = [(f, c) for f in flavours for c in CODECS if (f, c) in profiles]
    rows = ["| share of the samples | " + " | ".join(f"{f}, {c}" for f, c in cols) + " |",
            "|---|" + "---|" * len(cols)]
    for name in names:
        rows.append(f"| {name} | " + " | ".join(f"{100 * profiles[k][name] / sum(profiles[k].values()):.1f} %"
                                                for k in cols) + " |")
    rows.append("| samples (200 a second, every thread) | " + " | ".join(str(sum(profiles[k].values()))
                                                                        for k in cols) + " |")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    p.add_argument("--runs", type=int, default=3, help="flights per flavour and codec (default 3; the median)")
    p.add_argument("--autopilot", nargs="+", default=["px4", "ardupilot"], choices=["px4", "ardupilot"])
    p.add_argument("--profile", action="store_true", help="add one py-spy recording a flavour and codec")
    p.add_argument("--free-speedup", type=float, metavar="N",
                   help="add the what-if: the fast path with the sim's free pace raised to N (see above)")
    p.add_argument("--out", type=Path, help="write the page here (docs/bench-lockstep.md)")
    args = p.parse_args(argv)
    if args.profile and shutil.which("py-spy") is None:
        p.error("--profile needs py-spy (pip install py-spy)")
    load0 = os.getloadavg()
    variants = list(CODECS)
    what_if = f"fast path, free {args.free_speedup:g}x" if args.free_speedup else None
    if what_if:
        variants.append(what_if)
    results: dict[tuple[str, str], list[dict]] = {(f, c): [] for f in args.autopilot for c in variants}
    profiles: dict[tuple[str, str], Counter] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for i in range(args.runs):
            for flavour in args.autopilot:
                order = variants if i % 2 == 0 else variants[::-1]
                for codec in order:
                    r = fly(flavour, codec, work, free_pace=args.free_speedup if codec == what_if else None)
                    results[(flavour, codec)].append(r)
                    print(f"round {i + 1}: {flavour:9} {codec:20} {r['speedup']:5.1f}x  {r['ending']}", file=sys.stderr)
        if args.profile:
            for flavour in args.autopilot:
                for codec in CODECS:
                    svg = work / "profile.json"
                    fly(flavour, codec, work, profile=svg)
                    profiles[(flavour, codec)] = shares(svg)
    load1 = os.getloadavg()
    lines = ["# Lockstep at --speedup max: paper-fig6, the codec's fast path against pymavlink", "",
             f"Generated by `python tools/bench_lockstep.py --runs {args.runs} --autopilot {' '.join(args.autopilot)}"
             f"{f' --free-speedup {args.free_speedup:g}' if what_if else ''}{' --profile' if args.profile else ''} "
             f"--out docs/bench-lockstep.md` (see the script's docstring for "
             f"what each column is). {args.runs} flights per flavour and codec, interleaved; medians. Load average "
             f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end, on {os.cpu_count()} cores (the machine is "
             f"shared: the figures are what this machine gave then, not an idle machine's).", "",
             f"Target: >= {TARGET:g}x (the report's speedup), both flavours.", "",
             *table(results, args.autopilot, variants), "", *paired(results, args.autopilot, variants), ""]
    if profiles:
        lines += ["## Where the time goes (py-spy, one flight each)", "", *share_table(profiles, args.autopilot), ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        previous = args.out.read_text() if args.out.exists() else ""
        marker = "<!-- notes -->"
        notes = previous[previous.index(marker):] if marker in previous else marker + "\n"
        args.out.write_text(text + "\n" + notes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
