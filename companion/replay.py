"""`companion replay`: read, summarise, plot, re-stream and re-check a recorded flight.

    LOG.tlog (+ LOG.json, the sidecar `companion fly` writes) --> records, in file order
        |-- link 0 (from the vehicle) --> OffboardController (offboard.py, the flight's own logic)
        |                                      --> setpoints it computes now, by the time_boot_ms they answer
        |-- link 3 (sent), component 196  --> setpoints the flight sent: --check compares the two
        '-- everything                    --> the summary: vehicle, phases, modes and who set them, rates

The flight logic is sans-I/O and deterministic, and the relay logged the vehicle's frames in the order
it fed them to the controller, so feeding the same frames with the same times rebuilds the same state:
the track, the holds, the planner's statistics and every setpoint come from one implementation, the one
that flew. The replay reads only the standard .tlog (pymavlink reads it too) plus the sidecar, which
says how to rebuild the controller (mission, speedup, t0, sensing flags).

Exit codes: 0 usable (and, with --check, every setpoint agrees), 1 a --check divergence,
2 nothing usable (not a log, empty, no mission for --check or --plot, bad arguments).
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.mission import Mission, MissionError, load_mission, parse_mission

if TYPE_CHECKING:  # the codec and the controller pull in pymavlink and numpy: only when a log is read
    from companion.offboard import OffboardController, Setpoint
    from companion.tlog import Skip, TlogRecord

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
# The logged setpoint is float32: it resolves 0.5 mm or better within 8 km of the local origin, so 1 mm
# absorbs the rounding of any real flight and still catches any change a planner edit would make.
TOLERANCE_M = 1e-3
MAVSDK_COMPID, COMPANION_COMPID, AUTOPILOT_COMPID = 195, 196, 1
MAV_AUTOPILOT_NAMES = {12: "PX4", 3: "ArduPilot"}
MAV_TYPE_NAMES = {1: "fixed wing", 2: "quadrotor", 13: "hexarotor", 14: "octorotor", 10: "ground rover"}
SEVERITY = ["EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG"]
# commands (and what they are called) after which the autopilot changes its mode on its own account
MODE_COMMANDS = {176: "DO_SET_MODE", 22: "NAV_TAKEOFF", 21: "NAV_LAND", 20: "NAV_RETURN_TO_LAUNCH",
                 17: "NAV_LOITER_UNLIM", 192: "DO_REPOSITION", 300: "MISSION_START", 252: "NAV_GUIDED_ENABLE"}
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_LAND = 22, 21
MODE_CHANGE_WINDOW_S = 3.0  # vehicle seconds from a command to the heartbeat that shows its mode


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="summarise, plot, re-stream or re-check recorded flights (.tlog)",
                       description="Read flight logs written by `companion fly` (or any .tlog). With --check, "
                                   "re-run the flight logic on the logged inputs and compare its setpoints "
                                   f"with the ones sent (tolerance {TOLERANCE_M * 1e3:g} mm).")
    p.add_argument("logs", nargs="+", metavar="LOG", help=".tlog files, or folders searched for *.tlog")
    p.add_argument("--mission", metavar="M", help="mission file (default: the one in the sidecar LOG.json)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE", help="draw the map, planned and flown path, and position and "
                                                   "setpoint against time (.png or .svg); one log only")
    p.add_argument("--check", action="store_true",
                   help="re-run the flight logic on the logged inputs; exit 1 at the first setpoint that differs")
    p.add_argument("--out", metavar="URL", help="stream the vehicle's frames to udpout:HOST:PORT (or udp:HOST:PORT) "
                                                 "in their recorded timing; one log only")
    p.add_argument("--rate", type=float, default=1.0, metavar="X", help="with --out: X times faster (default 1)")
    p.set_defaults(func=run)


# ------------------------------------------------------------------------------------------- the log


@dataclass
class LoadedLog:
    """Every record of one .tlog, and where the reader skipped bytes (with the log time before each gap)."""

    path: Path
    size: int
    records: list[TlogRecord]
    skipped: list[tuple[Skip, int]]  # (the gap, how many records came before it)

    def damage(self) -> list[str]:
        out = []
        for skip, before in self.skipped:
            if before == 0:
                where = "before the first record"
            else:
                t = (self.records[before - 1].t_us - self.records[0].t_us) * 1e-6
                where = f"after record {before}, {t:.3f} s of wall time into the log"
            out.append(f"skipped {skip}, {where}")
        return out

    @property
    def first_inner_gap(self) -> int | None:
        """Index of the first record after a gap inside the log: inputs may be missing from there on."""
        return next((before for _, before in self.skipped if 0 < before < len(self.records)), None)


def load_log(path: Path) -> LoadedLog:
    """Read a whole log; raises TlogError only if the file cannot be read at all."""
    from companion.tlog import read_tlog

    reader = read_tlog(path)
    records: list[TlogRecord] = []
    skipped: list[tuple[Skip, int]] = []
    for rec in reader:
        # the reader appends a gap to `skipped` just before it yields the record after it
        while len(skipped) < len(reader.skipped):
            skipped.append((reader.skipped[len(skipped)], len(records)))
        records.append(rec)
    while len(skipped) < len(reader.skipped):  # a gap running to the end of the file
        skipped.append((reader.skipped[len(skipped)], len(records)))
    return LoadedLog(path, reader.size, records, skipped)


@dataclass
class Setup:
    """How the flight logic was built, so the replay can build it again."""

    mission: Mission | None
    mission_from: str | None
    t0_us: int
    speedup: float
    speedup_from: str
    known_map: bool = False
    virtual_sensor: bool = False
    stale_after_s: float = 0.5
    report: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)


def _sidecar(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    meta = path.with_suffix(".json")
    if not meta.is_file():
        return None, None
    try:
        doc = json.loads(meta.read_text())
    except (OSError, ValueError) as err:
        return None, f"sidecar {meta} unreadable ({err}); ignored"
    if not isinstance(doc, dict) or not isinstance(doc.get("flight"), dict):
        return None, f"{meta} is not a flight sidecar (no \"flight\" object); ignored"
    return doc, None


def make_setup(log: LoadedLog, mission_arg: Mission | None, mission_arg_from: str | None) -> Setup:
    """The mission (--mission, else the sidecar's), the time base and the controller's flags."""
    doc, problem = _sidecar(log.path)
    notes = [problem] if problem else []
    flight = doc["flight"] if doc else {}
    mission, mission_from = mission_arg, mission_arg_from
    if mission is None and "mission" in flight:
        try:
            mission = parse_mission(flight["mission"], source=str(log.path.with_suffix(".json")))
            mission_from = f"sidecar {log.path.with_suffix('.json').name}"
        except MissionError as err:
            notes.append(f"the sidecar's mission is invalid ({err}); pass --mission")
    if mission is None:
        notes.append("no mission (no sidecar LOG.json, and no --mission): obstacles, clearance, waypoints "
                     "and the re-check are left out")
    first = log.records[0].t_us if log.records else 0
    t0_us = int(flight.get("t0_us", first))
    speedup, speedup_from = flight.get("speedup"), "sidecar"
    if not isinstance(speedup, int | float) or speedup <= 0:
        speedup, speedup_from = _estimate_speedup(log.records), "estimated from the vehicle's clock"
    return Setup(mission, mission_from, t0_us, float(speedup), speedup_from,
                 known_map=bool(flight.get("known_map", False)),
                 virtual_sensor=bool(flight.get("virtual_sensor", False)),
                 stale_after_s=float(flight.get("stale_after_s", 0.5)),
                 report=doc.get("report") if doc else None, notes=notes)


def _estimate_speedup(records: list[TlogRecord]) -> float:
    """Vehicle time / wall time, from LOCAL_POSITION_NED's time_boot_ms against the log's timestamps."""
    pos = [(r.t_us, r.msg.time_boot_ms) for r in records if r.msg.get_type() == "LOCAL_POSITION_NED"]
    if len(pos) < 2 or pos[-1][0] <= pos[0][0]:
        return 1.0
    ratio = (pos[-1][1] - pos[0][1]) * 1e3 / (pos[-1][0] - pos[0][0])
    return float(f"{ratio:.2g}") if ratio > 0 else 1.0  # a sim runs at a round speedup; 2 digits recover it


# ---------------------------------------------------------------------------------------- one pass


@dataclass
class Divergence:
    t_s: float
    tag_ms: int
    input: dict[str, Any] | None
    expected: dict[str, float]  # what the flight sent
    got: dict[str, Any] | None  # what the flight logic computes now
    after_damage: bool = False

    def to_json(self) -> dict[str, Any]:
        return {"t_s": round(self.t_s, 4), "tag_ms": self.tag_ms, "input": self.input, "expected": self.expected,
                "got": self.got, "after_damage": self.after_damage}

    def __str__(self) -> str:
        inp = self.input
        where = (f"LOCAL_POSITION_NED time_boot_ms {self.tag_ms} at t={inp['t_s']:.3f} s, local NED "
                 f"({inp['x']:.3f}, {inp['y']:.3f}, {inp['z']:.3f})") if inp else \
            f"time_boot_ms {self.tag_ms}, which no logged LOCAL_POSITION_NED carries"
        e = self.expected
        got = "nothing (the flight logic computed no setpoint for this input)" if self.got is None else \
            f"({self.got['north_m']:.3f}, {self.got['east_m']:.3f}, {self.got['down_m']:.3f}) [{self.got['mode']}]"
        return (f"first divergence at t={self.t_s:.3f} s (setpoint sent): input {where}; expected (sent) "
                f"({e['north_m']:.3f}, {e['east_m']:.3f}, {e['down_m']:.3f}), got {got}"
                + ("; the log is damaged before this point, so lost inputs may be the cause" if self.after_damage
                   else ""))


@dataclass
class Replay:
    """Everything one pass over a log finds. Times are vehicle seconds since the flight's t0."""

    setup: Setup
    controller: OffboardController | None = None
    sysid: int | None = None
    autopilot: int | None = None
    vehicle_type: int | None = None
    firmware: str | None = None
    counts: Counter = field(default_factory=Counter)  # (direction, type) -> frames
    t_first: float = 0.0
    t_last: float = 0.0
    phases: list[tuple[float, str, str]] = field(default_factory=list)  # t, phase, detail
    mode_changes: list[dict[str, Any]] = field(default_factory=list)
    statustexts: list[tuple[float, int, str]] = field(default_factory=list)
    send_times: list[float] = field(default_factory=list)  # setpoints sent while the companion flew
    latency_ms: list[float] = field(default_factory=list)  # wall ms from a position to its setpoint's first send
    setpoints: list[tuple[float, float, float]] = field(default_factory=list)  # t, x, y (mission frame)
    positions: list[tuple[float, float, float]] = field(default_factory=list)  # t, x, y (mission frame)
    local_path_m: float = 0.0  # without a mission: path length in local NED while in offboard mode
    checked: int = 0
    differing: int = 0
    divergence: Divergence | None = None
    shell_hold: tuple[float, int] | None = None  # the shell's own hold (timeout, Ctrl-C): t, tag
    excluded_before_t0: int = 0
    sent_frames: int = 0
    direction_from_compid: bool = False

    # what plot_replay reads
    @property
    def track(self) -> list[tuple[float, float, float, str]]:
        return self.controller.record.track if self.controller else []

    @property
    def holds(self) -> list[tuple[float, float, float]]:
        return self.controller.record.holds if self.controller else []

    @property
    def planned(self) -> list[tuple[float, float, str]]:
        return self.controller.planner.stats.trace if self.controller else []

    @property
    def scanned(self) -> list[tuple[int, int]]:
        return self.controller.planner.stats.scanned if self.controller else []

    @property
    def phase_marks(self) -> list[tuple[float, str]]:
        return [(t, name) for t, name, _ in self.phases]


def _mission_xy(c: OffboardController, north: float, east: float) -> tuple[float, float]:
    """Local NED to the mission frame, anchored where the controller anchored it (the arming position)."""
    sx, sy = c.mission.start
    return north - c.anchor[0] + sx, east - c.anchor[1] + sy


def _setpoint_json(sp: Setpoint) -> dict[str, Any]:
    return {"north_m": sp.north_m, "east_m": sp.east_m, "down_m": sp.down_m, "mode": sp.mode}


def _close(sp: Setpoint, msg) -> bool:
    return (abs(sp.north_m - msg.x) <= TOLERANCE_M and abs(sp.east_m - msg.y) <= TOLERANCE_M
            and abs(sp.down_m - msg.z) <= TOLERANCE_M)


def replay(log: LoadedLog, setup: Setup, shell_hold_tag: int | None = None) -> Replay:
    """One pass over the log: the summary, and (with a mission) the flight logic re-run on its inputs.

    `shell_hold_tag`: a previous pass found the shell's own hold (the fly command's timeout or Ctrl-C, a
    wall-clock decision the log cannot tell the controller) on the setpoint answering that position, so
    this pass applies the hold before the next position, which is where the flight's controller had got to.
    """
    from companion.offboard import (
        MAV_AUTOPILOT_INVALID,
        MAV_MODE_FLAG_SAFETY_ARMED,
        OffboardController,
        Phase,
        is_offboard_mode,
        mode_name,
    )

    r = Replay(setup)
    c = None
    if setup.mission is not None:
        c = OffboardController(setup.mission, known_map=setup.known_map, virtual_sensor=setup.virtual_sensor,
                               stale_after_s=setup.stale_after_s)
        r.controller = c
    records = log.records
    # Logs written before the direction was logged carry arbitrary low bits: then tell by the sender
    r.direction_from_compid = any((rec.link == 3) != (rec.msg.get_srcComponent() in (MAVSDK_COMPID, COMPANION_COMPID))
                                  for rec in records[:2000])
    computed: dict[int, list[Setpoint]] = {}
    inputs: dict[int, tuple[float, int, Any]] = {}  # time_boot_ms -> t_s, t_us, LOCAL_POSITION_NED
    commands: list[tuple[float, int, int, str]] = []  # t, compid, command id, name
    acks: dict[int, tuple[float, int]] = {}  # command id -> (t, result) of the latest ack
    chunks: dict[int, list[str]] = {}
    armed = offboard = False
    mode = None
    last_local: tuple[float, float] | None = None
    first_gap = log.first_inner_gap
    held = False
    sent_tags: set[int] = set()
    seen_any = False
    for index, rec in enumerate(records):
        if rec.t_us < setup.t0_us:  # an earlier flight in the same file (fly appends to an existing log)
            r.excluded_before_t0 += 1
            continue
        msg = rec.msg
        kind = msg.get_type()
        t_s = (rec.t_us - setup.t0_us) * 1e-6 * setup.speedup  # exactly the flight's formula
        if not seen_any:
            r.t_first, seen_any = t_s, True
        r.t_last = t_s
        compid = msg.get_srcComponent()
        sent = compid in (MAVSDK_COMPID, COMPANION_COMPID) if r.direction_from_compid else rec.link == 3
        r.counts["sent" if sent else "received", kind] += 1
        if not sent:
            if kind == "HEARTBEAT" and compid == AUTOPILOT_COMPID and msg.autopilot != MAV_AUTOPILOT_INVALID:
                if r.sysid is None:
                    r.sysid, r.autopilot, r.vehicle_type = msg.get_srcSystem(), int(msg.autopilot), int(msg.type)
                if msg.get_srcSystem() == r.sysid:
                    now_armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                    new_mode = mode_name(msg)
                    if now_armed != armed:
                        r.phases.append((t_s, "armed" if now_armed else "disarmed", ""))
                    if mode is not None and new_mode != mode:
                        r.mode_changes.append(_attribute(t_s, mode, new_mode, commands, acks,
                                                         disarmed=armed and not now_armed))
                    armed, mode, offboard = now_armed, new_mode, is_offboard_mode(msg)
            elif kind == "COMMAND_ACK":
                acks[int(msg.command)] = (t_s, int(msg.result))
                if int(msg.result) == 0 and msg.command in (MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_LAND):
                    r.phases.append((t_s, "take-off" if msg.command == MAV_CMD_NAV_TAKEOFF else "land",
                                     "accepted"))
            elif kind == "STATUSTEXT":
                _statustext(r, chunks, t_s, msg)
            elif kind == "AUTOPILOT_VERSION" and r.firmware is None:
                v = int(msg.flight_sw_version)
                r.firmware = f"{v >> 24 & 0xFF}.{v >> 16 & 0xFF}.{v >> 8 & 0xFF}"
            elif kind == "LOCAL_POSITION_NED":
                tag = int(msg.time_boot_ms)
                if shell_hold_tag is not None and tag > shell_hold_tag and not held and c is not None:
                    held = True
                    if hasattr(c, "hold_here"):  # the fly command's safe fallback, in offboard.py
                        c.hold_here()
                inputs[tag] = (t_s, rec.t_us, msg)
                if c is None and offboard and armed:
                    if last_local is not None:
                        r.local_path_m += math.dist(last_local, (msg.x, msg.y))
                    last_local = (float(msg.x), float(msg.y))
            if c is not None:
                sp = c.handle(msg, t_s)
                if sp is not None:
                    computed.setdefault(sp.tag_ms, []).append(sp)
                if kind == "LOCAL_POSITION_NED" and c.anchor is not None:
                    r.positions.append((t_s, *_mission_xy(c, float(msg.x), float(msg.y))))
            continue
        r.sent_frames += 1
        if kind == "COMMAND_LONG" or kind == "COMMAND_INT":
            cmd = int(msg.command)
            if cmd in MODE_COMMANDS or cmd == MAV_CMD_COMPONENT_ARM_DISARM:
                commands.append((t_s, compid, cmd, MODE_COMMANDS.get(cmd, "COMPONENT_ARM_DISARM")))
        elif kind == "SET_MODE":
            commands.append((t_s, compid, -1, "SET_MODE"))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and compid == COMPANION_COMPID:
            tag = int(msg.time_boot_ms)
            if tag not in sent_tags:  # its first send: how long the flight logic took to answer the input
                sent_tags.add(tag)
                if tag in inputs:
                    r.latency_ms.append((rec.t_us - inputs[tag][1]) * 1e-3)
            flying = c.phase in (Phase.FLY, Phase.HOLD) if c is not None else offboard
            if flying:
                r.send_times.append(t_s)  # what the fly report's setpoint rate counts
            if c is not None and c.anchor is not None:
                r.setpoints.append((t_s, *_mission_xy(c, float(msg.x), float(msg.y))))
                _compare(r, c, computed, inputs, t_s, msg, index, first_gap)
    if c is not None:
        rec = c.record
        for t_s, text in rec.events:
            if text.startswith("at altitude"):
                r.phases.append((t_s, "at altitude", ""))
                break
        if rec.fly_start_t is not None:
            r.phases.append((rec.fly_start_t, "offboard", "the companion flies"))
        if rec.fly_end_t is not None:
            done = c.phase.value if rec.abort_reason is None else f"aborted: {rec.abort_reason}"
            r.phases.append((rec.fly_end_t, "mission end", done))
    r.phases.sort(key=lambda p: p[0])
    return r


def _compare(r: Replay, c: OffboardController, computed: dict[int, list[Setpoint]],
             inputs: dict[int, tuple[float, int, Any]], t_s: float, msg, index: int, first_gap: int | None) -> None:
    """One logged setpoint against the setpoints the flight logic computed for the same input."""
    tag = int(msg.time_boot_ms)
    r.checked += 1
    got = computed.get(tag, [])
    if any(_close(sp, msg) for sp in got):
        return
    inp = inputs.get(tag)
    if r.shell_hold is not None and c.setpoint is not None and _close(c.setpoint, msg):
        return  # the shell's hold, resent
    shell_ended = r.setup.report is None or r.setup.report.get("failure") is not None
    if inp is not None and got and r.shell_hold is None and shell_ended and _is_hold_here(c, inp[2], msg):
        # The shell held the vehicle where it stood (a timeout or Ctrl-C in `companion fly`): a decision
        # taken on the wall clock, not from the log. It is the flight's, not a divergence of the planner.
        r.shell_hold = (t_s, tag)
        return
    r.differing += 1
    if r.divergence is None:
        t_in, _, pos = inp if inp else (None, None, None)
        r.divergence = Divergence(
            t_s, tag,
            {"t_s": round(t_in, 4), "time_boot_ms": tag, "x": float(pos.x), "y": float(pos.y), "z": float(pos.z)}
            if pos is not None else None,
            {"north_m": float(msg.x), "east_m": float(msg.y), "down_m": float(msg.z)},
            _setpoint_json(got[-1]) if got else None,
            after_damage=first_gap is not None and index >= first_gap)


def _is_hold_here(c: OffboardController, pos, msg) -> bool:
    """Whether a sent setpoint is `hold_here`'s: the position of the input it is tagged with, at altitude."""
    if c.anchor is None:
        return False
    down = c.anchor[2] - c.mission.altitude
    return abs(msg.x - pos.x) <= TOLERANCE_M and abs(msg.y - pos.y) <= TOLERANCE_M and abs(msg.z - down) <= 0.01


def _attribute(t_s: float, old: str, new: str, commands: list[tuple[float, int, int, str]],
               acks: dict[int, tuple[float, int]], disarmed: bool) -> dict[str, Any]:
    """Who changed the mode: the latest mode-changing command the companion side sent just before, if any."""
    for t_cmd, compid, cmd, name in reversed(commands):
        if t_s - t_cmd > MODE_CHANGE_WINDOW_S:
            break
        if cmd == MAV_CMD_COMPONENT_ARM_DISARM:
            continue
        ack = acks.get(cmd)
        if ack is not None and ack[0] >= t_cmd and ack[1] != 0:
            continue  # refused: not what changed the mode
        who = "the companion" if compid == COMPANION_COMPID else "MAVSDK for the companion"
        return {"t_s": round(t_s, 3), "from": old, "to": new, "by": f"{who} (component {compid}, {name})"}
    if disarmed:
        return {"t_s": round(t_s, 3), "from": old, "to": new, "by": "the vehicle itself, on disarming"}
    return {"t_s": round(t_s, 3), "from": old, "to": new,
            "by": "not the companion: a pilot, a ground station or a failsafe"}


def _statustext(r: Replay, chunks: dict[int, list[str]], t_s: float, msg) -> None:
    """Collect STATUSTEXTs, joining MAVLink 2's chunked ones (same id; the last chunk is under 50 chars)."""
    text = str(msg.text)
    ident = int(getattr(msg, "id", 0) or 0)
    if ident == 0:
        r.statustexts.append((t_s, int(msg.severity), text))
        return
    parts = chunks.setdefault(ident, [])
    parts.append(text)
    if len(text) < 50:
        r.statustexts.append((t_s, int(msg.severity), "".join(parts)))
        del chunks[ident]


# ------------------------------------------------------------------------------------------ results


def analyse(log: LoadedLog, setup: Setup) -> Replay:
    r = replay(log, setup)
    if r.shell_hold is not None:
        # exact again: re-run so the controller, like the flight's, stops at the shell's hold
        r2 = replay(log, setup, shell_hold_tag=r.shell_hold[1])
        r2.shell_hold = r.shell_hold if r2.shell_hold is None else r2.shell_hold
        if not any(name == "mission end" for _, name, _ in r2.phases):
            r2.phases.append((r.shell_hold[0], "mission end", "held by the fly command (a timeout or Ctrl-C)"))
            r2.phases.sort(key=lambda p: p[0])
        return r2
    return r


def summary(log: LoadedLog, r: Replay) -> dict[str, Any]:
    """The replay as one JSON-able dict; None where a figure needs the mission and there is none."""
    from companion import geometry
    from companion.flycmd import SendStats  # the fly report's rate and gap: one definition

    s = r.setup
    duration = r.t_last - r.t_first
    out: dict[str, Any] = {
        "log": str(log.path), "records": len(log.records), "bytes": log.size, "damage": log.damage(),
        "notes": list(s.notes), "mission": s.mission.name if s.mission else None, "mission_from": s.mission_from,
        "speedup": s.speedup, "speedup_from": s.speedup_from, "duration_s": round(duration, 3),
        "t_first_s": round(r.t_first, 3),        "wall_duration_s": round(duration / s.speedup, 3),
        "vehicle": {"system": r.sysid, "autopilot": MAV_AUTOPILOT_NAMES.get(r.autopilot, f"autopilot {r.autopilot}")
                    if r.autopilot is not None else None, "autopilot_id": r.autopilot,
                    "type": MAV_TYPE_NAMES.get(r.vehicle_type, f"MAV_TYPE {r.vehicle_type}")
                    if r.vehicle_type is not None else None, "firmware": r.firmware},
        "messages": _messages(r, duration),
        "phases": [{"t_s": round(t, 3), "phase": name, "detail": detail} for t, name, detail in r.phases],
        "mode_changes": r.mode_changes,
        "statustexts": [{"t_s": round(t, 3), "severity": SEVERITY[sev] if 0 <= sev < 8 else str(sev), "text": text}
                        for t, sev, text in r.statustexts],
    }
    if r.excluded_before_t0:
        out["notes"].append(f"{r.excluded_before_t0} records from before this flight's start were left out: an "
                            "earlier flight in the same file (companion fly appends to an existing log)")
    if r.direction_from_compid:
        out["notes"].append("the log's link bits do not mark the direction (an older log): frames from components "
                            "195/196 are taken as sent")
    stats = SendStats(r.send_times)
    out["setpoints"] = {"sent": r.counts["sent", "SET_POSITION_TARGET_LOCAL_NED"],
                        "while_flying": len(r.send_times), "rate_hz": round(stats.rate_hz(), 2),
                        "max_gap_s": round(stats.max_gap_s(), 4), "latency_ms": _latency(r.latency_ms)}
    c = r.controller
    if c is None:
        out["flight"] = {"path_length_m": round(r.local_path_m, 3), "frame": "local NED while in offboard mode"}
        return out
    rec, m = c.record, c.mission
    track = [(x, y) for _, x, y, _ in rec.track]
    clearance = geometry.min_clearance(m.shapes(), track)
    out["flight"] = {
        "frame": "mission (local NED - position at arming + mission start)",
        "phase": c.phase.value, "abort_reason": rec.abort_reason,
        "path_length_m": round(geometry.path_length(track), 3),
        "flight_time_s": round((rec.fly_end_t or (rec.track[-1][0] if rec.track else 0.0)) - rec.fly_start_t, 3)
        if rec.fly_start_t is not None else 0.0,
        "waypoints_reached": rec.waypoints_reached, "waypoints": len(m.waypoints),
        "min_clearance_m": None if math.isinf(clearance) else round(clearance, 3),
        "collided": bool(track) and clearance < m.vehicle.radius,
        "holds": [{"t_s": round(t, 3), "x": round(x, 3), "y": round(y, 3)} for t, x, y in rec.holds],
        "astar_runs": c.planner.stats.astar_runs, "cells_expanded": c.planner.stats.cells_expanded,
        "mode_switches": c.planner.stats.mode_switches,
        "events": [{"t_s": round(t, 3), "text": text} for t, text in rec.events],
    }
    if r.shell_hold is not None:
        out["flight"]["shell_hold_t_s"] = round(r.shell_hold[0], 3)
    if s.report:
        out["report_differences"] = _compare_report(out, s.report)
    return out


def _latency(values: list[float]) -> dict[str, float] | None:
    """Position received -> its setpoint first sent, wall ms: a backlog in the flight logic shows here."""
    if not values:
        return None
    v = sorted(values)
    return {"p50": round(v[len(v) // 2], 3), "p99": round(v[int(0.99 * (len(v) - 1))], 3), "max": round(v[-1], 3)}


def _messages(r: Replay, duration: float) -> dict[str, dict[str, dict[str, float]]]:
    """Frames by direction and type, with their rate in vehicle time (the rate the autopilot set)."""
    out: dict[str, dict[str, dict[str, float]]] = {"received": {}, "sent": {}}
    for (direction, kind), n in sorted(r.counts.items(), key=lambda kv: (kv[0][0], -kv[1], kv[0][1])):
        out[direction][kind] = {"count": n, "rate_hz": round(n / duration, 2) if duration > 0 else 0.0}
    return out


# The figures of the fly report a replay recomputes: exact ones, and the send-timing ones, which depend
# on when the flight's phase changed relative to its sends (the shell's threads): a setpoint either way.
REPORT_EXACT = ("waypoints_reached", "min_clearance_m", "path_length_m", "flight_time_s", "astar_runs",
                "cells_expanded", "mode_switches", "holds")
REPORT_TIMING = {"setpoint_rate_hz": 0.03, "max_setpoint_gap_s": 0.0}  # relative tolerance


def _compare_report(out: dict[str, Any], report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    f, sp = out["flight"], out["setpoints"]
    mine = {**{k: f[k] for k in REPORT_EXACT if k in f}, "holds": len(f["holds"]),
            "setpoint_rate_hz": sp["rate_hz"], "max_setpoint_gap_s": sp["max_gap_s"]}
    diff = {}
    for key, value in mine.items():
        if key not in report:
            continue
        logged = report[key]
        if key in REPORT_TIMING:
            if key == "max_setpoint_gap_s":
                ok = value is not None and logged is not None and value >= logged - 1e-4
            else:
                ok = logged is not None and abs(value - logged) <= REPORT_TIMING[key] * max(abs(logged), 1e-9)
        elif isinstance(logged, float) and isinstance(value, float):
            ok = abs(value - logged) <= 1e-3
        else:
            ok = value == logged
        if not ok:
            diff[key] = {"report": logged, "replay": value}
    return diff


def check_result(r: Replay) -> dict[str, Any]:
    ok = r.divergence is None
    return {"ok": ok, "checked": r.checked, "differing": r.differing, "tolerance_m": TOLERANCE_M,
            "first_divergence": None if ok else r.divergence.to_json(),
            "shell_hold_t_s": round(r.shell_hold[0], 3) if r.shell_hold else None}


# ------------------------------------------------------------------------------------------ output


def _print_summary(s: dict[str, Any]) -> None:
    p = print
    dmg = "clean" if not s["damage"] else "; ".join(s["damage"])
    p(f"{s['log']}: {s['records']} records in {s['bytes']} bytes, {dmg}")
    for note in s["notes"]:
        p(f"  note: {note}")
    v = s["vehicle"]
    if v["system"] is None:
        p("  vehicle: no autopilot heartbeat in the log")
    else:
        fw = f", firmware {v['firmware']}" if v["firmware"] else ""
        p(f"  vehicle: system {v['system']}, {v['autopilot']} (autopilot {v['autopilot_id']}), {v['type']}{fw}")
    mission = f"{s['mission']} ({s['mission_from']})" if s["mission"] else "none"
    p(f"  mission: {mission}; speedup {s['speedup']:g} ({s['speedup_from']})")
    p(f"  duration: {s['duration_s']:.1f} s of vehicle time ({s['wall_duration_s']:.1f} s wall), "
      f"t={s['t_first_s']:.1f} to {s['t_first_s'] + s['duration_s']:.1f} s")
    p("  (times: vehicle seconds since the flight started)")
    if s["phases"]:
        p("  phases:  " + ", ".join(f"{ph['phase']} {ph['t_s']:.1f} s" for ph in s["phases"]))
        for ph in s["phases"]:
            if ph["phase"] == "mission end":
                p(f"           mission end: {ph['detail']}")
    if s["mode_changes"]:
        p("  mode changes:")
        for mc in s["mode_changes"]:
            p(f"    {mc['t_s']:7.2f} s  {mc['from']} -> {mc['to']}: by {mc['by']}")
    f = s["flight"]
    if "waypoints" in f:
        clearance = "n/a" if f["min_clearance_m"] is None else f"{f['min_clearance_m']:.2f} m"
        p(f"  flown: path {f['path_length_m']:.1f} m in {f['flight_time_s']:.1f} s, waypoints "
          f"{f['waypoints_reached']}/{f['waypoints']}, min clearance {clearance}"
          f"{' (COLLIDED)' if f['collided'] else ''}, ended {f['phase']}")
        p(f"  planner: A* runs {f['astar_runs']}, cells expanded {f['cells_expanded']}, mode switches "
          f"{f['mode_switches']}, holds {len(f['holds'])}")
        for h in f["holds"]:
            p(f"    held at {h['t_s']:.2f} s at ({h['x']:.1f}, {h['y']:.1f}): obstacle readings stale")
        if "shell_hold_t_s" in f:
            p(f"    the fly command held the vehicle itself at {f['shell_hold_t_s']:.2f} s (timeout or Ctrl-C)")
    else:
        p(f"  flown: path {f['path_length_m']:.1f} m ({f['frame']})")
    sp = s["setpoints"]
    p(f"  setpoints: {sp['sent']} sent by the companion, {sp['rate_hz']:.1f} Hz while it flew, longest gap "
      f"{sp['max_gap_s']:.3f} s")
    if sp["latency_ms"]:
        lat = sp["latency_ms"]
        p(f"  latency (a position received -> its setpoint sent, wall): p50 {lat['p50']:.1f} ms, "
          f"p99 {lat['p99']:.1f} ms,"
          f" max {lat['max']:.1f} ms")
    if s["statustexts"]:
        p("  statustexts:")
        for st in s["statustexts"]:
            p(f"    {st['t_s']:7.2f} s  {st['severity']:<8} {st['text']}")
    p("  messages (count, rate in vehicle time):")
    for direction in ("received", "sent"):
        items = s["messages"][direction]
        if items:
            p(f"    {direction}: " + ", ".join(f"{k} {v['count']} ({v['rate_hz']:g} Hz)" for k, v in items.items()))
    if "report_differences" in s:
        if s["report_differences"]:
            why = " (expected: the log is damaged)" if s["damage"] else ""
            p(f"  the flight's report differs{why}: " + ", ".join(
                f"{k} {d['report']} (report) vs {d['replay']} (replay)" for k, d in s["report_differences"].items()))
        else:
            p("  the flight's report: every figure reproduced")


def _print_check(path: Path, r: Replay, log: LoadedLog) -> None:
    dmg = f" (log damaged: {'; '.join(log.damage())})" if log.skipped else ""
    if r.divergence is None:
        hold = f"; the fly command's own hold from {r.shell_hold[0]:.2f} s" if r.shell_hold else ""
        print(f"PASS {path}: {r.checked} of {r.checked} setpoints agree within {TOLERANCE_M * 1e3:g} mm{hold}{dmg}")
    else:
        print(f"FAIL {path}: {r.differing} of {r.checked} setpoints differ by more than {TOLERANCE_M * 1e3:g} mm"
              f"{dmg}\n  {r.divergence}")


def _err(text: str) -> None:
    print(f"companion replay: {text}", file=sys.stderr)


def _expand(paths: list[str]) -> tuple[list[Path], list[str]]:
    """Log paths, with folders replaced by the *.tlog files under them (sorted); and the problems."""
    out, problems = [], []
    for text in paths:
        p = Path(text)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.tlog") if q.is_file())
            if not found:
                problems.append(f"{p}: a folder with no .tlog files")
            out += found
        else:
            out.append(p)
    return out, problems


# --------------------------------------------------------------------------------------------- --out


def parse_udp_url(url: str) -> tuple[str, int]:
    """udpout:HOST:PORT, udp:HOST:PORT (pymavlink's) or the same with '://' (MAVSDK's)."""
    scheme, _, rest = url.partition(":")
    rest = rest.removeprefix("//")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udp", "udpout") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"bad --out URL {url!r}: expected udpout:HOST:PORT or udp:HOST:PORT")
    return host, int(port)


def stream(records: list[TlogRecord], host: str, port: int, rate: float,
           clock=time.perf_counter, sleep=time.sleep) -> tuple[int, float]:
    """Send the vehicle's frames (link 0) to host:port at their recorded pace, `rate` times faster.

    Only what the vehicle sent is streamed: a ground station needs nothing else, and the companion's own
    setpoints and commands must never reach a live vehicle listening at that address.
    Returns (frames sent, wall seconds taken). Each frame goes out when its time comes, so the pace
    does not drift however long the log.
    """
    frames = [rec for rec in records if rec.link != 3]
    if not frames:
        return 0, 0.0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        addr = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
        start, t_first = clock(), frames[0].t_us
        for rec in frames:
            due = start + (rec.t_us - t_first) * 1e-6 / rate
            wait = due - clock()
            if wait > 0:
                sleep(wait)
            try:
                sock.sendto(rec.frame, addr)
            except OSError:  # nobody listening yet (ICMP refused) must not stop the stream
                pass
        return len(frames), clock() - start


# ----------------------------------------------------------------------------------------------- run


def run(args: argparse.Namespace) -> int:
    from companion.tlog import TlogError

    paths, problems = _expand(args.logs)
    one = len(paths) == 1 and not problems
    if (args.plot or args.out) and not one:
        _err("--plot and --out take exactly one log")
        return EXIT_BAD_INPUT
    if args.out:
        try:
            target = parse_udp_url(args.out)
        except ValueError as err:
            _err(str(err))
            return EXIT_BAD_INPUT
        if not (math.isfinite(args.rate) and args.rate > 0):
            _err(f"--rate {args.rate}: must be a positive number")
            return EXIT_BAD_INPUT
    mission_arg = None
    if args.mission:
        mission_arg = load_mission(args.mission)  # MissionError: the CLI prints it and exits 2
    for problem in problems:
        _err(problem)
    results: list[dict[str, Any]] = [{"log": problem.split(":")[0], "usable": False, "error": problem}
                                     for problem in problems]
    codes = [EXIT_BAD_INPUT] * len(problems)
    for path in paths:
        entry: dict[str, Any] = {"log": str(path)}
        try:
            log = load_log(path)
        except TlogError as err:
            _err(str(err))
            results.append({**entry, "usable": False, "error": err.message})
            codes.append(EXIT_BAD_INPUT)
            continue
        if not log.records:
            why = "empty file" if log.size == 0 else "not a .tlog (no MAVLink record found in " \
                                                     f"{log.size} bytes)"
            _err(f"{path}: {why}")
            results.append({**entry, "usable": False, "error": why, "damage": log.damage()})
            codes.append(EXIT_BAD_INPUT)
            continue
        setup = make_setup(log, mission_arg, f"--mission {args.mission}" if args.mission else None)
        r = analyse(log, setup)
        s = summary(log, r)
        s["usable"] = True
        code = EXIT_OK
        if args.check:
            if setup.mission is None:
                _err(f"{path}: --check needs the mission: none in a sidecar LOG.json; pass --mission")
                s["check"] = None
                code = EXIT_BAD_INPUT
            else:
                s["check"] = check_result(r)
                code = EXIT_OK if r.divergence is None else EXIT_FAILED
                if not args.json:
                    _print_check(path, r, log)
        elif not args.json:
            _print_summary(s)
        if args.plot:
            if setup.mission is None:
                _err(f"{path}: --plot needs the mission (its map): pass --mission")
                code = max(code, EXIT_BAD_INPUT) if code != EXIT_FAILED else code
            else:
                from companion.plot import plot_replay

                title = _plot_title(s)
                plot_replay(setup.mission, _PlotView(r), args.plot, title=title)
                s["plot"] = args.plot
                if not args.json:
                    print(f"  plot: {args.plot}")
        if args.out:
            host, port = target
            wall = (log.records[-1].t_us - log.records[0].t_us) * 1e-6 / args.rate
            print(f"streaming {path} to {host}:{port} at {args.rate:g}x ({wall:.1f} s) ...", file=sys.stderr)
            sent, took = stream(log.records, host, port, args.rate)
            s["out"] = {"url": args.out, "rate": args.rate, "frames": sent, "wall_s": round(took, 3)}
            if not args.json:
                print(f"  streamed {sent} frames to {host}:{port} in {took:.1f} s")
        results.append(s)
        codes.append(code)
    if args.json:
        doc = results[0] if one else {"logs": results}
        print(json.dumps(_finite(doc), allow_nan=False, default=str))
    # a divergence is what a user looks for in a folder of flights; 2 only when no log was usable (the
    # unusable ones have been named on stderr)
    if EXIT_FAILED in codes:
        return EXIT_FAILED
    return EXIT_OK if EXIT_OK in codes else EXIT_BAD_INPUT


def _finite(value: Any) -> Any:
    """JSON has no NaN or infinity: a vehicle may still report them (NaN positions before a fix)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _plot_title(s: dict[str, Any]) -> str:
    f, v = s["flight"], s["vehicle"]
    clearance = "n/a" if f.get("min_clearance_m") is None else f"{f['min_clearance_m']:.2f} m"
    return (f"{s['mission']} replayed from {Path(s['log']).name} ({v['autopilot']}, {s['speedup']:g}x): "
            f"{f.get('phase')}\npath {f['path_length_m']:.1f} m, waypoints {f.get('waypoints_reached')}/"
            f"{f.get('waypoints')}, min clearance {clearance}, A* runs {f.get('astar_runs')}, "
            f"holds {len(f.get('holds', []))}")


class _PlotView:
    """The replay as plot_replay reads it (phases as (t, label) marks)."""

    def __init__(self, r: Replay) -> None:
        self.track, self.positions, self.setpoints = r.track, r.positions, r.setpoints
        self.planned, self.scanned, self.holds = r.planned, r.scanned, r.holds
        self.phases = r.phase_marks
