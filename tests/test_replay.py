"""`companion replay`: the whole-flight --check, the summary, damaged logs, folders, --json, --out pacing.

Everything runs on the two flights in tests/data (PX4 paper-fig6 and ArduPilot concave-trap, flown by the
real `companion fly` at 10x), or on logs cut and rewritten from them, so no flight is needed. A full
re-run of a shipped flight costs seconds, so each is run once (`shipped`); the tests that change a log
work on its first minute or so (`prefix`), with a sidecar that has no report, so no ending is expected.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.commands.cli import main
from companion.flight import journal
from companion.flight.machine import FlightMachine
from companion.flight.report import FlightReport, Sidecar
from companion.flight.vocabulary import Action, Event, Frame, SendSetpoint
from companion.link.clock import VehicleClock
from companion.link.tlog import TlogWriter, read_tlog
from companion.replay import stream as replay_stream
from companion.replay.load import load_log
from companion.replay.rerun import TOLERANCE_M
from companion.replay.summary import compare_reports, print_summary
from companion.world.mission import parse_mission

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
PAPER = DATA / "paper-fig6-px4.tlog"
TRAP = DATA / "concave-trap-ardupilot.tlog"
SHIPPED = [PAPER, TRAP]
COMPANION = 196
REPORT_EXACT = ("waypoints_reached", "min_clearance_m", "path_length_m", "flight_time_s", "astar_runs",
                "cells_expanded", "mode_switches", "holds", "ending", "exit_code", "min_time_s", "time_ratio")


def run_json(*args) -> tuple[int, dict]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["replay", *map(str, args), "--json"])
    return code, json.loads(out.getvalue(), parse_constant=_no_constants)


def _no_constants(name: str):
    raise AssertionError(f"{name} in the JSON")


@pytest.fixture(scope="module")
def shipped(tmp_path_factory) -> dict[Path, dict]:
    """`replay LOG --check --json --plot FIG` of each shipped flight, run once for the module."""
    docs = {}
    for log, suffix in zip(SHIPPED, (".png", ".svg"), strict=True):
        plot = tmp_path_factory.mktemp("plots") / f"{log.stem}{suffix}"
        code, doc = run_json(log, "--check", "--plot", plot)
        assert code == 0, doc["check"]
        docs[log] = doc
    return docs


def sidecar(log: Path) -> Sidecar:
    return Sidecar.model_validate_json(log.with_suffix(".json").read_text())


def is_sent_setpoint(rec) -> bool:
    return rec.link == 3 and rec.msg.get_srcComponent() == COMPANION and \
        rec.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"


def write_log(path: Path, records, src: Path | None = None, report: bool = False) -> Path:
    """Records (TlogRecord or (t_us, frame)) to a log, with src's sidecar beside it (its report only if asked)."""
    with TlogWriter(path) as w:
        for rec in records:
            t_us, frame = rec[0], rec[1]
            w.write(frame, t_us)
    if src is not None:
        doc = json.loads(src.with_suffix(".json").read_text())
        if not report:
            doc.pop("report", None)
        path.with_suffix(".json").write_text(json.dumps(doc))
    return path


@functools.cache
def records_of(log: Path) -> tuple:
    """Every record of a shipped log, read once."""
    return tuple(read_tlog(log))


PREFIX_SPEEDUP = 9.5  # the lockstep speed of the shipped flights the prefixes' lengths below were chosen at


def prefix(log: Path, seconds: float) -> list:
    """The records of the first `seconds` of wall time at PREFIX_SPEEDUP, cut just after a sent setpoint
    (nothing pending). A flight recorded on a busier machine ran slower: its prefix is longer in wall time, so
    that it reaches as far into the flight."""
    records = list(records_of(log))
    end = records[0].t_us + int(seconds * 1e6 * PREFIX_SPEEDUP / sidecar(log).report.speedup)
    k = max(i for i, r in enumerate(records) if r.t_us <= end and is_sent_setpoint(r))
    return records[: k + 1]


def repack(rec, msg) -> tuple[int, bytes]:
    """A record with its message replaced, from the same sender."""
    mav = mavlink.MAVLink(None, srcSystem=rec.msg.get_srcSystem(), srcComponent=rec.msg.get_srcComponent())
    mav.seq = rec.msg.get_seq()
    return rec.t_us, bytes(msg.pack(mav))


def changed_mission(log: Path, tmp_path: Path, **changes) -> Path:
    """The log's own mission with some values replaced ("planner.repulsion_gain": 80, "altitude": 8)."""
    mission = json.loads(log.with_suffix(".json").read_text())["flight"]["mission"]
    for key, value in changes.items():
        *path, last = key.split("__")
        node = mission
        for part in path:
            node = node[part]
        node[last] = value
    out = tmp_path / "changed.json"
    out.write_text(json.dumps(mission))
    return out


def inputs(log: Path):
    """The machine's inputs in a log, fed as the fly shell's `_feed` does: written here from the journal's
    spec, independently of companion.replay, so the tests have a second route to every answer."""
    clock = VehicleClock(sidecar(log).flight.rate)
    for i, rec in enumerate(records_of(log)):
        if rec.link == 0:
            wall = rec.t_us * 1e-6
            clock.observe(wall, rec.msg)
            yield i, Frame(clock.now(wall), rec.msg)
        elif rec.link == 2 and isinstance(event := journal.decode(rec.msg), Event):
            yield i, event


def first_difference_tag(log: Path, changed: Path) -> int:
    """Where the flight's machine and one built from the changed mission, side by side on the log's inputs,
    first emit setpoints more than the tolerance apart (the input's time_boot_ms)."""
    options = sidecar(log).flight.machine_options()
    a = FlightMachine(parse_mission(sidecar(log).flight.mission), options)
    b = FlightMachine(parse_mission(json.loads(changed.read_text())), options)
    a.start(0.0), b.start(0.0)
    for _, event in inputs(log):
        sa = [o.setpoint for o in a.handle(event) if isinstance(o, SendSetpoint)]
        sb = [o.setpoint for o in b.handle(event) if isinstance(o, SendSetpoint)]
        for p, q in zip(sa, sb, strict=False):
            if max(abs(p.north_m - q.north_m), abs(p.east_m - q.east_m), abs(p.down_m - q.down_m),
                   abs(p.vn_m_s - q.vn_m_s), abs(p.ve_m_s - q.ve_m_s)) > TOLERANCE_M:
                return p.tag_ms
        if len(sa) != len(sb):
            return (sa or sb)[0].tag_ms
    raise AssertionError("the two machines never differ")


def first_repulsion_tag(log: Path, monkeypatch) -> int:
    """The input at which APF's repulsion first pushes (the first moment a gain can matter), found by watching
    the unmodified planner's repulsion term."""
    import companion.planner.strategy as strategy

    current, found = {"tag": None}, []
    on_position, repulsion = FlightMachine._on_position, strategy.repulsion

    def spy_position(self, msg, t_s):
        current["tag"] = int(msg.time_boot_ms)
        return on_position(self, msg, t_s)

    def spy_repulsion(*args):
        f = repulsion(*args)
        if not found and (f[0] != 0 or f[1] != 0):
            found.append(current["tag"])
        return f

    monkeypatch.setattr(FlightMachine, "_on_position", spy_position)
    monkeypatch.setattr(strategy, "repulsion", spy_repulsion)
    m = FlightMachine(parse_mission(sidecar(log).flight.mission), sidecar(log).flight.machine_options())
    m.start(0.0)
    for _, event in inputs(log):
        m.handle(event)
        if found:
            break
    monkeypatch.undo()
    assert found
    return found[0]


# ---------------------------------------------------------------------------------- the shipped logs


@pytest.mark.parametrize("log", SHIPPED, ids=lambda p: p.stem)
def test_the_check_re_runs_the_whole_shipped_flight_and_agrees(log: Path, shipped) -> None:
    check = shipped[log]["check"]
    assert check["ok"] and check["first_divergence"] is None and check["diverged"] == []
    records = records_of(log)
    sent = sum(1 for r in records if is_sent_setpoint(r))
    commands = sum(1 for r in records if r.link == 3 and r.msg.get_srcComponent() == COMPANION
                   and r.msg.get_type() == "COMMAND_LONG")
    runs = [journal.decode(r.msg) for r in records if r.link == 2 and r.msg.name == "run"]
    assert check["setpoints"] == {"checked": sent, "differing": 0} and sent > 500
    assert check["commands"] == {"sent": commands, "computed": commands} and commands >= 2
    # the whole flight: connect, arm (as often as it was refused), take off, land
    assert [r.action for r in runs][:1] == [Action.CONNECT] and Action.TAKEOFF in [r.action for r in runs]
    assert runs[-1].action is Action.LAND
    assert check["actions"] == {"run": len(runs), "computed": len(runs)}
    report = sidecar(log).report
    assert check["ending"]["rerun"] == check["ending"]["flight"] == {"ending": report.ending,
                                                                    "exit_code": report.exit_code}


@pytest.mark.parametrize("log", SHIPPED, ids=lambda p: p.stem)
def test_the_summary_rebuilds_the_flights_report(log: Path, shipped) -> None:
    s = shipped[log]
    report = sidecar(log).report
    assert s["damage"] == [] and s["report_differences"] == {}
    for key in REPORT_EXACT:
        assert s["report"][key] == getattr(report, key), key
    assert s["report"]["setpoint_rate_hz"] == pytest.approx(report.setpoint_rate_hz, rel=0.03)
    assert s["vehicle"]["autopilot"] == {"px4": "PX4", "ardupilot": "ArduPilot"}[report.autopilot]
    # flown in lockstep capped at 10x: the speed is what the vehicle's clock measured, as the report says
    assert s["mission"] == report.mission and s["speedup"] == pytest.approx(report.speedup, rel=0.02)
    assert 1.0 < s["speedup"] <= 10.5
    assert s["ending"] == {"phase": "finished", "reason": None, "vehicle": "landed and disarmed", "exit_code": 0}
    assert s["flight"]["waypoints_reached"] == s["flight"]["waypoints"] == 1 and not s["flight"]["collided"]
    assert len(s["flight"]["holds"]) == report.holds and s["dropped"] == report.dropped
    # the machine's phases, in vehicle time, from connecting to the disarm
    phases = [p["phase"] for p in s["phases"]]
    order = ["connecting", "wait-position", "arming", "taking-off", "climbing", "starting-offboard", "flying",
             "finishing", "landing", "finished"]
    assert [p for k, p in enumerate(phases) if p in order and p not in phases[:k]] == order
    assert phases[-1] == "finished"
    times = [p["t_s"] for p in s["phases"]]
    assert times == sorted(times) and times[-1] == pytest.approx(s["duration_s"] + s["t_first_s"], abs=1.0)
    sp = s["setpoints"]
    assert sp["rate_hz"] > 5 and 0 < sp["max_gap_s"] < 1.0 and sp["latency_ms"]["p50"] < sp["latency_ms"]["max"]


def test_the_summary_counts_what_pymavlink_reads(shipped) -> None:
    """Messages by direction (link 0 received, 2 journal, 3 sent) and type agree with pymavlink's reader."""
    seen: dict[tuple[str, str], int] = {}
    log = mavutil.mavlink_connection(str(TRAP))
    while (m := log.recv_match()) is not None:
        key = ({0: "received", 2: "journal", 3: "sent"}[m._link], m.get_type())
        seen[key] = seen.get(key, 0) + 1
    mine = {(d, k): v["count"] for d, kinds in shipped[TRAP]["messages"].items() for k, v in kinds.items()}
    assert mine == seen
    assert shipped[TRAP]["messages"]["received"]["LOCAL_POSITION_NED"]["rate_hz"] > 20


def test_modes_who_set_them_and_statustexts(shipped) -> None:
    *flown, disarming = shipped[PAPER]["mode_changes"]
    px4 = {m["to"]: m for m in flown}
    assert px4["TAKEOFF"]["by"].startswith("the companion (MAVSDK take-off, journal")
    assert px4["OFFBOARD"]["by"].startswith("the companion (DO_SET_MODE")
    assert px4["LAND"]["by"].startswith("the companion (MAVSDK land, journal")
    assert all(px4[k]["companion"] for k in ("TAKEOFF", "OFFBOARD", "LAND"))
    # PX4 goes back to the mode last chosen when it disarms (OFFBOARD), by itself
    assert disarming["to"] == "OFFBOARD" and disarming["by"] == "the vehicle itself, on disarming"
    assert not disarming["companion"]
    # PX4 refuses to arm until its estimator settles; the machine asked again (the journal shows each ARM)
    assert "Arming denied: system not ready (estimator settling)" in [t["text"] for t in shipped[PAPER]["statustexts"]]
    ardu = shipped[TRAP]
    assert ardu["vehicle"]["autopilot_id"] == 3
    assert [(m["to"], m["companion"]) for m in ardu["mode_changes"]] == [("GUIDED", True), ("LAND", True)]


def test_the_plain_summary_and_the_plot(shipped, capsys) -> None:
    print_summary(shipped[PAPER])
    out = capsys.readouterr().out
    for text in ("PX4 (autopilot 12)", "mission: paper-fig6", "phases: connecting 0.0", "mode changes:",
                 "by the companion (DO_SET_MODE", "waypoints 1/1", "min clearance", "holds 0", "dropped: none",
                 "ending: finished; vehicle: landed and disarmed; exit code 0", "longest gap", "statustexts:",
                 "journal: NAMED_VALUE_INT", "the flight's report: every figure reproduced"):
        assert text in out, text
    assert Path(shipped[PAPER]["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert b"<svg" in Path(shipped[TRAP]["plot"]).read_bytes()[:500]
    # the flight kept its 1.79 m; had it come within the 1.5 m the planner keeps (radius + margin), the line says so
    assert shipped[PAPER]["flight"]["keeps_m"] == 1.5 and "the planner keeps" not in out
    near = {**shipped[PAPER], "flight": {**shipped[PAPER]["flight"], "min_clearance_m": 0.53}}
    print_summary(near)
    assert "min clearance 0.53 m (inside the 1.50 m the planner keeps" in capsys.readouterr().out


def test_a_report_that_differs_is_named() -> None:
    report = sidecar(PAPER).report
    assert compare_reports(report, report) == {}
    other = report.model_copy(update={"astar_runs": report.astar_runs + 1, "ending": "failed",
                                      "max_setpoint_gap_s": report.max_setpoint_gap_s * 2 + 0.1,
                                      "setpoint_rate_hz": report.setpoint_rate_hz * 1.02})
    assert set(compare_reports(report, other)) == {"astar_runs", "ending", "max_setpoint_gap_s"}


def test_mavlogdump_reads_the_shipped_logs(tmp_path: Path) -> None:
    """pymavlink's own tool dumps every record, the journal's NAMED_VALUE_INTs included."""
    tool = Path(sys.executable).parent / "mavlogdump.py"
    logs = [write_log(tmp_path / log.name, prefix(log, 3.0)) for log in SHIPPED]  # every kind of record, fewer
    procs = {log: subprocess.Popen([sys.executable, str(tool), str(log)], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True) for log in logs}
    for log, proc in procs.items():
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        assert len(out.splitlines()) == sum(1 for _ in read_tlog(log))
        assert "NAMED_VALUE_INT {time_boot_ms : " in out and "name : tick" in out


# -------------------------------------------------------------------------------- --check regression


@pytest.mark.parametrize("gain", [{"planner__repulsion_gain": 80.0}, {"planner__attraction_gain": 3.0}],
                         ids=lambda g: next(iter(g)))
def test_a_changed_gain_is_caught_at_the_first_input_it_matters(gain: dict, tmp_path: Path, monkeypatch,
                                                                capsys) -> None:
    # the concave trap's flight: in paper-fig6's the gains change no setpoint at all, since the APF steps that
    # repulsion bent before the box are the ones the A* leg starts back from (hybrid.py, switch_room_m)
    flown = DATA / "concave-trap-ardupilot.tlog"
    changed = changed_mission(flown, tmp_path, **gain)
    pushed = first_repulsion_tag(flown, monkeypatch)
    differ = first_difference_tag(flown, changed)
    sent_tags = [int(r.msg.time_boot_ms) for r in records_of(flown) if is_sent_setpoint(r)]
    expected = next(tag for tag in sent_tags if tag >= differ)  # the first setpoint sent from there on
    log = write_log(tmp_path / flown.name, list(records_of(flown)), src=flown)
    assert main(["replay", str(log), "--check"]) == 0
    code, doc = run_json(log, "--check", "--mission", changed)
    assert code == 1 and not doc["check"]["ok"] and doc["check"]["diverged"] == ["setpoint"]
    div = doc["check"]["first_divergence"]
    assert div["kind"] == "setpoint" and div["sent"]["time_boot_ms"] == expected == div["input"]["time_boot_ms"]
    # APF steps along the normalised resultant, so neither gain matters before repulsion first pushes
    assert pushed <= div["sent"]["time_boot_ms"]
    assert div["computed"]["mode"] in ("APF", "A*") and not div["after_damage"]  # the mode at the reference
    assert max(abs(div["computed"][k] - div["sent"][k])
               for k in ("north_m", "east_m", "down_m", "vn_m_s", "ve_m_s")) > TOLERANCE_M
    # nothing else the machine decided changed: the same commands, actions and ending
    assert doc["check"]["commands"]["sent"] == doc["check"]["commands"]["computed"]
    if "repulsion" in next(iter(gain)):
        capsys.readouterr()
        assert main(["replay", str(log), "--check", "--mission", str(changed)]) == 1
        out = capsys.readouterr().out
        assert out.startswith(f"FAIL {log}") and f"time_boot_ms {expected}" in out
        assert "(setpoint sent)" in out and "; sent (" in out and ", computed (" in out


def test_a_changed_altitude_changes_every_setpoints_down(tmp_path: Path) -> None:
    """A decision of the machine outside the planner: the altitude it climbs to and holds in offboard."""
    log = write_log(tmp_path / "p.tlog", prefix(PAPER, 4.0), src=PAPER)
    changed = changed_mission(PAPER, tmp_path, altitude=8.0)
    first_sent = next(r for r in read_tlog(log) if is_sent_setpoint(r))
    code, doc = run_json(log, "--check", "--mission", changed)
    check = doc["check"]
    assert code == 1 and check["setpoints"]["differing"] == check["setpoints"]["checked"]
    div = check["first_divergence"]
    assert div["kind"] == "setpoint" and div["sent"]["time_boot_ms"] == first_sent.msg.time_boot_ms
    assert div["computed"]["down_m"] - div["sent"]["down_m"] == pytest.approx(2.0, abs=TOLERANCE_M)
    assert div["computed"]["mode"] == "READY"  # the setpoints before the switch to offboard
    assert main(["replay", str(log), "--check"]) == 0  # the unchanged mission agrees on the same prefix


def test_a_tampered_command_action_or_ending_is_caught(tmp_path: Path) -> None:
    records = prefix(PAPER, 4.0)
    # (b) the DO_SET_MODE the companion sent, with another mode in it
    k = next(i for i, r in enumerate(records) if r.link == 3 and r.msg.get_srcComponent() == COMPANION
             and r.msg.get_type() == "COMMAND_LONG" and r.msg.command == mavlink.MAV_CMD_DO_SET_MODE)
    m = records[k].msg
    cmd = mavlink.MAVLink_command_long_message(m.target_system, m.target_component, m.command, 0, m.param1, 4.0,
                                               m.param3, m.param4, m.param5, m.param6, m.param7)
    log = write_log(tmp_path / "cmd.tlog", [*records[:k], repack(records[k], cmd), *records[k + 1:]], src=PAPER)
    code, doc = run_json(log, "--check")
    div = doc["check"]["first_divergence"]
    assert code == 1 and div["kind"] == "command" and div["record"] == k
    assert div["sent"]["params"][1] == 4.0 and div["computed"]["params"][1] == 6.0  # PX4's OFFBOARD
    assert div["computed"]["name"] == "DO_SET_MODE"
    # (c) the journal says the shell ran a landing where the machine asked for the take-off
    k = next(i for i, r in enumerate(records) if r.link == 2 and journal.decode(r.msg) == journal.Run(Action.TAKEOFF))
    land = journal.encode(journal.Run(Action.LAND), records[k].msg.time_boot_ms / 1e3)
    log = write_log(tmp_path / "run.tlog", [*records[:k], repack(records[k], land), *records[k + 1:]], src=PAPER)
    code, doc = run_json(log, "--check")
    div = doc["check"]["first_divergence"]
    assert code == 1 and div["kind"] == "action" and div["record"] == k
    assert (div["sent"], div["computed"]) == ({"action": "LAND"}, {"action": "TAKEOFF"})
    # (d) a report whose ending the log does not lead to: the log stops mid-flight, the report says finished
    log = write_log(tmp_path / "end.tlog", records, src=PAPER, report=True)
    code, doc = run_json(log, "--check")
    check = doc["check"]
    assert code == 1 and check["diverged"] == ["ending"] and check["setpoints"]["differing"] == 0
    assert check["ending"]["flight"] == {"ending": "finished", "exit_code": 0}
    assert check["ending"]["rerun"] == {"ending": "failed", "exit_code": 1}


def test_a_log_without_a_journal_cannot_be_checked_and_says_why(tmp_path: Path, capsys) -> None:
    """A log from before the flight machine: no journal records, so no re-run (and no guessing)."""
    log = write_log(tmp_path / "old.tlog", [r for r in prefix(PAPER, 4.0) if r.link != 2], src=PAPER)
    assert main(["replay", str(log), "--check"]) == 1
    out = capsys.readouterr().out
    assert out.startswith(f"FAIL {log}: cannot be re-run: the log has no journal records")
    code, doc = run_json(log, "--check")
    assert code == 1 and not doc["check"]["ok"] and "no journal records" in doc["check"]["reason"]
    code, doc = run_json(log)  # the summary still reads what the log holds
    assert code == 0 and not doc["rerun"] and doc["phases"] == [] and doc["vehicle"]["autopilot"] == "PX4"
    assert any("no journal records" in n for n in doc["notes"]) and doc["setpoints"]["sent"] > 0
    assert [m["to"] for m in doc["mode_changes"]][:2] == ["TAKEOFF", "OFFBOARD"]
    assert main(["replay", str(log), "--plot", str(tmp_path / "x.png")]) == 2
    assert "--plot needs the flight re-run" in capsys.readouterr().err


def test_a_foreign_mode_change_is_someone_elses(tmp_path: Path) -> None:
    """A heartbeat in LOITER while the companion flies: the machine hands over; the summary says who."""
    records = prefix(PAPER, 3.0)
    # 2 s of setpoints (30 Hz) before the cut: a 1 Hz heartbeat lies among them
    flying = [i for i, r in enumerate(records) if is_sent_setpoint(r)][-60]
    k = next(i for i in range(flying, len(records)) if records[i].link == 0
             and records[i].msg.get_type() == "HEARTBEAT" and records[i].msg.get_srcComponent() == 1)
    hb = records[k].msg
    loiter = mavlink.MAVLink_heartbeat_message(hb.type, hb.autopilot, hb.base_mode, (4 << 16) | (3 << 24),
                                               hb.system_status, hb.mavlink_version)
    log = write_log(tmp_path / "gcs.tlog", [*records[:k], repack(records[k], loiter), *records[k + 1:]], src=PAPER)
    code, doc = run_json(log)
    change = next(c for c in doc["mode_changes"] if c["to"] == "LOITER")
    assert code == 0 and not change["companion"]
    assert change["by"].startswith("someone else: a pilot, a ground station or a failsafe")
    assert doc["ending"]["phase"] == "handed-over" and "LOITER" in doc["ending"]["reason"]


def test_a_vehicles_escape_sequences_never_reach_the_terminal(tmp_path: Path, capsys) -> None:
    """STATUSTEXTs are the vehicle's words, printed by `companion replay`: a hostile one (whole, or in MAVLink 2
    chunks) shows as text with its control characters blanked, never as an escape the terminal obeys."""
    records = prefix(PAPER, 3.0)
    k = next(i for i, r in enumerate(records) if r.link == 0 and r.msg.get_type() == "HEARTBEAT"
             and r.msg.get_srcComponent() == 1)
    hostile = b"\x1b[2J\x1b]0;owned\x07\rmotor \x1b[31mfailure"
    first = b"chunked \x1b[31m" + b"x" * 30 + b"\r\x1b[0m!!"  # a full 50-character chunk, then the last one
    texts = [mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_CRITICAL, hostile, 0, 0),
             mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, first, 7, 0),
             mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING, b"end \x1b[1A", 7, 1)]
    log = write_log(tmp_path / "hostile.tlog", [*records[:k + 1], *(repack(records[k], t) for t in texts),
                                                 *records[k + 1:]], src=PAPER)
    assert main(["replay", str(log)]) == 0
    out = capsys.readouterr().out
    assert "statustexts:" in out and not any(c in out for c in "\x1b\x07\r")
    assert " [2J ]0;owned  motor  [31mfailure" in out
    assert "chunked  [31m" + "x" * 30 + "  [0m!!end  [1A" in out
    code, doc = run_json(log)
    assert code == 0 and all(t["text"].isprintable() for t in doc["statustexts"])


def test_another_systems_clock_does_not_end_the_flight(tmp_path: Path, capsys) -> None:
    """One unsigned ATTITUDE from system 2 (1.0 s since its boot, while the vehicle is far past it) in the middle
    of the flight: the companion times only the vehicle it flies, so the re-run still agrees with every setpoint
    the flight sent (a clock that jumped would have ended it LINK-LOST)."""
    records = prefix(PAPER, 3.0)
    k = [i for i, r in enumerate(records) if is_sent_setpoint(r)][-60]  # 2 s of setpoints before the cut
    stranger = mavlink.MAVLink(None, srcSystem=2, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
    foreign = bytes(mavlink.MAVLink_attitude_message(1_000, 0, 0, 0, 0, 0, 0).pack(stranger))
    log = write_log(tmp_path / "two.tlog", [*records[:k], (records[k].t_us & ~3, foreign), *records[k:]], src=PAPER)
    code, doc = run_json(log, "--check")
    assert code == 0 and doc["check"]["ok"], doc["check"]
    assert "link-lost" not in [p["phase"] for p in doc["phases"]]


def test_a_folder_of_flights(tmp_path: Path, capsys) -> None:
    for log in SHIPPED:
        write_log(tmp_path / log.name, prefix(log, 3.0), src=log)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "junk.tlog").write_bytes(b"not a flight log at all" * 10)
    assert main(["replay", str(tmp_path), "--check"]) == 0  # one unusable log among good ones: still usable
    captured = capsys.readouterr()
    assert captured.out.count("PASS") == 2 and "junk.tlog: not a .tlog" in captured.err
    code, doc = run_json(tmp_path, "--check")
    by_name = {Path(d["log"]).name: d for d in doc["logs"]}
    assert code == 0 and by_name[PAPER.name]["check"]["ok"] and by_name[TRAP.name]["check"]["ok"]
    assert by_name["junk.tlog"]["usable"] is False and "not a .tlog" in by_name["junk.tlog"]["error"]
    changed = changed_mission(PAPER, tmp_path, altitude=8.0)
    assert main(["replay", str(tmp_path / PAPER.name), str(tmp_path / TRAP.name), "--check", "--mission",
                 str(changed)]) == 1  # a divergence in any log of the lot is what --check reports


def test_without_a_mission(tmp_path: Path, capsys) -> None:
    log = write_log(tmp_path / "bare.tlog", prefix(PAPER, 3.0))
    code, s = run_json(log)
    assert code == 0 and s["mission"] is None and any("no mission" in n for n in s["notes"])
    # the shipped flight ran in lockstep capped at 10x: the clock's own estimate, somewhat under 10x
    estimated = re.search(r"estimated ([\d.]+)x", s["clock"])
    assert estimated and 1 < float(estimated[1]) <= 10
    assert s["vehicle"]["autopilot"] == "PX4" and s["setpoints"]["sent"] > 0
    assert main(["replay", str(log), "--check"]) == 2
    assert "--check needs the mission" in capsys.readouterr().err
    # a mission given by hand re-runs it, with the machine's default options and the rate read off the clock
    assert main(["replay", str(log), "--check", "--mission", str(ROOT / "missions" / "paper-fig6.json")]) == 0


def with_nan_position(records, after: int, answered: bool = False) -> tuple[list, int]:
    """The records with the first LOCAL_POSITION_NED after index `after` rewritten with x = NaN (with
    `answered`, the first one a sent setpoint answers: the shell sends the newest setpoint of a batch only)."""
    sent = {int(r.msg.time_boot_ms) for r in records if is_sent_setpoint(r)}
    k = next(i for i, r in enumerate(records) if i > after and r.link == 0 and r.msg.get_type() == "LOCAL_POSITION_NED"
             and (not answered or int(r.msg.time_boot_ms) in sent))
    p = records[k].msg
    nan = mavlink.MAVLink_local_position_ned_message(p.time_boot_ms, float("nan"), p.y, p.z, p.vx, p.vy, p.vz)
    return [*records[:k], repack(records[k], nan), *records[k + 1:]], k


def test_json_never_carries_nan(tmp_path: Path) -> None:
    """A NaN position (a vehicle before its fix) is dropped by the machine, counted, and never printed."""
    records = prefix(PAPER, 3.0)
    # on the ground, while PX4 refuses to arm: dropping it changes nothing the companion did
    arming = next(i for i, r in enumerate(records) if r.link == 2 and journal.decode(r.msg) == journal.Run(Action.ARM))
    log = write_log(tmp_path / "ground.tlog", with_nan_position(records, arming)[0], src=PAPER)
    code, doc = run_json(log, "--check")  # parse_constant refuses NaN and Infinity
    assert code == 0 and doc["dropped"] == {"LOCAL_POSITION_NED": 1}
    # in flight: the setpoint sent for it has no computed counterpart, and the input is printed as null
    flying = [i for i, r in enumerate(records) if is_sent_setpoint(r)][-50]
    changed, k = with_nan_position(records, flying, answered=True)
    log = write_log(tmp_path / "air.tlog", changed, src=PAPER)
    code, doc = run_json(log, "--check")
    div = doc["check"]["first_divergence"]
    assert code == 1 and div["input"]["x"] is None and div["input"]["record"] == k and div["computed"] is None


# ------------------------------------------------------------------------------------------ damage


def record_offsets(records) -> list[int]:
    offsets, at = [], 0
    for rec in records:
        offsets.append(at)
        at += 8 + len(rec.frame)
    return offsets


def test_a_log_cut_mid_frame(tmp_path: Path, capsys) -> None:
    records = records_of(PAPER)
    offsets = record_offsets(records)
    log = tmp_path / PAPER.name
    shutil.copy(PAPER.with_suffix(".json"), log.with_suffix(".json"))  # the report of the whole flight
    log.write_bytes(PAPER.read_bytes()[: offsets[5000] + 20])  # inside record 5000: a killed writer
    assert main(["replay", str(log), "--check"]) == 0  # what is there agrees; the ending is not in it
    out = capsys.readouterr().out
    assert f"at offset {offsets[5000]} (truncated), after record 5000" in out and "the log is cut short" in out
    code, s = run_json(log, "--check")
    assert code == 0 and s["records"] == 5000 and "truncated" in s["damage"][0]
    assert s["check"]["ending"]["note"].startswith("the log is cut short")


def test_garbage_between_records(tmp_path: Path, capsys) -> None:
    records = prefix(PAPER, 3.0)
    log = write_log(tmp_path / "g.tlog", records, src=PAPER)
    at = record_offsets(records)[1500]
    data = log.read_bytes()
    junk = bytes(range(256)) * 3  # magic bytes and all: the reader must resync past it
    log.write_bytes(data[:at] + junk + data[at:])
    assert main(["replay", str(log), "--check"]) == 0  # no record was lost, so the check still passes
    damage = f"skipped {len(junk)} bytes at offset {at} (garbage), after record 1500"
    assert damage in capsys.readouterr().out
    assert main(["replay", str(log)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{log}: {len(records)} records in {len(data) + len(junk)} bytes, {damage}")
    assert "phases: connecting 0.0" in out and "mode changes:" in out
    assert "ending: none in the log: it stops while flying" in out


def test_a_lost_input_is_reported_as_damage(tmp_path: Path, capsys) -> None:
    """Overwrite one position the companion answered in flight: the divergence says the log is damaged."""
    records = prefix(PAPER, 3.0)
    tags = {int(r.msg.time_boot_ms) for r in records if is_sent_setpoint(r)}
    k = next(i for i, r in enumerate(records) if i > len(records) // 2 and r.link == 0
             and r.msg.get_type() == "LOCAL_POSITION_NED" and r.msg.time_boot_ms in tags)
    log = write_log(tmp_path / "lost.tlog", records, src=PAPER)
    data, at = bytearray(log.read_bytes()), record_offsets(records)[k]
    data[at + 8: at + 8 + len(records[k].frame)] = b"\x00" * len(records[k].frame)
    log.write_bytes(bytes(data))
    code, doc = run_json(log, "--check")
    assert code == 1 and doc["check"]["first_divergence"]["after_damage"]
    assert main(["replay", str(log), "--check"]) == 1
    assert "the log is damaged before this point" in capsys.readouterr().out


@pytest.mark.parametrize("content, why", [(b"", "empty file"), (b"hello, this is not a log\n" * 40, "not a .tlog"),
                                          (bytes(range(256)) * 64, "not a .tlog")], ids=["empty", "text", "binary"])
def test_nothing_usable_exits_2(content: bytes, why: str, tmp_path: Path, capsys) -> None:
    log = tmp_path / "x.tlog"
    log.write_bytes(content)
    for extra in ([], ["--check"], ["--json"]):
        assert main(["replay", str(log), *extra]) == 2
        captured = capsys.readouterr()
        assert why in captured.err and "Traceback" not in captured.err


def test_missing_file_folder_and_bad_arguments(tmp_path: Path, capsys) -> None:
    assert main(["replay", str(tmp_path / "none.tlog")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["replay", str(tmp_path)]) == 2
    assert "no .tlog files" in capsys.readouterr().err
    # refused before any log is read, in one line each
    for args, text in [(["--out", "tcp:127.0.0.1:5760"], "--out: bad MAVLink URL"),
                       (["--out", "udpout:127.0.0.1:14550", "--speedup", "0"], "--speedup 0"),
                       (["--out", "udpout:127.0.0.1:14550", "--rate", "0"], "--speedup 0"),  # its old name
                       (["--view", "0", "--speed", "-1"], "--speedup -1"),  # --view's old name for it
                       (["--plot", str(tmp_path / "p.txt")], "--plot"),
                       ([str(TRAP), "--plot", str(tmp_path / "f" / "p.png")], "exactly one log"),
                       (["--mission", str(tmp_path / "none.json")], "none.json")]:
        started = time.perf_counter()
        assert main(["replay", str(PAPER), *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("companion: error: ") and text in err and err.count("\n") == 1, err
        assert time.perf_counter() - started < 1.0  # before the work, not after it
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro" / "p.png").mkdir()  # a folder where the file should go
    assert main(["replay", str(PAPER), "--plot", str(tmp_path / "ro" / "p.png")]) == 2
    assert "cannot write there" in capsys.readouterr().err


# -------------------------------------------------------------------------------------------- --out


def test_out_streams_the_vehicle_frames_in_order_and_at_pace(tmp_path: Path, capsys) -> None:
    """A listener gets the vehicle's frames in log order, at their due times: median lateness under 50 ms,
    95 % under 250 ms.

    Due time = (its log time - the first frame's) / rate after the first frame arrived. The tolerance is
    generous on purpose (a shared machine can stall a process for a moment; a stall delays the frames
    behind it, it does not reorder them), and a steady drift would still show in the span check.
    """
    rate = 4.0
    log = write_log(tmp_path / TRAP.name, prefix(TRAP, 4.0), src=TRAP)  # 1 s of streaming at 4x
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    # the listener only stamps datagrams as they arrive (decoding every frame in the receiving thread
    # would measure the listener's speed, not the sender's pace); pymavlink decodes after
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    listener.bind(("127.0.0.1", port))
    listener.settimeout(0.2)
    arrivals: list[tuple[float, bytes]] = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            try:
                data = listener.recv(65536)
            except TimeoutError:
                continue
            arrivals.append((time.perf_counter(), data))

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    try:
        assert main(["replay", str(log), "--out", f"udpout:127.0.0.1:{port}", "--speedup", str(rate)]) == 0
        time.sleep(0.3)
    finally:
        stop.set()
        thread.join(2)
        listener.close()
    assert "streamed" in capsys.readouterr().out
    codec = mavutil.mavlink.MAVLink(None)
    got = []
    for t, data in arrivals:
        for m in codec.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                got.append((t, bytes(m.get_msgbuf())))
    sent = [r for r in read_tlog(log) if r.link == 0]  # only the vehicle's frames go out: no journal, no setpoint
    frames = [r.frame for r in sent]
    assert len(got) >= 0.99 * len(frames)  # loopback UDP: nothing should be lost, allow a stray drop
    it = iter(range(len(frames)))
    index = [next(i for i in it if frames[i] == frame) for _, frame in got]  # in order: a subsequence
    t_first = got[0][0] - (sent[index[0]].t_us - sent[0].t_us) * 1e-6 / rate
    late = sorted(abs(t - t_first - (sent[i].t_us - sent[0].t_us) * 1e-6 / rate)
                  for (t, _), i in zip(got, index, strict=True))
    assert late[len(late) // 2] < 0.05 and late[int(0.95 * (len(late) - 1))] < 0.25
    span = (sent[-1].t_us - sent[0].t_us) * 1e-6 / rate
    assert got[-1][0] - got[0][0] == pytest.approx(span, rel=0.05)


def test_stream_paces_by_the_log_clock(monkeypatch) -> None:
    """The pacing logic itself, on a fake clock: each vehicle frame is sent at (its time - first) / rate."""
    records = load_log(PAPER).records[:400]
    now = [0.0]
    sends: list[float] = []

    class Sock:
        def __init__(self, *a) -> None: ...
        def __enter__(self): return self
        def __exit__(self, *a) -> None: ...
        def sendto(self, data, addr) -> None: sends.append(now[0])

    def sleep(s: float) -> None:
        now[0] += s

    monkeypatch.setattr(replay_stream.socket, "socket", Sock)
    n, took = replay_stream.stream(records, "127.0.0.1", 9, 4.0, clock=lambda: now[0], sleep=sleep)
    vehicle = [r for r in records if r.link == 0]
    assert n == len(vehicle) == len(sends) < len(records)  # the journal and the companion's frames stay home
    assert sends == pytest.approx([(r.t_us - vehicle[0].t_us) * 1e-6 / 4.0 for r in vehicle], abs=1e-9)


def test_the_flight_report_model_reads_the_shipped_sidecars() -> None:
    for log in SHIPPED:
        assert isinstance(sidecar(log).report, FlightReport)


def test_a_log_recorded_before_the_memory_could_forget_re_runs_without_forgetting(tmp_path):
    # a sidecar holds every field of the mission; one without planner.forget was flown by a memory that never
    # cleared a cell, and is re-run so (the shipped logs were flown forgetting)
    from companion.replay.load import make_setup

    assert make_setup(load_log(PAPER), None, None).mission.planner.forget is True
    doc = json.loads(PAPER.with_suffix(".json").read_text())
    del doc["flight"]["mission"]["planner"]["forget"]
    old = tmp_path / PAPER.name
    shutil.copy(PAPER, old)
    old.with_suffix(".json").write_text(json.dumps(doc))
    assert make_setup(load_log(old), None, None).mission.planner.forget is False
