"""Reading flight logs for replay: the records, what was damaged, folders of logs, and the sidecar.

    LOG.tlog  --> LoadedLog: every record the reader found, in file order, and each gap it skipped
    LOG.json  --> Setup: the mission (or --mission), the machine's options and the clock's speedup, and
                  the flight's own report, so the re-run is built exactly as the flight was

Nothing here runs the flight logic: `rerun.py` does.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from companion.flight.guard import MissionStep
from companion.flight.offboard import mavlink
from companion.flight.report import FlightReport, Sidecar
from companion.flight.vocabulary import MachineOptions
from companion.link.ids import COMPANION_COMPONENT, LINK_SENT
from companion.link.tlog import Skip, TlogRecord, read_tlog
from companion.world.mission import Mission, MissionError, parse_mission


@dataclass
class LoadedLog:
    """Every record of one .tlog, and where the reader skipped bytes (with how many records came before)."""

    path: Path
    size: int
    records: list[TlogRecord]
    skipped: list[tuple[Skip, int]]  # (the gap, the number of records before it)

    def __repr__(self) -> str:
        """Two lines: the file, its size, and the records and gaps by count (a flight holds thousands)."""
        wall = (self.records[-1].t_us - self.records[0].t_us) * 1e-6 if self.records else 0.0
        return (f"LoadedLog(path={str(self.path)!r},\n          size={self.size}, records=<{len(self.records)} over "
                f"{wall:.1f} s of wall time>, skipped=<{len(self.skipped)} gaps>)")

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

    @property
    def cut_short(self) -> bool:
        """The log ends inside a record (a killed writer, a copy taken mid-flight): its tail is missing."""
        return bool(self.skipped) and self.skipped[-1][1] == len(self.records) and \
            self.skipped[-1][0].reason == "truncated"


def load_log(path: str | Path) -> LoadedLog:
    """Read a whole log; raises TlogError only if the file cannot be read at all."""
    path = Path(path)  # the sidecar LOG.json is found beside it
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


def expand(paths: list[str]) -> tuple[list[Path], list[str]]:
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


@dataclass
class Setup:
    """How the flight's machine was built, so the replay builds the same one; and the flight's own report."""

    mission: Mission | None
    mission_from: str | None
    options: MachineOptions
    speedup: float | None  # the vehicle clock's given speedup (the built-in sim's); None: measured
    speedup_from: str
    mission_file: str | None = None
    report: FlightReport | None = None
    sidecar: bool = False  # a readable sidecar gave the options and the speedup
    lockstep: bool = False  # the built-in sim waited for each answer: its speedup is measured (1x, its guard, given)
    notes: list[str] = field(default_factory=list)
    guarded: list[MissionStep] | None = None  # a --guard flight's: the vehicle's mission as the guard read it

    def __repr__(self) -> str:
        """A few lines: where the mission and the clock's speedup came from; the mission and report by name."""
        mission = None if self.mission is None else self.mission.name
        report = None if self.report is None else f"<{self.report.ending}, exit {self.report.exit_code}>"
        return (f"Setup(mission={mission!r}, mission_from={self.mission_from!r}, mission_file={self.mission_file!r},\n"
                f"      speedup={self.speedup!r}, speedup_from={self.speedup_from!r},\n"
                f"      sidecar={self.sidecar}, lockstep={self.lockstep}, report={report}, notes=<{len(self.notes)}>)")


def read_sidecar(log_path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """The sidecar `<log>.json` as a dict with a "flight" object, or None and why it was ignored."""
    meta = log_path.with_suffix(".json")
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
    """The mission (--mission, else the sidecar's), the machine's options and the clock's speedup."""
    doc, problem = read_sidecar(log.path)
    notes = [problem] if problem else []
    meta = log.path.with_suffix(".json").name
    sidecar = None
    if doc is not None:
        try:
            sidecar = Sidecar.model_validate(doc)
        except ValidationError as err:
            notes.append(f"{meta} is not this companion's sidecar ({_first_error(err)}): written by an older "
                         "companion fly? Its options and clock rate are not used")
    mission, mission_from = mission_arg, mission_arg_from
    raw_mission = sidecar.flight.mission if sidecar else (doc or {}).get("flight", {}).get("mission")
    if mission is None and isinstance(raw_mission, dict):
        planner = raw_mission.get("planner")
        if isinstance(planner, dict) and "algorithm" in planner and "forget" not in planner:
            # a sidecar holds every field of the mission: without `forget` it was flown before the obstacle
            # memory could forget, and re-runs as it flew
            raw_mission = {**raw_mission, "planner": {**planner, "forget": False}}
        try:
            mission = parse_mission(raw_mission, source=str(log.path.with_suffix(".json")))
            mission_from = f"sidecar {meta}"
        except MissionError as err:
            notes.append(f"the sidecar's mission is invalid ({err}); pass --mission")
    if mission is None:
        notes.append("no mission (no sidecar LOG.json, and no --mission): the flight logic cannot be re-run, so "
                     "phases, obstacles, clearance, waypoints and the check are left out")
    if sidecar is not None:
        options = sidecar.flight.machine_options()
        speedup = sidecar.flight.rate  # the sidecar's key
        lockstep = sidecar.flight.lockstep
        speedup_from = ("measured: the built-in sim in lockstep; 1x between frames, as in flight" if lockstep
                     else "given in the sidecar: the built-in sim's speedup" if speedup is not None
                     else "measured from the vehicle's clock, as in flight")
        report = sidecar.report
        mission_file = sidecar.flight.mission_file
    else:
        options, report, mission_file = MachineOptions(lockstep=_answered_the_take_off(log.records)), None, None
        speedup, speedup_from = _estimate_speedup(log.records)
        if mission is not None:
            notes.append("no usable sidecar: the machine's options are the defaults and the clock's rate is "
                         f"{speedup_from}; a re-run may differ where the flight's were not")
        if doc is not None and isinstance(doc.get("report"), dict):
            try:
                report = FlightReport.model_validate(doc["report"])
            except ValidationError:
                notes.append(f"the report in {meta} is in an older format: it is not compared")
    return Setup(mission, mission_from, options, speedup, speedup_from, mission_file=mission_file, report=report,
                 sidecar=sidecar is not None, lockstep=sidecar is not None and sidecar.flight.lockstep, notes=notes,
                 guarded=sidecar.flight.guarded_steps() if sidecar is not None else None)


def _answered_the_take_off(records: list[TlogRecord]) -> bool:
    """Without a sidecar: was the flight in lockstep? Only then did the companion answer a position before it asked
    for the take-off (frames.py: it asks once it has answered one), so a setpoint it sent precedes the TAKEOFF."""
    for r in records:
        if r.link != LINK_SENT:
            continue
        if r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and r.msg.get_srcComponent() == COMPANION_COMPONENT:
            return True
        if r.msg.get_type() == "COMMAND_LONG" and r.msg.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return False
    return False


def _estimate_speedup(records: list[TlogRecord]) -> tuple[float | None, str]:
    """Without a sidecar: the rate of LOCAL_POSITION_NED's clock against the log's, as a sim's speedup (a whole
    number when it is within 5 % of one: a sim that falls behind slips below its speedup, never above), or
    None near 1x (a real vehicle, whose clock the flight measured as this replay does)."""
    pos = [(r.t_us, r.msg.time_boot_ms) for r in records if r.link == 0 and r.msg.get_type() == "LOCAL_POSITION_NED"]
    if len(pos) < 2 or pos[-1][0] <= pos[0][0]:
        return None, "measured (no sidecar)"
    ratio = (pos[-1][1] - pos[0][1]) * 1e3 / (pos[-1][0] - pos[0][0])
    whole = round(ratio)
    rounded = float(whole) if whole >= 1 and abs(ratio - whole) <= 0.05 * whole else float(f"{ratio:.2g}")
    if rounded <= 1.0:
        return None, "measured from the vehicle's clock (no sidecar; about 1x)"
    return rounded, f"estimated {rounded:g}x from the vehicle's clock (no sidecar)"


def _first_error(err: Exception) -> str:
    errors = getattr(err, "errors", lambda: [])()
    if not errors:
        return str(err).splitlines()[0]
    e = errors[0]
    return f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
