"""Fly every shipped mission with two versions of companion, side by side in one run, and compare.

    python tools/bench_before_after.py --before /path/to/old/checkout [--speedup 5 10] [--autopilot px4 ardupilot]

Each flight is `companion fly MISSION --speedup X --autopilot A --log ...` run as a subprocess of that
checkout (PYTHONPATH points at it), interleaved before/after so that machine noise hits both alike. The
figures come from the flight logs, the same way for both versions (an old version's report may not have
them): the flight runs from the first setpoint sent while the vehicle is armed in offboard (PX4 OFFBOARD,
ArduPilot GUIDED, which ArduPilot is in before it takes off) to the first heartbeat in another mode; the
track is LOCAL_POSITION_NED in between, its times the vehicle's; time_ratio is the flight time over the
least time of that track from rest to rest at the mission's max_speed and max_acceleration (`min_time_s`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.flight.offboard import is_autopilot_heartbeat, is_offboard_mode  # noqa: E402
from companion.planner.profile import Limits, min_time_s  # noqa: E402
from companion.world import geometry  # noqa: E402
from companion.world.load import load_mission  # noqa: E402


def log_figures(log: Path, mission_path: Path) -> dict:
    m = load_mission(mission_path)
    conn = mavutil.mavlink_connection(str(log))
    started = ended = in_offboard = False
    track, sends = [], []
    sx, sy = m.start
    anchor = None
    while (msg := conn.recv_match()) is not None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and is_autopilot_heartbeat(msg):
            in_offboard = is_offboard_mode(msg) and bool(msg.base_mode & 128)
            ended = ended or (started and not is_offboard_mode(msg))
        elif kind == "LOCAL_POSITION_NED":
            if anchor is None:
                anchor = (msg.x, msg.y)
            if started and not ended:
                track.append((msg.time_boot_ms / 1000.0, msg.x - anchor[0] + sx, msg.y - anchor[1] + sy))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and not ended:
            started = started or in_offboard
            if started and track:
                sends.append(track[-1][0])
    if len(track) < 2:
        return {"flight_time_s": None}
    pts = [(x, y) for _, x, y in track]
    flight = track[-1][0] - track[0][0]
    fastest = min_time_s(pts, Limits(m.vehicle.max_speed, m.vehicle.max_acceleration))
    length = geometry.path_length(pts)
    gaps = [b - a for a, b in zip(sends, sends[1:], strict=False)]
    return {"flight_time_s": round(flight, 1), "path_m": round(length, 1), "time_ratio": round(flight / fastest, 2),
            "mean_m_s": round(length / flight, 2), "min_clear_m": round(geometry.min_clearance(m.shapes(), pts), 2),
            "sp_hz": round(len(sends) / flight, 1), "gap_s": round(max(gaps), 3) if gaps else None}


def fly(tree: Path, mission: Path, autopilot: str, speedup: float, out: Path, extra: list[str]) -> dict:
    log = out / f"{mission.stem}-{autopilot}-{speedup:g}.tlog"
    cmd = [sys.executable, "-c", "import sys; from companion.commands.cli import main; sys.exit(main())", "fly",
           str(mission), "--speedup", f"{speedup:g}", "--autopilot", autopilot, "--log", str(log),
           "--report", str(log.with_suffix(".report.json")), *extra]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run(cmd, cwd=out, env=env, capture_output=True, text=True, timeout=1800)
    report = json.loads(log.with_suffix(".report.json").read_text()) if log.with_suffix(".report.json").exists() \
        else {}
    row = {"exit": proc.returncode, "reached": report.get("reached"), "reason": report.get("reason")}
    if log.exists():
        row.update(log_figures(log, mission))
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--before", type=Path, required=True, help="a checkout of the old version")
    p.add_argument("--after", type=Path, default=ROOT, help="a checkout of the new version (default: this one)")
    p.add_argument("--missions", nargs="*", type=Path,
                   default=sorted((ROOT / "missions").glob("*.json")))
    p.add_argument("--autopilot", nargs="+", default=["px4", "ardupilot"])
    p.add_argument("--speedup", nargs="+", type=float, default=[5.0, 10.0])
    p.add_argument("--keep", type=Path, help="keep the logs and reports in this folder")
    p.add_argument("--after-args", nargs=argparse.REMAINDER, default=[], help="extra fly arguments for the new one")
    args = p.parse_args()
    cols = ("exit", "reached", "flight_time_s", "time_ratio", "mean_m_s", "path_m", "min_clear_m", "sp_hz", "gap_s")
    print("| mission | autopilot | x | version | " + " | ".join(cols) + " |")
    print("|" + "---|" * (4 + len(cols)))
    ratios: dict[str, list[float]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.keep or scratch
        for mission in args.missions:
            for autopilot in args.autopilot:
                for speedup in args.speedup:
                    for version, tree, extra in (("before", args.before, []), ("after", args.after, args.after_args)):
                        out = Path(tmp) / version
                        out.mkdir(exist_ok=True)
                        row = fly(tree, mission.resolve(), autopilot, speedup, out, extra)
                        if row.get("time_ratio"):
                            ratios[version].append(row["time_ratio"])
                        cells = " | ".join(str(row.get(c, "")) for c in cols)
                        note = f" {row['reason']}" if row.get("reason") else ""
                        print(f"| {mission.stem} | {autopilot} | {speedup:g} | {version} | {cells} |{note}", flush=True)
    for version, values in ratios.items():
        if values:
            print(f"{version}: time_ratio median {statistics.median(values):.2f}, max {max(values):.2f} "
                  f"over {len(values)} flights", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
