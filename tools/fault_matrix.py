"""The fault and attack matrix of issue 23: every fault of sim/faults.py and every probe of the issue, against
both flavours, each in a whole lockstep flight of paper-fig6 with the built-in sim; what the vehicle did (the
sim's truth), the companion's verdict, its exit code and the time each took to react, in vehicle time.

    python tools/fault_matrix.py                        # every case, both flavours -> docs/fault-matrix.md
    python tools/fault_matrix.py --cases blackout-10s kill --flavours ardupilot --no-docs

Each case flies paper-fig6 in lockstep at `--speedup max` (the sim and the companion in this process, as
`companion fly` wires them, plus a hostile peer on a link of the sim's own where the probe needs one), injects its
fault 3 s of vehicle time into the FLY phase (t0), and waits for the flight's end, bounded in vehicle time
(TIMEOUT_SIM_S). Reactions are counted from t0: the companion's first event after it (a hold, a verdict) and the
vehicle's first mode change after it (or, for a vehicle that keeps its mode, when it stopped). The killed companion
is the fly shell's task cancelled (no more setpoints, no land), as SIGKILL leaves it; the vehicle is then watched
for 15 s. The rows go to a JSON Lines file beside the page (`--results`); the page is generated from it, never
typed. Not a test: tests/test_faults.py, test_inject_failure.py, test_sim_probes.py and test_reliability.py assert
the same behaviours one by one.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import socket
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))
from soak import free_port  # noqa: E402 - the tools' one free-port helper

from companion.commands.builtin import vehicle_link  # noqa: E402 - the checkout's, as the flights it starts
from companion.flight.machine import MachineOptions, Phase  # noqa: E402
from companion.flight.shell import Flight, FlyOptions  # noqa: E402
from companion.link.codec import codec, encode  # noqa: E402
from companion.sim.faults import FAILURE_TYPE_DRIFT, FaultPlan, Injected  # noqa: E402
from companion.sim.shell import SimShell  # noqa: E402
from companion.world.load import load_mission  # noqa: E402
from companion.world.mission import Faults, FaultWindow, LinkFaults, PositionJump  # noqa: E402

MISSION = ROOT / "missions" / "paper-fig6.json"
INTO_FLIGHT_S = 3.0  # vehicle seconds into the FLY phase a fault starts
TIMEOUT_SIM_S = 120.0  # vehicle seconds after t0 a flight may take to end
INJECTED_FOR_S = 10.0  # vehicle seconds an injected failure lasts
WATCH_KILLED_S = 15.0  # vehicle seconds the vehicle is watched after the companion is killed
WATCH_AFTER_S = 15.0  # ... and after the companion's flight ended
UNITS = {"gps": M.FAILURE_UNIT_SENSOR_GPS, "distance_sensor": M.FAILURE_UNIT_SENSOR_DISTANCE_SENSOR,
         "mavlink_signal": M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL}
TYPES = {"ok": M.FAILURE_TYPE_OK, "off": M.FAILURE_TYPE_OFF, "stuck": M.FAILURE_TYPE_STUCK,
         "garbage": M.FAILURE_TYPE_GARBAGE, "wrong": M.FAILURE_TYPE_WRONG, "slow": M.FAILURE_TYPE_SLOW,
         "delayed": M.FAILURE_TYPE_DELAYED, "intermittent": M.FAILURE_TYPE_INTERMITTENT, "drift": FAILURE_TYPE_DRIFT}
RESULTS = {M.MAV_RESULT_ACCEPTED: "ACCEPTED", M.MAV_RESULT_DENIED: "DENIED", M.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
           M.MAV_RESULT_FAILED: "FAILED", M.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED"}


@dataclass
class Ctx:
    """One case's flight: the sim, the companion, and the hostile peer's ports on the sim and the companion."""

    sim: SimShell
    flight: Flight
    task: asyncio.Task
    hostile_port: int  # a udpin link of the sim's own
    tcp_port: int  # a tcpin link of the sim's own
    companion_port: int  # where the companion listens
    notes: list[str]


def _udp(port: int, *frames: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for f in frames:
            sock.sendto(f, ("127.0.0.1", port))


def _windowed(make: Callable[[float], dict]) -> Callable[[Ctx, float], Awaitable[None]]:
    async def apply(ctx: Ctx, t0: float) -> None:
        ctx.sim.autopilot.faults = FaultPlan(Faults(seed=1, **make(t0)))
    return apply


async def _kill(ctx: Ctx, t0: float) -> None:
    ctx.task.cancel()
    with contextlib.suppress(asyncio.CancelledError, Exception):
        await ctx.task
    await ctx.sim.sleep(WATCH_KILLED_S)


async def _foreign_clock(ctx: Ctx, t0: float) -> None:
    # one unsigned ATTITUDE from system 2 at 1 s of boot time, to the companion's own port (a router's second vehicle)
    _udp(ctx.companion_port, encode(codec(2, 1), M.MAVLink_attitude_message(1000, 0, 0, 0, 0, 0, 0)))


async def _forged_tag(ctx: Ctx, t0: float) -> None:
    _udp(ctx.hostile_port, encode(codec(200, 1), M.MAVLink_set_position_target_local_ned_message(
        4_294_967_295, 1, 1, M.MAV_FRAME_LOCAL_NED, 3576, 0, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0)))


async def _interval_flood(ctx: Ctx, t0: float) -> None:
    # every stream the sim has asked for at 1 us (1 MHz), from an unsigned peer, as the probe did
    c = codec(254, 190)
    ids = [M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
           M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_SYS_STATUS,
           M.MAVLINK_MSG_ID_ALTITUDE, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE]
    _udp(ctx.hostile_port, *[encode(c, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1,
                                                                     0, 0, 0, 0, 0)) for mid in ids])


async def _slow_tcp(ctx: Ctx, t0: float) -> None:
    for _ in range(2):  # two clients that connect and never read
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect(("127.0.0.1", ctx.tcp_port))
        s.sendall(encode(codec(250, 190), M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
        _KEEP.append(s)  # (open until the case ends)


_KEEP: list[socket.socket] = []


def _inject(unit: str, kind: str) -> Callable[[Ctx, float], Awaitable[None]]:
    """The fault injected, and FAILURE_TYPE_OK for its unit INJECTED_FOR_S later (as PX4's own tests restore it)."""
    async def apply(ctx: Ctx, t0: float) -> None:
        ack = await _command(ctx, M.MAV_CMD_INJECT_FAILURE, UNITS[unit], TYPES[kind])
        ctx.notes.append(f"ack {ack}")
        if kind != "ok":
            async def restore() -> None:
                await ctx.sim.sleep(INJECTED_FOR_S)
                at = ctx.sim.t_s - t0
                ok = await _command(ctx, M.MAV_CMD_INJECT_FAILURE, UNITS[unit], TYPES["ok"])
                ctx.notes.append(f"OK at +{at:.1f} s: ack {ok}")
            _TASKS.append(asyncio.create_task(restore()))
    return apply


_TASKS: list[asyncio.Task] = []


async def _command(ctx: Ctx, command: int, *params: float) -> str:
    """A COMMAND_LONG from a ground station (255/190) on the sim's hostile link; its COMMAND_ACK's result."""
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    sock.bind(("127.0.0.1", 0))
    rx = codec(255, 190)
    p = list(params) + [0.0] * (7 - len(params))
    try:
        for _ in range(5):  # as a ground station resends an unanswered command
            sock.sendto(encode(codec(255, 190), M.MAVLink_command_long_message(1, 1, command, 0, *p)),
                        ("127.0.0.1", ctx.hostile_port))
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                try:
                    data = await asyncio.wait_for(loop.sock_recv(sock, 4096), end - time.monotonic())
                except TimeoutError:
                    break
                for m in rx.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_ACK" and m.command == command:
                        return RESULTS.get(m.result, str(m.result))
        return "no answer"
    finally:
        sock.close()


def cases() -> dict[str, tuple[str, Callable[[Ctx, float], Awaitable[None]]]]:
    """name -> (what is done at t0, how)."""
    out: dict[str, tuple[str, Callable[[Ctx, float], Awaitable[None]]]] = {
        "loss-5%": ("5 % of datagrams lost each way (sim/faults.py LinkFaults.loss)",
                    _windowed(lambda t0: {"uplink": LinkFaults(loss=0.05), "downlink": LinkFaults(loss=0.05)})),
        "loss-20%": ("20 % lost each way", _windowed(lambda t0: {"uplink": LinkFaults(loss=0.2),
                                                                 "downlink": LinkFaults(loss=0.2)})),
        "burst-loss": ("Gilbert-Elliott bursts each way (enter 2 %, exit 25 %: bursts of 4)",
                       _windowed(lambda t0: {"uplink": LinkFaults(burst_enter=0.02, burst_exit=0.25),
                                             "downlink": LinkFaults(burst_enter=0.02, burst_exit=0.25)})),
        "latency": ("50 +/- 20 ms latency each way",
                    _windowed(lambda t0: {"uplink": LinkFaults(latency=0.05, jitter=0.02),
                                          "downlink": LinkFaults(latency=0.05, jitter=0.02)})),
        "blackout-2s": ("a 2 s blackout both ways (shorter than every timeout)",
                        _windowed(lambda t0: {"blackouts": [FaultWindow(at=t0, duration=2.0)]})),
        "blackout-10s": ("a 10 s blackout both ways",
                         _windowed(lambda t0: {"blackouts": [FaultWindow(at=t0, duration=10.0)]})),
        "sensor-dropout": ("no obstacle readings for 5 s",
                           _windowed(lambda t0: {"sensor_dropouts": [FaultWindow(at=t0, duration=5.0)]})),
        "sensor-noise": ("readings with 5 cm noise and 0.2 % false returns (docs/faults-and-signing.md's row)",
                         _windowed(lambda t0: {"sensor_noise": 0.05, "false_returns": 0.002})),
        "sensor-noise-harsh": ("readings with 0.1 m noise and 2 % false returns",
                               _windowed(lambda t0: {"sensor_noise": 0.1, "false_returns": 0.02})),
        "position-jump": ("the position estimate jumps 6 m east (a GPS glitch)",
                          _windowed(lambda t0: {"position_jumps": [PositionJump(at=t0, offset=(0.0, 6.0, 0.0))]})),
        "reboot": ("the autopilot reboots (5 s silent, back disarmed)",
                   _windowed(lambda t0: {"reboots": [FaultWindow(at=t0, duration=5.0)]})),
        "kill": ("the companion killed (SIGKILL: no setpoint, no land)", _kill),
        "foreign-clock": ("one ATTITUDE from system 2 at boot time 1 s, to the companion's port", _foreign_clock),
        "forged-tag": ("one SET_POSITION_TARGET_LOCAL_NED from system 200 tagged 4294967295, to the sim", _forged_tag),
        "interval-flood": ("SET_MESSAGE_INTERVAL 1 us for 8 streams from an unsigned peer", _interval_flood),
        "slow-tcp": ("two TCP clients of the sim that never read", _slow_tcp),
    }
    for unit, kind in MODELLED:
        out[f"inject-{unit}-{kind}"] = (f"MAV_CMD_INJECT_FAILURE {unit} {kind}, OK {INJECTED_FOR_S:g} s later",
                                        _inject(unit, kind))
    out["inject-the-rest"] = ("MAV_CMD_INJECT_FAILURE: every other unit x type, one after the other in one flight "
                              "(ArduPilot: all 27)", _inject_rest)
    return out


# the (unit, type) pairs the sim models as PX4's simulation does (sim/faults.py Injected), each a flight of its own on
# PX4; every other pair (and every pair on ArduPilot, which has no MAV_CMD_INJECT_FAILURE) changes nothing, so they
# share one flight, each command's ACK in its row
_MODELLED_TYPES = {"gps": Injected.GPS_TYPES, "distance_sensor": Injected.DISTANCE_TYPES,
                   "mavlink_signal": Injected.SIGNAL_TYPES}
MODELLED = [(u, k) for u in UNITS for k in TYPES if k != "ok" and TYPES[k] in _MODELLED_TYPES[u]]


async def _inject_rest(ctx: Ctx, t0: float) -> None:
    flavour = ctx.sim.autopilot.flavour.name
    for unit in UNITS:
        for kind in TYPES:
            if flavour == "px4" and (unit, kind) in MODELLED:
                continue
            ack = await _command(ctx, M.MAV_CMD_INJECT_FAILURE, UNITS[unit], TYPES[kind])
            ctx.notes.append(f"{unit} {kind}: {ack}")


def _phases_after_flying(flight: Flight) -> list[str]:
    """The phases the companion went through once it first flew (the fault came 3 s later)."""
    names = [p for _, p in flight.machine.record.phases]
    return names[names.index(Phase.FLYING.value) + 1:] if Phase.FLYING.value in names else []


def _vehicle(sim: SimShell, t0: float) -> dict[str, Any]:
    """What the vehicle did after t0, from the sim's truth: its mode changes, collisions, and where it ended."""
    truth, ap = sim.truth, sim.autopilot
    changes = [c for c in truth.mode_changes if c.t_s >= t0]
    stopped = next((s.t_s for s in truth.samples if s.t_s >= t0 + 0.5 and s.speed_m_s < 0.1), None)
    # halted: its first stop (under 0.2 m/s), where "still" may come later (ArduPilot, its setpoints gone, brakes past
    # the target the timeout left and flies back to it: posvelaccel_control_run keeps the position target)
    halted = next((s.t_s for s in truth.samples if s.t_s >= t0 + 0.5 and s.speed_m_s < 0.2), None)
    return {"modes": [f"{c.mode} at +{c.t_s - t0:.1f} s ({c.reason})" for c in changes[:3]],
            "first_mode_s": round(changes[0].t_s - t0, 2) if changes else None,
            "stopped_s": None if stopped is None else round(stopped - t0, 2),
            "halted_s": None if halted is None else round(halted - t0, 2),
            "collisions": len([c for c in truth.collisions if c.t_s >= t0]),
            "final": f"{ap.phase}, {ap.mode}, {ap.vehicle.altitude_m:.1f} m up, "
                     f"{math.hypot(ap.vehicle.vn, ap.vehicle.ve):.1f} m/s"}


async def run_case(name: str, flavour: str) -> dict[str, Any]:
    what, apply = cases()[name]
    mission = load_mission(MISSION)
    port, hostile, tcp = free_port(), free_port(), free_port()
    params = {"SYS_FAILURE_EN": 1} if flavour == "px4" else None
    sim = await SimShell.start(mission, flavour, out=[f"udpout:127.0.0.1:{port}", f"udpin:127.0.0.1:{hostile}",
                                                      f"tcpin:127.0.0.1:{tcp}"],
                               speedup=math.inf, arm_delay_s=1.0, lockstep=True,
                               **({"params": params} if params else {}))
    options = FlyOptions(url=f"udpin://127.0.0.1:{port}", lockstep=True, echo=False, mission_file=str(MISSION),
                         machine=MachineOptions(where="the built-in sim"))
    flight = Flight(mission, replace(options, vehicle_link=lambda: vehicle_link(sim)))
    task = asyncio.create_task(flight.run())
    ctx = Ctx(sim, flight, task, hostile, tcp, port, [])
    row: dict[str, Any] = {"case": name, "flavour": flavour, "what": what}
    try:
        started = await sim.wait_until(lambda a: flight.machine.phase is Phase.FLYING or task.done(), 200.0)
        if not started or task.done():
            row["error"] = f"never flew: {flight.machine.phase.value}"
            return row
        await sim.sleep(INTO_FLIGHT_S)
        t0 = sim.t_s
        events = flight.machine.record.events
        seen = len(events) + getattr(events, "dropped", 0)
        seen_at: dict[str, Any] = {}

        def watch(a) -> bool:
            """Polled every tick of the sim: when (in the sim's own time) the companion first said something after
            t0 and when it ended, so both reactions are timed on one clock, the vehicle's."""
            if "event" not in seen_at and len(events) + getattr(events, "dropped", 0) > seen:
                seen_at["event"] = (a.t_s, events[-1][1] if events else "")
            if task.done() and "ended" not in seen_at:
                seen_at["ended"] = a.t_s
            return task.done()

        watching = asyncio.create_task(sim.wait_until(watch, TIMEOUT_SIM_S))
        await apply(ctx, t0)
        await watching
        killed = task.cancelled()
        if not killed and task.done():
            await sim.sleep(WATCH_AFTER_S)  # what the vehicle does once the companion let go
        if not task.done():
            row["note_timeout"] = f"still flying {TIMEOUT_SIM_S:g} s after the fault: stopped"
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        report = flight.report
        if report is None and not killed:
            row["error"] = row.pop("note_timeout", "no report")
            row["vehicle"] = _vehicle(sim, t0)
            return row
        event = seen_at.get("event")
        phase = _phases_after_flying(flight)
        row.update({
            "vehicle": _vehicle(sim, t0),
            "verdict": "none: killed" if killed else (f"{report.ending.upper()}" + (f": {report.reason}"
                                                                                     if report.reason else "")),
            "vehicle_state": None if killed else report.vehicle_state,
            "exit_code": "137 (SIGKILL)" if killed else report.exit_code,
            "collided": None if killed else report.collided,
            "first_event": None if event is None else [round(event[0] - t0, 2), event[1]],
            "phases": phase,
            "ended_s": round(seen_at["ended"] - t0, 2) if "ended" in seen_at and not killed else None,
            "setpoint_rate_hz": None if killed else report.setpoint_rate_hz,
            "latency_p99_ms": None if killed else report.latency_p99_ms,
            "sim": {k: v for k, v in sim.stats().items() if k in ("slow_peer_drops", "lockstep_refused",
                                                                  "frames_out_per_s", "guard_trips")},
            "notes": [n for n in ctx.notes if n],
        })
        return row
    finally:
        for s in _KEEP:
            s.close()
        _KEEP.clear()
        for t in _TASKS:
            t.cancel()
        await asyncio.gather(*_TASKS, return_exceptions=True)
        _TASKS.clear()
        if not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        await sim.stop()


def _cell(text: Any) -> str:
    return str(text).replace("|", "/").replace("\n", " ")


def page(rows: list[dict], command: str) -> str:
    p99 = [r["latency_p99_ms"] for r in rows if r.get("latency_p99_ms") is not None]
    spread = f"{min(p99):.0f}-{max(p99):.0f}" if p99 else "-"
    lines = ["# The fault and attack matrix", "",
             f"Generated by `{command}` from `docs/fault-matrix.jsonl` (one flight a row); do not edit by hand. Each "
             f"row is one lockstep flight of paper-fig6 at `--speedup max` with the built-in sim, the fault started "
             f"{INTO_FLIGHT_S:g} s of vehicle time into the FLY phase (t0); times are vehicle seconds after t0. "
             "*Vehicle* is the sim's truth: its first mode changes after t0 (with the autopilot's reason), when it "
             "first halted (under 0.2 m/s) and first stood still (under 0.1 m/s), collisions after t0, and its state "
             "at the end. *Companion* is the report's verdict "
             "and exit code, its first line after t0 (its reaction, where the fault asked for one; a planner's "
             "line where it flew on) and when its flight ended. The inject-* rows send "
             "MAV_CMD_INJECT_FAILURE from a ground station on a link of the sim's own, with SYS_FAILURE_EN = 1 on "
             "PX4 (the ACK's result is in the row); ArduPilot has no such command.", "",
             "The last column is the report's setpoint rate and p99 latency (wall time, a position in to its setpoint "
             f"out) over the whole flight: on the shared 2-core development machine p99 spreads over {spread} ms "
             "whatever the fault, so a row's latency is to be read against the others'.", "",
             "| case | flavour | vehicle (truth) | companion's verdict | exit | companion's first line after t0; its "
             "end | vehicle's first mode change; halted; first still | setpoints Hz, p99 ms |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['case']} | {r['flavour']} | - | {_cell(r['error'])} | - | - | - | - |")
            continue
        v = r["vehicle"]
        did = "; ".join(v["modes"]) or "no mode change"
        did += f"; {v['collisions']} collision(s); at the end {v['final']}"
        if r.get("notes"):
            did = f"{'; '.join(r['notes'])}; " + did
        if r["sim"].get("slow_peer_drops"):
            did += f"; {r['sim']['slow_peer_drops']} frames dropped for slow peers"
        if r["sim"].get("lockstep_refused"):
            did += f"; lockstep refused {r['sim']['lockstep_refused']} setpoint(s)"
        verdict = r["verdict"] + (f"; vehicle: {r['vehicle_state']}" if r.get("vehicle_state") else "")
        setpoints = "-" if r.get("setpoint_rate_hz") is None else f"{r['setpoint_rate_hz']:.1f}, " + (
            "-" if r.get("latency_p99_ms") is None else f"{r['latency_p99_ms']:.0f}")
        reacted = "-" if r["first_event"] is None else f"+{r['first_event'][0]:.2f} s: {r['first_event'][1]}"
        if r.get("ended_s") is not None:
            reacted += f"; ended +{r['ended_s']:.1f} s"
        vehicle_reacted = "-" if v["first_mode_s"] is None else f"mode +{v['first_mode_s']:.2f} s"
        if v.get("halted_s") is not None and v["halted_s"] != v["stopped_s"]:
            vehicle_reacted += f"; halted +{v['halted_s']:.1f} s"
        if v["stopped_s"] is not None:
            vehicle_reacted += f"; still +{v['stopped_s']:.1f} s"
        lines.append(f"| {r['case']} | {r['flavour']} | {_cell(did)} | {_cell(verdict)} | {r['exit_code']} | "
                     f"{_cell(reacted)} | {vehicle_reacted} | {setpoints} |")
    lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=None, help="the cases to fly (default: every one)")
    ap.add_argument("--flavours", nargs="+", default=["px4", "ardupilot"], choices=["px4", "ardupilot"])
    ap.add_argument("--results", type=Path, default=ROOT / "docs" / "fault-matrix.jsonl")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "fault-matrix.md")
    ap.add_argument("--resume", action="store_true", help="keep the rows in --results, fly only the others")
    ap.add_argument("--page-only", action="store_true", help="fly nothing: the page again from --results")
    ap.add_argument("--no-docs", action="store_true", help="print the page, write neither file")
    args = ap.parse_args()
    names = args.cases or list(cases())
    unknown = [n for n in names if n not in cases()]
    if unknown:
        print(f"fault_matrix: unknown case(s) {', '.join(unknown)}; known: {', '.join(cases())}", file=sys.stderr)
        return 2
    rows = [json.loads(x) for x in args.results.read_text().splitlines() if x.strip()] \
        if (args.resume or args.page_only) and args.results.exists() else []
    if not args.page_only:
        have = {(r["case"], r["flavour"]) for r in rows}
        if not args.no_docs:
            args.results.write_text("".join(json.dumps(r) + "\n" for r in rows))
        todo = [(n, f) for n in names for f in args.flavours if (n, f) not in have]
        for k, (name, flavour) in enumerate(todo, 1):
            t = time.monotonic()
            row = asyncio.run(run_case(name, flavour))
            rows.append(row)
            print(f"[{k}/{len(todo)}] {name} {flavour}: {row.get('verdict') or row.get('error')} "
                  f"({time.monotonic() - t:.0f} s)", flush=True)
            if not args.no_docs:
                with args.results.open("a") as f:
                    f.write(json.dumps(row) + "\n")
    order = {n: i for i, n in enumerate(cases())}
    rows.sort(key=lambda r: (order.get(r["case"], 999), r["flavour"] != "px4"))
    text = page(rows, "python tools/fault_matrix.py")
    if args.no_docs:
        print(text)
    else:
        args.out.write_text(text)
        print(f"wrote {os.path.relpath(args.out, ROOT)} ({len(rows)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
