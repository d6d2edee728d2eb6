"""The summary of a replayed flight: one JSON-able dict, and its printing.

    vehicle (who flew), phases (the re-run machine's, vehicle time), mode changes and who asked for them,
    path, clearance, collisions, holds, dropped frames, the ending, setpoint rate and gaps, latency,
    statustexts, message counts, and the flight's own report rebuilt and compared with the one it wrote.

Who changed a mode is read from the log, never guessed: a change within MODE_WINDOW_S after the
companion's DO_SET_MODE or a MAVSDK action the journal shows it ran (take-off, land, hold, return) is
the companion's; the change the machine ended the flight on as handed-over is someone else's.
"""

from __future__ import annotations

import math
import textwrap
from collections import Counter
from pathlib import Path
from typing import Any

from companion.flight import journal
from companion.flight.offboard import autopilot_name, is_armed, is_offboard_mode, mavlink, mode_name
from companion.flight.report import build_report, max_gap_s, rate_hz
from companion.flight.vocabulary import Action, Phase, Run
from companion.link.ids import (
    AUTOPILOT_COMPONENT,
    COMPANION_COMPONENT,
    LINK_JOURNAL,
    LINK_RECEIVED,
    LINK_SENT,
    MAVSDK_COMPONENT,
    is_autopilot_heartbeat,
)
from companion.link.statustext import StatusTextReader
from companion.outputs import Verbosity, clearance_text, describe_faults, without_stamp
from companion.replay.load import LoadedLog, Setup
from companion.replay.rerun import TOLERANCE_M, Rerun

MODE_WINDOW_S = 3.0  # vehicle seconds from a request to the heartbeat that shows the new mode
DIRECTIONS = {LINK_RECEIVED: "received", 1: "link 1", LINK_JOURNAL: "journal", LINK_SENT: "sent"}
# The fly report's figures a replay rebuilds: exactly (the same machine on the same inputs), and the two
# that depend on when the flight's shell sent relative to its machine's thread (relative tolerance)
REPORT_EXACT = ("waypoints_reached", "min_clearance_m", "path_length_m", "flight_time_s", "astar_runs",
                "cells_expanded", "mode_switches", "holds", "ending", "exit_code")
REPORT_TIMING = {"setpoint_rate_hz": (0.03, 0.0), "max_setpoint_gap_s": (0.1, 0.02)}  # (relative, absolute s)


def _enum_name(enum: str, value: int, prefix: str) -> str:
    entry = mavlink.enums[enum].get(value)
    return entry.name.removeprefix(prefix) if entry is not None else f"{enum} {value}"


def _log_stopped(s: Setup) -> list[str]:
    """The flight's own word that its log stops early (the disk refused it), as one more line of damage."""
    return [f"incomplete, as the flight's report says: {s.report.log_error}"] if s.report and s.report.log_error else []


def summary(log: LoadedLog, r: Rerun) -> dict[str, Any]:
    """The replay as one JSON-able dict (None where a figure needs the re-run and there is none)."""
    s, m = r.setup, r.machine
    scan = _scan(log, r)
    times = r.times
    t_first, t_last = (times[0], times[-1]) if times else (0.0, 0.0)
    duration = t_last - t_first
    wall = (log.records[-1].t_us - log.records[0].t_us) * 1e-6 if log.records else 0.0
    out: dict[str, Any] = {
        "log": str(log.path), "records": len(log.records), "bytes": log.size, "damage": log.damage() + _log_stopped(s),
        "notes": list(s.notes), "mission": s.mission.name if s.mission else None, "mission_from": s.mission_from,
        "speedup": round(r.speedup, 3), "clock": s.speedup_from, "journal_records": r.journal_records,
        "rerun": m is not None, "rerun_note": r.why_not,
        "duration_s": round(duration, 3), "wall_duration_s": round(wall, 3), "t_first_s": round(t_first, 3),
        "vehicle": {"system": scan["sysid"],
                    "autopilot": autopilot_name(scan["autopilot"]) if scan["autopilot"] is not None else None,
                    "autopilot_id": scan["autopilot"],
                    "type": _enum_name("MAV_TYPE", scan["type"], "MAV_TYPE_").lower().replace("_", " ")
                    if scan["type"] is not None else None, "firmware": scan["firmware"]},
        "phases": [{"t_s": round(t, 3), "phase": p} for t, p in m.record.phases] if m else [],
        "mode_changes": scan["mode_changes"],
        "statustexts": [{"t_s": round(t, 3), "severity": _enum_name("MAV_SEVERITY", sev, "MAV_SEVERITY_"),
                         "text": text} for t, sev, text in scan["statustexts"]],
        "messages": _messages(scan["counts"], duration),
        # what the flight's own report and mission say of the link: a .tlog keeps no signature, nor the faults
        "signed": s.report.link.signed if s.report is not None and s.report.link is not None else None,
        "faults": describe_faults(s.mission.faults) if s.mission is not None else "",
    }
    if r.why_not and m is None:
        out["notes"].append(f"not re-run: {r.why_not}")
    sent = scan["counts"]["sent", "SET_POSITION_TARGET_LOCAL_NED"]
    if m is None:
        out["flight"] = {"path_length_m": round(scan["local_path_m"], 3), "frame": "local NED while in offboard mode"}
        out["ending"] = None
        out["dropped"] = None
        out["setpoints"] = {"sent": sent, "in_offboard": len(scan["offboard_sends"]),
                            "rate_hz": round(rate_hz(scan["offboard_sends"]), 2),
                            "max_gap_s": round(max_gap_s(scan["offboard_sends"]), 4), "latency_ms": None,
                            "counted": "while the vehicle's heartbeat said offboard"}
        return out
    report = rebuilt_report(log, r)
    rec = m.record
    out["flight"] = {
        "frame": "mission (local NED - position at arming + mission start)",
        "path_length_m": report.path_length_m, "flight_time_s": report.flight_time_s,
        "waypoints_reached": report.waypoints_reached, "waypoints": report.waypoints,
        "min_clearance_m": report.min_clearance_m, "collided": report.collided,
        "keeps_m": m.mission.inflation_m,  # what the planner keeps from an obstacle: radius + safety margin
        "collisions": [{"t_s": round(c.t_s, 3), "obstacle": c.obstacle, "x": round(c.x_m, 3), "y": round(c.y_m, 3),
                        "phase": c.phase} for c in rec.collisions],
        "holds": [{"t_s": round(t, 3), "x": round(x, 3), "y": round(y, 3)} for t, x, y in rec.holds],
        "astar_runs": report.astar_runs, "cells_expanded": report.cells_expanded,
        "mode_switches": report.mode_switches,
        "events": [{"t_s": round(t, 3), "text": text} for t, text in rec.events],
    }
    e = m.ending
    out["ending"] = None if e is None else {"phase": e.phase.value, "reason": e.reason, "vehicle": e.vehicle,
                                            "exit_code": e.exit_code}
    out["last_phase"] = m.phase.value
    if r.crashed:
        out["notes"].append(f"the flight logic raised on this log: {r.crashed}")
    out["dropped"] = dict(rec.dropped)

    lat = r.sends.latency
    out["setpoints"] = {"sent": sent, "in_offboard": r.sends.count, "rate_hz": report.setpoint_rate_hz,
                        "max_gap_s": report.max_setpoint_gap_s,
                        "counted": "while the companion had the vehicle (offboard, or a guard's takeovers)",
                        "latency_ms": None if not lat.n else {"p50": report.latency_p50_ms,
                                                              "p99": report.latency_p99_ms,
                                                              "max": round(lat.max_s * 1e3, 3)}}
    out["report"] = report.model_dump(mode="json")
    if s.report is not None:
        out["report_differences"] = compare_reports(report, s.report)
    return out


def rebuilt_report(log: LoadedLog, r: Rerun):
    """The fly report, built again by the same function from the re-run machine and the sends read back."""
    s = r.setup
    return build_report(r.machine, r.sends, connect=s.options.where, speedup=r.speedup, mission_file=s.mission_file,
                        log=str(log.path))


def compare_reports(mine, theirs) -> dict[str, dict[str, Any]]:
    """The figures of the flight's report the replay does not reproduce: {key: {report, replay}}."""
    diff = {}
    for key in (*REPORT_EXACT, *REPORT_TIMING):
        a, b = getattr(theirs, key), getattr(mine, key)
        if key in REPORT_TIMING:
            rel, tol = REPORT_TIMING[key]
            ok = a is not None and b is not None and abs(a - b) <= max(rel * abs(a), tol)
        else:
            ok = a == b
        if not ok:
            diff[key] = {"report": a, "replay": b}
    return diff


def _scan(log: LoadedLog, r: Rerun) -> dict[str, Any]:
    """What the summary reads straight off the log: the vehicle, modes and who set them, texts, counts."""
    m = r.machine
    sysid = m.sysid if m is not None and m.sysid is not None else None
    autopilot = vtype = firmware = None
    counts: Counter = Counter()
    requests: list[dict[str, Any]] = []  # the companion's: t_s, what, refused
    changes: list[dict[str, Any]] = []
    texts: list[tuple[float, int, str]] = []
    statustexts = StatusTextReader()
    offboard_sends: list[float] = []
    local_path = 0.0
    last_local = None
    armed, mode, offboard = False, None, False
    handed = m is not None and m.ending is not None and m.ending.phase is Phase.HANDED_OVER
    # a log without a journal (an older companion) shows MAVSDK's own commands, from its component
    mavsdk_mode_commands = (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                            mavlink.MAV_CMD_DO_SET_MODE)
    mode_commands = (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_MISSION_START)  # ours
    mode_actions = {Action.TAKEOFF: "take-off", Action.LAND: "land", Action.HOLD: "hold", Action.RTL: "return"}
    for i, rec in enumerate(log.records):
        msg, t = rec.msg, r.times[i]
        kind = msg.get_type()
        counts[DIRECTIONS[rec.link], kind] += 1
        comp = msg.get_srcComponent()
        if rec.link == LINK_JOURNAL:
            item = journal.decode(msg)
            if isinstance(item, Run) and item.action in mode_actions:
                requests.append({"t_s": t, "what": f"MAVSDK {mode_actions[item.action]}, journal", "command": None,
                                 "refused": False})
            continue
        if rec.link == LINK_SENT:
            # MISSION_START: a guard's hand-back to PX4 selects Mission with it (flight/guarding.py)
            if kind == "COMMAND_LONG" and int(msg.command) in mode_commands \
                    and comp == COMPANION_COMPONENT:
                what = _enum_name("MAV_CMD", int(msg.command), "MAV_CMD_")
                requests.append({"t_s": t, "what": what, "command": int(msg.command), "refused": False})
            elif kind == "COMMAND_LONG" and comp == MAVSDK_COMPONENT and not r.journal_records \
                    and int(msg.command) in mavsdk_mode_commands:
                requests.append({"t_s": t, "what": f"MAVSDK {_enum_name('MAV_CMD', int(msg.command), 'MAV_CMD_')}",
                                 "command": int(msg.command), "refused": False})
            elif kind == "SET_POSITION_TARGET_LOCAL_NED" and comp == COMPANION_COMPONENT and offboard and armed:
                offboard_sends.append(t)
            continue
        if rec.link != LINK_RECEIVED:
            continue
        if sysid is None and is_autopilot_heartbeat(msg):
            sysid = msg.get_srcSystem()
        if msg.get_srcSystem() != sysid:
            continue
        if kind == "HEARTBEAT" and is_autopilot_heartbeat(msg, sysid):
            autopilot, vtype = int(msg.autopilot), int(msg.type)
            now_armed, new_mode = is_armed(msg), mode_name(msg)
            if mode is not None and new_mode != mode:
                changes.append({"t_s": round(t, 3), "from": mode, "to": new_mode,
                                **_who(t, i, requests, disarmed=armed and not now_armed,
                                       handed_over=handed and i == r.end_index)})
            armed, mode, offboard = now_armed, new_mode, is_offboard_mode(msg)
        elif comp != AUTOPILOT_COMPONENT:
            continue
        elif kind == "COMMAND_ACK":
            for q in reversed(requests):  # the latest request of this command not yet answered
                if q["command"] == int(msg.command) and "answered" not in q:
                    q["answered"], q["refused"] = True, int(msg.result) != mavlink.MAV_RESULT_ACCEPTED
                    break
        elif kind == "STATUSTEXT" and (text := statustexts.read(msg)) is not None:
            texts.append((t, int(msg.severity), text))
        elif kind == "AUTOPILOT_VERSION" and firmware is None:
            v = int(msg.flight_sw_version)
            firmware = f"{v >> 24 & 0xFF}.{v >> 16 & 0xFF}.{v >> 8 & 0xFF}"
        elif kind == "LOCAL_POSITION_NED" and offboard and armed:
            here = (float(msg.x), float(msg.y))
            if last_local is not None and all(map(math.isfinite, here)):
                local_path += math.dist(last_local, here)
            last_local = here
    return {"sysid": sysid, "autopilot": autopilot, "type": vtype, "firmware": firmware, "counts": counts,
            "mode_changes": changes, "statustexts": texts, "offboard_sends": offboard_sends,
            "local_path_m": local_path}


def _who(t: float, index: int, requests: list[dict[str, Any]], disarmed: bool, handed_over: bool) -> dict[str, Any]:
    """Who changed the mode, from what the log shows the companion asked for just before."""
    if handed_over:
        return {"by": "someone else: a pilot, a ground station or a failsafe (the companion handed the flight over "
                      "on this change)", "companion": False}
    asked = [q for q in requests if q["t_s"] <= t and not q["refused"]]
    if asked and t - asked[-1]["t_s"] <= MODE_WINDOW_S:
        q = asked[-1]
        return {"by": f"the companion ({q['what']}, {t - q['t_s']:.2f} s before)", "companion": True}
    if disarmed:
        return {"by": "the vehicle itself, on disarming", "companion": False}
    if asked:
        q = asked[-1]
        return {"by": f"the autopilot on its own (the companion's last request, {q['what']}, was "
                      f"{t - q['t_s']:.1f} s before)", "companion": False}
    return {"by": "the autopilot on its own, a pilot or a ground station (the companion had asked for nothing)",
            "companion": False}


def _messages(counts: Counter, duration: float) -> dict[str, dict[str, dict[str, float]]]:
    """Frames by direction and type, with their rate in vehicle time (the rate the autopilot set)."""
    out: dict[str, dict[str, dict[str, float]]] = {"received": {}, "sent": {}, "journal": {}}
    for (direction, kind), n in sorted(counts.items(), key=lambda kv: (kv[0][0], -kv[1], kv[0][1])):
        out.setdefault(direction, {})[kind] = {"count": n, "rate_hz": round(n / duration, 2) if duration > 0 else 0.0}
    return out


# ----------------------------------------------------------------------------------------- printing


def print_summary(s: dict[str, Any], verbosity: Verbosity = Verbosity.NORMAL) -> None:
    """The replay's summary; -v adds the flight's own lines (its events: every A* run and why), as `fly -v`."""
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
    p(f"  mission: {mission}; clock {s['speedup']:g}x ({s['clock']}); {s['journal_records']} journal records")
    if s["signed"] is not None:
        p(f"  link: {'signed (MAVLink 2)' if s['signed'] else 'not signed'}, as the flight's report says")
    if s["faults"]:
        p(f"  faults injected: {s['faults']}")
    p(f"  duration: {s['duration_s']:.1f} s of vehicle time ({s['wall_duration_s']:.1f} s wall); times below are "
      "vehicle seconds since the flight started")
    if s["phases"]:
        text = "phases: " + ", ".join(run.replace(" ", "\u00a0") for run in _phase_runs(s["phases"]))
        p(textwrap.fill(text, width=118, initial_indent="  ", subsequent_indent="          ").replace("\u00a0", " "))
    if s["mode_changes"]:
        p("  mode changes:")
        for mc in s["mode_changes"]:
            p(f"    {mc['t_s']:7.2f} s  {mc['from']} -> {mc['to']}: by {mc['by']}")
    f = s["flight"]
    if "waypoints" in f:
        clearance = clearance_text(f["min_clearance_m"], f.get("keeps_m"))
        p(f"  flown: path {f['path_length_m']:.1f} m in {f['flight_time_s']:.1f} s, waypoints "
          f"{f['waypoints_reached']}/{f['waypoints']}, min clearance {clearance}")
        for c in f["collisions"]:
            p(f"    COLLISION at {c['t_s']:.2f} s: {c['obstacle']} at ({c['x']:.1f}, {c['y']:.1f}) while {c['phase']}")
        p(f"  planner: A* runs {f['astar_runs']}, cells expanded {f['cells_expanded']}, mode switches "
          f"{f['mode_switches']}, holds {len(f['holds'])}")
        for h in f["holds"]:
            p(f"    held at {h['t_s']:.2f} s at ({h['x']:.1f}, {h['y']:.1f}): obstacle readings stale")
        dropped = s["dropped"]
        p("  dropped: " + (", ".join(f"{k} {n}" for k, n in dropped.items()) + " invalid frame(s)" if dropped
                           else "none"))
        if verbosity >= Verbosity.VERBOSE and f["events"]:
            p("  events:")
            for ev in f["events"]:
                p(f"    {ev['t_s']:7.2f} s  {without_stamp(ev['text'])}")
    else:
        p(f"  flown: path {f['path_length_m']:.1f} m ({f['frame']})")
    e = s["ending"]
    if e is not None:
        why = f" - {e['reason']}" if e["reason"] else ""
        p(f"  ending: {e['phase']}{why}; vehicle: {e['vehicle']}; exit code {e['exit_code']}")
    elif s.get("last_phase"):
        p(f"  ending: none in the log: it stops while {s['last_phase']} (a companion killed, or a log copied "
          "mid-flight)")
    sp = s["setpoints"]
    p(f"  setpoints: {sp['sent']} sent by the companion, {sp['rate_hz']:.1f} Hz in offboard, longest gap "
      f"{sp['max_gap_s']:.3f} s (vehicle time)")
    if sp["latency_ms"]:
        lat = sp["latency_ms"]
        p(f"  latency (a position received -> its setpoint sent, wall): p50 {lat['p50']:.1f} ms, "
          f"p99 {lat['p99']:.1f} ms, max {lat['max']:.1f} ms")
    if s["statustexts"]:
        p("  statustexts:")
        for st in s["statustexts"]:
            p(f"    {st['t_s']:7.2f} s  {st['severity']:<8} {st['text']}")
    p("  messages (count, rate in vehicle time):")
    for direction, items in s["messages"].items():
        if items:
            p(f"    {direction}: " + ", ".join(f"{k} {v['count']} ({v['rate_hz']:g} Hz)" for k, v in items.items()))
    if "report_differences" in s:
        if s["report_differences"]:
            why = " (expected: the log is damaged)" if s["damage"] else ""
            p(f"  the flight's report differs{why}: " + ", ".join(
                f"{k} {d['report']} (report) vs {d['replay']} (replay)" for k, d in s["report_differences"].items()))
        else:
            p("  the flight's report: every figure reproduced")


def _phase_runs(phases: list[dict[str, Any]]) -> list[str]:
    """Phases as "name t", the holds of a flight (holding, then flying again) folded into one entry each run."""
    out, k = [], 0
    while k < len(phases):
        ph = phases[k]
        n = 0
        while k + 2 * n + 1 < len(phases) and phases[k + 2 * n]["phase"] == "holding" \
                and phases[k + 2 * n + 1]["phase"] == "flying":
            n += 1
        if n > 1:
            out.append(f"holding/flying {n}x ({ph['t_s']:.1f}-{phases[k + 2 * n - 1]['t_s']:.1f})")
            k += 2 * n
        else:
            out.append(f"{ph['phase']} {ph['t_s']:.1f}")
            k += 1
    return out


def print_check(path: Path, check: dict[str, Any], log: LoadedLog, r: Rerun) -> None:
    dmg = f" (log damaged: {'; '.join(log.damage())})" if log.skipped else ""
    if r.machine is None:
        print(f"FAIL {path}: cannot be re-run: {r.why_not}{dmg}")
        return
    sp, cmd, act, e = check["setpoints"], check["commands"], check["actions"], check["ending"]
    mine, theirs = e["rerun"], e["flight"]
    if e["note"]:
        ending = f"ending not compared: {e['note']}"
    elif (mine["ending"], mine["exit_code"]) == (theirs["ending"], theirs["exit_code"]):
        ending = f"ending {mine['ending']} (exit {mine['exit_code']}) as reported"
    else:
        ending = (f"ending {mine['ending']} (exit {mine['exit_code']}), reported {theirs['ending']} "
                  f"(exit {theirs['exit_code']})")
    parts = [f"{sp['checked'] - sp['differing']} of {sp['checked']} setpoints agree within {TOLERANCE_M * 1e3:g} mm",
             f"commands {cmd['sent']} sent / {cmd['computed']} computed",
             f"MAVSDK actions {act['run']} run / {act['computed']} computed", ending]
    verdict = "PASS" if check["ok"] else "FAIL"
    print(f"{verdict} {path}: {'; '.join(parts)}{dmg}")
    if r.divergence is not None:
        print(f"  {r.divergence}")


# ------------------------------------------------------------------------------------------ the plot


class PlotView:
    """The re-run as plot_replay reads it, all in the mission frame, times in vehicle seconds."""

    def __init__(self, r: Rerun) -> None:
        m = r.machine
        rec = m.record
        self.track = rec.track  # (t, x, y, mode) while the companion flew
        self.positions = rec.airborne  # (t, x, y) while armed
        self.setpoints = r.setpoints_sent  # (t, x, y) as sent
        self.planned = m.planner.stats.trace
        self.scanned = m.planner.stats.scanned
        self.holds = rec.holds
        self.known_map = m.options.known_map  # every standing obstacle on the map before take-off
        self.horizon_m = m.planner.replan_horizon  # how far ahead of the vehicle the planner commits, at most
        armed = next((k for k, (_, p) in enumerate(rec.phases) if p == "arming"), 0)
        self.phases = [(t, p) for t, p in rec.phases[armed:]]


def plot_title(s: dict[str, Any]) -> str:
    f, v, e = s["flight"], s["vehicle"], s["ending"] or {}
    clearance = clearance_text(f.get("min_clearance_m"))
    return (f"{s['mission']} replayed from {Path(s['log']).name} ({v['autopilot']}, {s['speedup']:g}x): "
            f"{e.get('phase')}\npath {f['path_length_m']:.1f} m, waypoints {f.get('waypoints_reached')}/"
            f"{f.get('waypoints')}, min clearance {clearance}, A* runs {f.get('astar_runs')}, "
            f"cells expanded {f.get('cells_expanded')}, "
            f"holds {len(f.get('holds', []))}")
