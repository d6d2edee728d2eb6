"""Soak: a long flight under 5 % loss, with the sim in a process of its own, sampling both processes.

    python tools/soak.py                           # 30 simulated minutes, 5 % loss both ways, 5x, PX4 flavour
    python tools/soak.py --minutes 5 --speedup 4 --out docs/soak.md

It writes a lawn-mower mission over an open field with a few posts (long enough for --minutes of flight at
about 4 m/s), starts `companion sim` with `--loss` on it and `companion fly --connect` against it, and every
--every wall seconds reads each process's resident memory (VmRSS) and CPU time from /proc. Both run in
lockstep (`companion sim --lockstep`, `companion fly --connect ... --lockstep`), as `companion fly`
runs its built-in sim: the sim steps on only once each position is answered, so a loaded machine slows the
flight down instead of changing it. At the end it takes the companion's report (setpoint rate and
gaps as sent, the link's health), the sim's truth (the setpoints as the vehicle received them) and the log's
setpoints per stretch of five simulated minutes, and writes a Markdown summary. Not a test: nothing here
asserts, it measures. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CLK_TCK = os.sysconf("SC_CLK_TCK")
MEAN_SPEED_M_S = 4.0  # what a leg of the lawn-mower is flown at, about: sizes the mission for --minutes


def mission(minutes: float) -> dict:
    """An open field 240 m square with posts between the legs; legs 200 m long, 20 m apart, back and forth."""
    legs = max(int(minutes * 60 * MEAN_SPEED_M_S / 220) + 1, 2)
    rows = 10  # ten legs cover the field; then back over it again
    waypoints = []
    for k in range(legs):
        row = k % (2 * rows)
        y = 20.0 * (row if row < rows else 2 * rows - 1 - row)
        waypoints += [[210.0, y], [10.0, y]] if k % 2 == 0 else [[10.0, y], [210.0, y]]
    posts = [{"type": "circle", "center": [110.0 + 40 * (i % 2), 10.0 + 20 * i], "radius": 2.0}
             for i in range(9)]
    return {"name": f"soak-{minutes:g}min", "description": "tools/soak.py: lawn-mower legs over a field of posts",
            "start": [0.0, 0.0], "waypoints": waypoints,
            "world": {"bounds": [[-10.0, -10.0], [230.0, 230.0]], "obstacles": posts}}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sample(pid: int) -> tuple[float, float] | None:
    """(RSS MiB, CPU s) of a live process."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    rss_kb = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
    return rss_kb / 1024.0, (int(stat[11]) + int(stat[12])) / CLK_TCK


def tag_gaps(log: Path, window_s: float = 300.0) -> list[tuple[float, float, int]]:
    """Per window of vehicle time: (start s, longest gap s between the positions answered, setpoints), from the
    time_boot_ms tags of the setpoints the companion sent in flight (what it answered, in the vehicle's time)."""
    from pymavlink import mavutil

    sys.path.insert(0, str(ROOT))
    from companion.link.ids import COMPANION_COMPONENT, LINK_SENT  # the checkout's, as the flights it starts

    conn = mavutil.mavlink_connection(str(log))
    tags = []
    while (m := conn.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        if m._link == LINK_SENT and m.get_srcComponent() == COMPANION_COMPONENT:
            tags.append(m.time_boot_ms * 1e-3)
    tags = sorted(set(tags))
    out: list[tuple[float, float, int]] = []
    if len(tags) < 2:
        return out
    t0 = tags[0]
    k = 0
    while k < len(tags):
        start = t0 + len(out) * window_s
        chunk = [t for t in tags[k:] if t < start + window_s]
        gaps = [b - a for a, b in zip(chunk, chunk[1:], strict=False)]
        out.append((start - t0, max(gaps, default=0.0), len(chunk)))
        k += len(chunk)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated minutes of flight (default 30)")
    ap.add_argument("--speedup", type=float, default=5.0, help="the sim's speedup, a cap in lockstep (default 5)")
    ap.add_argument("--loss", type=float, default=0.05, help="loss both ways (default 0.05)")
    ap.add_argument("--autopilot", default="px4", choices=["px4", "ardupilot"])
    ap.add_argument("--every", type=float, default=5.0, help="wall seconds between samples (default 5)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "soak.md")
    ap.add_argument("--keep", type=Path, help="keep the mission, log, report and truth in this folder")
    args = ap.parse_args()

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="soak-"))
    work.mkdir(parents=True, exist_ok=True)
    mission_file, truth, log, report = work / "mission.json", work / "truth.json", work / "f.tlog", work / "r.json"
    mission_file.write_text(json.dumps(mission(args.minutes), indent=1))
    port = free_port()
    py = [sys.executable, "-m", "companion.commands.cli"]
    sim = subprocess.Popen([*py, "sim", "--mission", str(mission_file), "--autopilot", args.autopilot,
                            "--out", f"udpout:127.0.0.1:{port}", "--speedup", str(args.speedup),
                            "--loss", str(args.loss), "--truth", str(truth), "--lockstep"], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    fly = subprocess.Popen([*py, "fly", str(mission_file), "--connect", f"udpin://127.0.0.1:{port}",
                            "--log", str(log), "--report", str(report), "--stall", "120", "--lockstep"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples: list[tuple[float, tuple | None, tuple | None]] = []
    wall0 = time.monotonic()
    try:
        while fly.poll() is None:
            samples.append((time.monotonic() - wall0, sample(sim.pid), sample(fly.pid)))
            time.sleep(args.every)
        fly_out, fly_err = fly.communicate()
    finally:
        if fly.poll() is None:
            fly.kill()
        sim.terminate()  # SIGTERM: it stops and writes its truth
        try:
            sim.wait(timeout=60)
        except subprocess.TimeoutExpired:
            sim.kill()
    wall = time.monotonic() - wall0
    r = json.loads(report.read_text()) if report.exists() else {}
    t = json.loads(truth.read_text()) if truth.exists() else {}
    write_summary(args, samples, wall, r, t, tag_gaps(log) if log.exists() else [], fly.returncode,
                  fly_out.strip().splitlines()[-4:])
    print(args.out.read_text())
    return 0


def write_summary(args, samples, wall, report, truth, windows, code, last_lines) -> None:
    rows = [(w, s, c) for w, s, c in samples if s is not None and c is not None]
    warm = [x for x in rows if x[0] >= 60.0] or rows  # after a minute of wall time: imports, MAVSDK, take-off

    def rss(x, k):
        return x[k][0]

    def cpu_pct(k):
        a, b = warm[0], warm[-1]
        return 100.0 * (b[k][1] - a[k][1]) / max(b[0] - a[0], 1e-9)

    link = report.get("link") or {}
    received, lost = link.get("frames_received") or 0, link.get("frames_lost") or 0
    sp = truth.get("setpoints") or {}
    lines = [
        "# Soak: a long flight under loss, both processes sampled",
        "",
        f"`python tools/soak.py --minutes {args.minutes:g} --speedup {args.speedup:g} --loss {args.loss:g}` "
        f"({args.autopilot} flavour; the sim in its own process, in lockstep, {args.speedup:g}x at most; "
        f"`companion fly --connect --lockstep`). {len(samples)} samples every {args.every:g} s of wall time, "
        f"{wall / 60:.1f} min of wall time in all; warm-up = the first minute. Machine: 2 cores shared with other "
        f"work (load average {os.getloadavg()[0]:.1f} at the end).",
        "",
        f"Outcome: exit {code}, {report.get('ending')} ({report.get('reason') or 'reached'}), "
        f"flight {report.get('flight_time_s', 0) / 60:.1f} simulated min, path {report.get('path_length_m', 0):.0f} m, "
        f"min clearance {report.get('min_clearance_m')} m, collided: {report.get('collided')}.",
        "",
        "| process | RSS after warm-up | RSS at the end | growth | CPU (mean after warm-up) |",
        "|---|---|---|---|---|",
    ]
    for k, name in ((1, "sim"), (2, "companion")):
        if warm:
            a, b = rss(warm[0], k), rss(warm[-1], k)
            lines.append(f"| {name} | {a:.1f} MiB | {b:.1f} MiB | {b - a:+.1f} MiB | {cpu_pct(k):.0f} % of a core |")
    lines += [
        "",
        "Setpoints, in vehicle time:",
        "",
        f"- as sent (the companion's report): {report.get('setpoint_rate_hz')} Hz, longest gap "
        f"{report.get('max_setpoint_gap_s')} s;",
        f"- as the vehicle received them (the sim's truth, in OFFBOARD): {sp.get('in_offboard')} setpoints, longest "
        f"gap {sp.get('max_gap_s')} s (at t = {sp.get('max_gap_at_s')} s), {sp.get('gaps_over_0_1_s')} gaps over "
        f"0.1 s, {sp.get('gaps_over_0_5_s')} over 0.5 s;",
        f"- the link (companion's side): {received} frames received, {lost} lost by sequence number "
        f"({100 * lost / max(received + lost, 1):.1f} %), {link.get('invalid_frames')} invalid.",
        "",
        "Per five simulated minutes (from the log: the longest gap between positions the companion answered):",
        "",
        "| from (vehicle min) | setpoints | longest gap |",
        "|---|---|---|",
    ]
    lines += [f"| {start / 60:.0f} | {n} | {gap:.3f} s |" for start, gap, n in windows]
    lines += ["", "RSS over the run (MiB, every tenth sample):", "", "| wall s | sim | companion |", "|---|---|---|"]
    lines += [f"| {w:.0f} | {s[0]:.1f} | {c[0]:.1f} |" for w, s, c in rows[::10]]
    lines += ["", "Last lines of the flight:", "", "```", *last_lines, "```", ""]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
