"""Re-running the flight machine on a log, exactly as the flight ran it, and the check (`--check`).

    link 0 (from the vehicle)     --> clock.observe(wall, msg); machine.handle(Frame(clock.now(wall), msg))
    link 2 (the shell's journal)  --> an input (tick, MAVSDK result, Ctrl-C, stdout closed): machine.handle(it),
                                      at the time it carries; or a MAVSDK action the shell ran (Run)
    link 3 (sent), component 196  --> the setpoints and commands the companion sent

The inputs go through the flight's own drive loop (companion/flight/drive.py), record for record:
`Drive.start` first, every input in log order (the relay logs each one before the machine sees it, so
the log keeps the machine's order), the clock built with the flight's rate, and nothing more once the
machine has ended; the sends are counted and the crash and no-outcome endings worded by it too. The same
inputs rebuild the same machine, so what it computes is what the flight computed; the check compares:

    (a) every setpoint sent with the setpoints the machine computed for the same input (time_boot_ms),
        within TOLERANCE_M: the shell sends the newest setpoint of a batch and resends the current one
        (as a position-only hold, `Setpoint.held`), so a sent setpoint is always one the machine emitted for
        that input, or its hold, and only those;
    (b) the COMMAND_LONGs sent with the machine's SendCommand outputs (command and params, in order);
    (c) the journal's Run records with the machine's Run outputs (the action, in order);
    (d) the ending (phase and exit code) with the one in the flight's report.

A log without journal records (written before the flight machine) cannot be re-run: without the
shell's inputs the machine never leaves CONNECTING, and guessing them would check nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from companion.flight import journal
from companion.flight.drive import Drive, report_speedup
from companion.flight.machine import FlightMachine
from companion.flight.offboard import Setpoint, mavlink
from companion.flight.report import SendStats
from companion.flight.vocabulary import ActionDone, Ending, Event, Run, SendCommand, SendSetpoint
from companion.link.clock import VehicleClock
from companion.link.ids import COMPANION_COMPONENT as COMPANION_COMPID
from companion.link.ids import LINK_JOURNAL, LINK_RECEIVED, LINK_SENT
from companion.replay.load import LoadedLog, Setup

# The logged setpoint is float32: it resolves 0.5 mm or better within 8 km of the local origin, so 1 mm
# absorbs the rounding of any real flight and still catches any change a planner edit would make.
TOLERANCE_M = 1e-3


@dataclass
class Divergence:
    """Where the log and the re-run first disagree, of one kind: setpoint, command, action or ending."""

    kind: str
    index: int  # the record where it shows (len(records): at the end of the log)
    t_s: float | None
    input: dict[str, Any] | None  # what the machine was handling (for a setpoint: the position it answers)
    sent: dict[str, Any] | None  # what the flight did (None: nothing)
    computed: dict[str, Any] | None  # what the machine computes now (None: nothing)
    after_damage: bool = False

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "record": self.index, "t_s": None if self.t_s is None else round(self.t_s, 4),
                "input": self.input, "sent": self.sent, "computed": self.computed, "after_damage": self.after_damage}

    def __str__(self) -> str:
        if self.kind == "ending":
            return (f"the ending differs: the flight's report says {_item_text(self.sent)}; the re-run ends "
                    f"{_item_text(self.computed)}" + (f" (at t={self.t_s:.3f} s)" if self.t_s is not None else ""))
        when = "at the end of the log" if self.t_s is None else f"at t={self.t_s:.3f} s"
        what = {"setpoint": "setpoint sent", "command": "command sent", "action": "MAVSDK action run"}[self.kind]
        text = (f"first divergence {when} ({what}): input {_input_text(self.input)}; sent {_item_text(self.sent)}, "
                f"computed {_item_text(self.computed)}")
        if self.after_damage:
            text += "; the log is damaged before this point, so lost inputs may be the cause"
        return text


def _input_text(inp: dict[str, Any] | None) -> str:
    if inp is None:
        return "none (no logged input carries it)"
    if inp.get("type") == "LOCAL_POSITION_NED":
        return (f"LOCAL_POSITION_NED time_boot_ms {inp['time_boot_ms']} at t={inp['t_s']:.3f} s, local NED "
                f"({inp['x']:.3f}, {inp['y']:.3f}, {inp['z']:.3f})")
    where = f" at t={inp['t_s']:.3f} s" if inp.get("t_s") is not None else ""
    rec = f" (record {inp['record']})" if inp.get("record") is not None else ""
    return f"{inp['event']}{where}{rec}"


def _item_text(item: dict[str, Any] | None) -> str:
    if item is None:
        return "nothing"
    if "north_m" in item:
        mode = f" [{item['mode']}]" if "mode" in item else ""
        vel = f" v ({item['vn_m_s']:.3f}, {item['ve_m_s']:.3f})" if "vn_m_s" in item else ""
        return f"({item['north_m']:.3f}, {item['east_m']:.3f}, {item['down_m']:.3f}){vel}{mode}"
    if "command" in item:
        return f"{item['name']} ({', '.join(f'{p:g}' for p in item['params'])})"
    if "action" in item:
        return item["action"]
    if "ending" in item:
        return f"{item['ending']} (exit {item['exit_code']})" + (f": {item['reason']}" if item.get("reason") else "")
    return str(item)


@dataclass
class Rerun:
    """One pass over a log: each record's vehicle time and, when it could be re-run, the machine and the check."""

    setup: Setup
    drive: Drive | None = None  # the flight's drive loop around the re-run machine
    why_not: str | None = None  # why the flight was not re-run
    journal_records: int = 0
    times: list[float] = field(default_factory=list)  # vehicle time of each record (the flight's clock)
    end_index: int | None = None  # the record on which the machine ended
    speedup: float = 1.0  # the clock's over the whole log (the report's speedup: the shell reads it at the end)
    setpoints_sent: list[tuple[float, float, float]] = field(default_factory=list)  # t, x, y (mission frame)
    # the check
    setpoints_checked: int = 0
    setpoints_differing: int = 0
    commands: tuple[int, int] = (0, 0)  # (sent, computed)
    actions: tuple[int, int] = (0, 0)  # (run, computed)
    first: dict[str, Divergence] = field(default_factory=dict)  # the first divergence of each kind
    ending_note: str | None = None  # why the ending was not compared

    def __repr__(self) -> str:
        """A few lines: how the re-run ended and what the check counted; the per-record lists by length."""
        mission = None if self.setup.mission is None else self.setup.mission.name
        m, e, d = self.machine, self.ending, self.divergence
        machine = None if m is None else f"<FlightMachine in {m.phase.value}>"
        ending = None if e is None else f"<{e.phase.value}, exit {e.exit_code}>"
        divergence = None if d is None else f"<{d.kind} at record {d.index}>"
        return (f"Rerun(mission={mission!r}, machine={machine}, why_not={self.why_not!r}, "
                f"ending={ending}, crashed={self.crashed!r},\n"
                f"      times=<{len(self.times)} records>, speedup={self.speedup:.3f}, "
                f"setpoints_sent=<{len(self.setpoints_sent)}>, setpoints_checked={self.setpoints_checked}, "
                f"setpoints_differing={self.setpoints_differing},\n"
                f"      commands={self.commands}, actions={self.actions}, divergence={divergence})")

    @property
    def machine(self) -> FlightMachine | None:
        return None if self.drive is None else self.drive.machine

    @property
    def ended(self) -> bool:
        """The machine ended (or raised, which ends a flight too): nothing more is fed to it."""
        return self.drive is not None and self.drive.ended

    @property
    def crashed(self) -> str | None:
        """Why the machine raised on this log (the flight's ending then), or None."""
        return None if self.drive is None or self.drive.crashed is None else self.drive.crashed.reason

    @property
    def sends(self) -> SendStats:
        """The setpoints sent while the companion had the vehicle and their latencies, as the flight counted them."""
        return SendStats() if self.drive is None else self.drive.sends

    @property
    def ending(self) -> Ending | None:
        return None if self.machine is None else self.machine.ending

    @property
    def divergence(self) -> Divergence | None:
        """The first divergence in the log, of any kind."""
        return min(self.first.values(), key=lambda d: d.index, default=None)


def rerun(log: LoadedLog, setup: Setup, observe: Callable[[FlightMachine, float], None] | None = None) -> Rerun:
    """Re-run the flight on the log's inputs (see the module docstring); the check is done on the way.

    `observe(machine, t_s)`, when given, is called after each input the machine took (the live view, which
    paces the re-run to the flight's vehicle time); whatever it raises ends the re-run there."""
    r = Rerun(setup, journal_records=sum(1 for rec in log.records if rec.link == LINK_JOURNAL))
    clock = VehicleClock(setup.speedup)
    if setup.mission is None:
        r.why_not = "no mission: pass --mission (the log has no sidecar LOG.json with one)"
    elif r.journal_records == 0:
        r.why_not = ("the log has no journal records (the shell's inputs: ticks, MAVSDK results, Ctrl-C; link 2): "
                     "it was written by a companion fly older than the flight machine, so its flight cannot be "
                     "re-run exactly")
    else:
        m = FlightMachine(setup.mission, setup.options, guarded=setup.guarded)
        m.planner.keep_scanned = True  # for --plot's grey area: one byte a map cell, offline
        r.drive = Drive(m)
    check = _Check(r, log.first_inner_gap)
    if r.drive is not None:
        check.take(r.drive.start(), -1)
    for i, rec in enumerate(log.records):
        wall, msg = rec.t_us * 1e-6, rec.msg
        item = journal.decode(msg) if rec.link == LINK_JOURNAL else None  # a shell input, or a Run it did
        if rec.link == LINK_RECEIVED:
            clock.observe(wall, msg)
        t = item.t_s if isinstance(item, Event) else clock.now(wall)
        r.times.append(t)
        if r.drive is None:
            continue
        if rec.link == LINK_RECEIVED and not r.ended:
            if msg.get_type() == "LOCAL_POSITION_NED":
                check.position_fed(msg, t, i)
            _feed(r, check, msg, t, rec.t_us, i, observe)
        elif isinstance(item, Event) and not r.ended:
            _feed(r, check, item, t, rec.t_us, i, observe)
        elif isinstance(item, Run):
            check.ran(item, i, t)
        elif rec.link == LINK_SENT and msg.get_srcComponent() == COMPANION_COMPID:
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                r.drive.sent(int(msg.time_boot_ms), rec.t_us, clock.send_time(wall))  # as the shell counts it
                check.setpoint_sent(msg, i, t)
            elif msg.get_type() == "COMMAND_LONG":
                check.command_sent(msg, i, t)
    r.speedup = report_speedup(clock, setup.lockstep)  # as the shell reports it
    if r.drive is not None:
        # the flight's shell ended without the machine (its report says so): as its _finish puts it; without a
        # report the log just stops (a killed companion, a copy taken mid-flight), and so does the re-run
        if r.end_index is None and not _stops_early(log, setup) and setup.report is not None:
            r.drive.finish()
        check.tail(log)
    return r


def _feed(r: Rerun, check: _Check, item: Any, t_s: float, t_us: int, index: int,
          observe: Callable[[FlightMachine, float], None] | None) -> None:
    """One input to the drive loop; a machine that raises ends the flight there, as the shell's _logic_died does."""
    check.last_input = (item, t_s, index)
    try:
        outs = r.drive.feed(item, t_s, t_us)
    except Exception as err:
        r.drive.crash(err)
        r.drive.finish()
        outs = []
    check.take(outs, index)
    if r.ended and r.end_index is None:
        r.end_index = index
    if observe is not None:
        observe(r.drive.machine, t_s)


class _Check:
    """The comparison of what the log shows the flight did with what the re-run machine computes."""

    def __init__(self, r: Rerun, gap: int | None) -> None:
        self.r, self.gap = r, gap
        self.computed: dict[int, list[Setpoint]] = {}  # time_boot_ms -> every setpoint the machine emitted for it
        self.commands: list[tuple[SendCommand, int, Any]] = []  # the output, its record, the input that caused it
        self.runs: list[tuple[Run, int, Any]] = []
        self.positions: dict[int, dict[str, Any]] = {}  # time_boot_ms -> the LOCAL_POSITION_NED fed, described
        self.sent_commands = self.sent_runs = 0
        self.last_input: Any = None  # (item, t_s, record) the machine handled last; None: its start

    def diverge(self, kind: str, index: int, t_s: float | None, inp, sent, got) -> None:
        if kind not in self.r.first:
            if not isinstance(inp, dict):
                inp = _describe(*inp) if inp else {"event": "start", "t_s": 0.0, "record": None}
            self.r.first[kind] = Divergence(kind, index, t_s, inp, sent, got,
                                            after_damage=self.gap is not None and index >= self.gap)

    def position_fed(self, msg, t_s: float, index: int) -> None:
        """A LOCAL_POSITION_NED the machine takes: the input a divergent setpoint answers."""
        tag = int(msg.time_boot_ms)
        self.positions[tag] = {"type": "LOCAL_POSITION_NED", "t_s": round(t_s, 4), "record": index,
                               "time_boot_ms": tag, "x": float(msg.x), "y": float(msg.y), "z": float(msg.z)}

    def take(self, outs: list, index: int) -> None:
        for out in outs:
            if isinstance(out, SendSetpoint):
                self.computed.setdefault(out.setpoint.tag_ms, []).append(out.setpoint)
            elif isinstance(out, SendCommand):
                self.commands.append((out, index, self.last_input))
            elif isinstance(out, Run):
                self.runs.append((out, index, self.last_input))

    def ran(self, run: Run, index: int, t_s: float) -> None:
        """A MAVSDK action the journal shows the shell ran: the machine's next Run output."""
        got = self.runs[self.sent_runs] if self.sent_runs < len(self.runs) else None
        if got is None or got[0].action is not run.action:
            self.diverge("action", index, t_s, got[2] if got else self.last_input, {"action": run.action.name},
                         {"action": got[0].action.name} if got else None)
        self.sent_runs += 1

    def setpoint_sent(self, msg, index: int, t_s: float) -> None:
        """A setpoint sent: one the machine emitted for the same position, or its position-only hold."""
        r, m, tag = self.r, self.r.machine, int(msg.time_boot_ms)
        if m.anchor is not None:
            r.setpoints_sent.append((t_s, *m.to_mission(float(msg.x), float(msg.y))))
        r.setpoints_checked += 1
        got = self.computed.get(tag, [])
        # the machine's setpoint, or its position-only hold (the shell's keepalive resend: Setpoint.held)
        if not any(sp.close_to(msg, TOLERANCE_M) or sp.held().close_to(msg, TOLERANCE_M) for sp in got):
            r.setpoints_differing += 1
            self.diverge("setpoint", index, t_s, self.positions.get(tag),
                         {"north_m": float(msg.x), "east_m": float(msg.y), "down_m": float(msg.z),
                          "vn_m_s": float(msg.vx), "ve_m_s": float(msg.vy), "type_mask": int(msg.type_mask),
                          "time_boot_ms": tag}, _setpoint_json(got[-1]) if got else None)

    def command_sent(self, msg, index: int, t_s: float) -> None:
        """A COMMAND_LONG sent: the machine's next SendCommand output, to float32's precision."""
        got = self.commands[self.sent_commands] if self.sent_commands < len(self.commands) else None
        params = tuple(float(getattr(msg, f"param{k}")) for k in range(1, 8))
        if got is None or not _same_command(got[0], int(msg.command), params):
            self.diverge("command", index, t_s, got[2] if got else self.last_input,
                         _command_json(int(msg.command), params),
                         _command_json(got[0].command, got[0].params) if got else None)
        self.sent_commands += 1

    def tail(self, log: LoadedLog) -> None:
        """What the machine computed that the log never shows, and the ending."""
        r, n = self.r, len(log.records)
        r.commands, r.actions = (self.sent_commands, len(self.commands)), (self.sent_runs, len(self.runs))
        m, report = r.machine, r.setup.report
        # a flight that ended (its report is there) in a whole log shows every command and action; a log that is
        # cut, or stops without a report (a killed companion), may have lost the last ones
        if report is not None and not _stops_early(log, r.setup):
            if len(self.commands) > self.sent_commands:
                out, index, inp = self.commands[self.sent_commands]
                self.diverge("command", index + 1, inp[1] if inp else 0.0, inp, None,
                             _command_json(out.command, out.params))
            if len(self.runs) > self.sent_runs:
                out, index, inp = self.runs[self.sent_runs]
                self.diverge("action", index + 1, inp[1] if inp else 0.0, inp, None, {"action": out.action.name})
        if report is None:
            r.ending_note = "no report in the sidecar (a flight killed before it ended?): the ending is not compared"
            return
        e = r.ending
        if e is None:
            cut = f"incomplete, as the flight's report says ({report.log_error})" if report.log_error else "cut short"
            r.ending_note = (f"the log is {cut}: the re-run stops in phase {m.phase.value}, the ending is not in "
                             "the log")
            return
        if (e.phase.value, e.exit_code) != (report.ending, report.exit_code):
            t_end = m.record.phases[-1][0] if r.ended and m.record.phases else None
            self.diverge("ending", n, t_end, {"event": "the end of the flight", "t_s": t_end, "record": r.end_index},
                         {"ending": report.ending, "exit_code": report.exit_code, "reason": report.reason},
                         {"ending": e.phase.value, "exit_code": e.exit_code, "reason": e.reason})


def _stops_early(log: LoadedLog, setup: Setup) -> bool:
    """The log ends before its flight did: cut inside a record, or the flight's report says the disk stopped taking
    it (a full disk: whole records, then nothing)."""
    return log.cut_short or (setup.report is not None and setup.report.log_error is not None)


def _same_command(out: SendCommand, command: int, params: tuple[float, ...]) -> bool:
    """The logged params are float32: equal to the computed ones to float32's precision."""
    return out.command == command and all(
        (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6)
        for a, b in zip(out.params, params, strict=True))


def _command_json(command: int, params: tuple[float, ...]) -> dict[str, Any]:
    entry = mavlink.enums["MAV_CMD"].get(command)
    name = entry.name.removeprefix("MAV_CMD_") if entry is not None else f"command {command}"
    return {"command": command, "name": name, "params": [p if math.isfinite(p) else None for p in params]}


def _setpoint_json(sp: Setpoint) -> dict[str, Any]:
    return {"north_m": sp.north_m, "east_m": sp.east_m, "down_m": sp.down_m, "vn_m_s": sp.vn_m_s,
            "ve_m_s": sp.ve_m_s, "type_mask": sp.type_mask, "mode": sp.mode}


def _describe(event, t_s: float, index: int) -> dict[str, Any]:
    """An input of the machine (a vehicle frame or a journal event, at vehicle time `t_s`), for a divergence report."""
    out: dict[str, Any] = {"t_s": round(t_s, 4), "record": index}
    if not isinstance(event, Event):
        msg = event
        out["event"] = msg.get_type()
        if msg.get_type() == "LOCAL_POSITION_NED":
            out.update(type="LOCAL_POSITION_NED", time_boot_ms=int(msg.time_boot_ms), x=float(msg.x),
                       y=float(msg.y), z=float(msg.z))
    elif isinstance(event, ActionDone):
        out["event"] = f"{event.action.name} {event.outcome.name} (journal)"
    else:
        out["event"] = f"{type(event).__name__.lower()} (journal)"
    return out


def check_result(r: Rerun) -> dict[str, Any]:
    """The check as JSON: ok only if the flight was re-run and nothing diverged."""
    d = r.divergence
    ok = r.machine is not None and d is None
    out: dict[str, Any] = {"ok": ok, "reason": r.why_not, "tolerance_m": TOLERANCE_M}
    if r.machine is not None:
        e, report = r.ending, r.setup.report
        out.update({
            "setpoints": {"checked": r.setpoints_checked, "differing": r.setpoints_differing},
            "commands": {"sent": r.commands[0], "computed": r.commands[1]},
            "actions": {"run": r.actions[0], "computed": r.actions[1]},
            "ending": {"rerun": None if e is None else {"ending": e.phase.value, "exit_code": e.exit_code},
                       "flight": None if report is None else {"ending": report.ending, "exit_code": report.exit_code},
                       "note": r.ending_note},
            "diverged": sorted(r.first),
        })
    out["first_divergence"] = None if d is None else d.to_json()
    return out
