"""Soak: a long flight under 5 % loss, with the sim in a process of its own, sampling both processes.

    python tools/soak.py                           # 30 simulated minutes, 5 % loss both ways, 5x, PX4 flavour
    python tools/soak.py --minutes 5 --speedup 4 --out docs/soak.md

It writes a lawn-mower mission over an open field with a few posts (long enough for --minutes of flight at
about 4 m/s), starts `companion sim` with `--loss` on it and `companion fly --connect` against it, and every
--every wall seconds reads each process's resident memory (VmRSS, and the private part of it from smaps_rollup)
and CPU time from /proc; the companion's also when it says "arming ..." (before take-off), and each sample is
placed in vehicle time by the companion's newest stamped line (its progress lines in flight). Both run in
lockstep (`companion sim --lockstep`, `companion fly --connect ... --lockstep`), as `companion fly`
runs its built-in sim: the sim steps on only once each position is answered, so a loaded machine slows the
flight down instead of changing it. At the end it takes the companion's report (setpoint rate and
gaps as sent, the link's health), the sim's truth (the setpoints as the vehicle received them) and the log's
setpoints per stretch of five simulated minutes, and writes a Markdown summary. Not a test: nothing here
asserts, it measures. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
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


def sample(pid: int) -> tuple[float, float, float] | None:
    """(RSS MiB, CPU s, private MiB) of a live process: private is its own pages (smaps_rollup's Private_Clean +
    Private_Dirty: its heap, its Python objects, what it wrote), the rest of RSS is shared library code and
    data it touched, which the kernel can take back and read again from the file."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        rollup = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    rss_kb = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
    private_kb = sum(int(line.split()[1]) for line in rollup.splitlines()
                     if line.startswith(("Private_Clean:", "Private_Dirty:")))
    return rss_kb / 1024.0, (int(stat[11]) + int(stat[12])) / CLK_TCK, private_kb / 1024.0


STAMP = re.compile(r"^\[\s*([0-9.]+) s\] (.*)")  # a piped line of `companion fly`: vehicle seconds, then the text


class Console:
    """`companion fly`'s stdout, read as it comes (a pipe left unread would block the flight once full): the
    vehicle time of its newest line, whether that line was a progress line in flight, the companion's memory
    when it said "arming ..." (before take-off), and its last lines."""

    def __init__(self, fly: subprocess.Popen) -> None:
        self.fly, self.vehicle_s, self.flying, self.before_takeoff = fly, None, False, None
        self.lines: list[str] = []
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        for line in self.fly.stdout:
            if (m := STAMP.match(line)) is not None:
                self.vehicle_s = float(m.group(1))
                self.flying = m.group(2).startswith("flying:")
                if self.before_takeoff is None and m.group(2).startswith("arming ..."):
                    self.before_takeoff = sample(self.fly.pid)
                    # the peak RSS counted from here (ru_maxrss at its exit): "5" resets it (proc(5), clear_refs);
                    # the start-up's peak (numba loading, before fly lets LLVM's pages go) is not the flight's
                    with contextlib.suppress(OSError):
                        Path(f"/proc/{self.fly.pid}/clear_refs").write_text("5")
            self.lines = [*self.lines[-3:], line.rstrip()]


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
                           stdout=subprocess.PIPE, stderr=(work / "fly.err").open("w"), text=True)
    samples: list[tuple] = []  # (wall s, sim, companion, vehicle s of the companion's newest line, in flight)
    wall0 = time.monotonic()
    console = Console(fly)
    peak_mib = None  # the companion's peak RSS from take-off to its exit (ru_maxrss; see Console)
    try:
        while True:
            pid, status, usage = os.wait4(fly.pid, os.WNOHANG)
            if pid:
                fly.returncode, peak_mib = os.waitstatus_to_exitcode(status), usage.ru_maxrss / 1024.0
                break
            samples.append((time.monotonic() - wall0, sample(sim.pid), sample(fly.pid), console.vehicle_s,
                            console.flying))
            time.sleep(args.every)
        console.thread.join()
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
                  console.lines, console.before_takeoff, peak_mib)
    print(args.out.read_text())
    return 0


def write_summary(args, samples, wall, report, truth, windows, code, last_lines, before_takeoff, peak_mib) -> None:
    rows = [x for x in samples if x[1] is not None and x[2] is not None]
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
    lines += ["", *companion_memory(rows, before_takeoff, peak_mib), ""]
    lines += ["RSS over the run (MiB, every tenth sample; private: the companion's own pages):", "",
              "| wall s | vehicle min | sim | companion | of it private |", "|---|---|---|---|---|"]
    lines += [f"| {w:.0f} | {'-' if v is None else f'{v / 60:.1f}'} | {s[0]:.1f} | {c[0]:.1f} | {c[2]:.1f} |"
              for w, s, c, v, _ in rows[::10]]
    lines += ["", "Last lines of the flight:", "", "```", *last_lines, "```", ""]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))


def companion_memory(rows: list[tuple], before_takeoff: tuple | None, peak_mib: float | None) -> list[str]:
    """The companion's memory at the moments issue 23 item 8 names: before take-off, from vehicle minute 10 (the
    tracks full, the field mapped) to its last sample in flight, and to its last sample of all (the last before
    the process exited: it may come before the report is built, a second at the end), and its peak RSS from
    take-off to its exit (ru_maxrss, reset at "arming ...": the landing and the report's build included)."""
    def cell(x: tuple | None) -> str:
        return "-" if x is None else f"{x[0]:.1f} MiB ({x[2]:.1f} private)"

    minute10 = next((x for x in rows if x[3] is not None and x[3] >= 600.0), None)
    in_flight = [x for x in rows if x[4]]
    last_flying, last = (in_flight[-1] if in_flight else None), (rows[-1] if rows else None)

    def growth(x: tuple | None) -> str:
        if x is None or minute10 is None:
            return "-"
        return f"{x[2][0] - minute10[2][0]:+.1f} MiB ({x[2][2] - minute10[2][2]:+.1f} private)"

    def at(x: tuple | None) -> str:
        return "-" if x is None or x[3] is None else f"{x[3] / 60:.1f}"

    return ["The companion's memory (RSS, and of it private: its own pages; the rest is shared library code it "
            "touched):", "",
            "| before take-off | at vehicle minute 10 | growth in flight (minute 10 to the last sample in flight) "
            "| growth to the last sample | peak RSS (take-off to exit) |", "|---|---|---|---|---|",
            f"| {cell(before_takeoff)} | {cell(minute10 and minute10[2])} | {growth(last_flying)} (to minute "
            f"{at(last_flying)}) | {growth(last)} (minute {at(last)}) | "
            f"{'-' if peak_mib is None else f'{peak_mib:.1f} MiB'} |"]


if __name__ == "__main__":
    sys.exit(main())
