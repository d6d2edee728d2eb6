"""What a command puts out: the files named on its command line, and how much of a flight it prints.

Output files (--plot, --out, --truth, ...) are checked before the work runs.

A command checks every output it was given first, so a bad path fails in a second with one line naming
the flag, instead of with a traceback after the flight or the plan. The check writes nothing that stays:

    if args.plot and (problem := check_writable("--plot", args.plot, PLOT_SUFFIXES)):
        return bad_input(problem)  # companion/commands/options.py: one line, ExitCode.BAD_INPUT

A path whose folder does not exist yet passes when that folder can be created: the writer must then
create it (`Path(path).parent.mkdir(parents=True, exist_ok=True)`, as `companion.plot.save` does).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import tempfile
from collections.abc import Iterable
from enum import IntEnum
from pathlib import Path

from companion.world.mission import Faults, LinkFaults

PLOT_SUFFIXES = (".png", ".svg", ".pdf")  # what the --plot figures are written as (matplotlib, by suffix)


class Verbosity(IntEnum):
    """How much a command prints (-q, the default, -v), as common command-line tools do."""

    QUIET = 0  # -q: the summary (and errors) only
    NORMAL = 1  # what a pilot needs: phases, obstacle events that change the plan, warnings, the summary
    VERBOSE = 2  # -v: the planner's reasoning too (every A* run, every cut-back, every mode the vehicle reports)


# The flight's lines only -v prints, by the start of their text (the flight machine and the planner say them as
# text; the planner's may come stamped "t=12.34s "). They are the planner's reasoning: each replan and its cause,
# and the vehicle's modes, which follow the phases the default lines already name. What changes the plan (an
# obstacle ahead, APF again past it, no path), a warning, a fault and an ending are printed by default.
REASONING_PREFIXES = (
    "A* run ",  # "A* run 7: path blocked by a new reading, from ... to ..."
    "D* Lite run ",
    "A* to local goal ",  # follows "obstacle within one step ahead at ...", which says the same
    "A* from ",  # "A* from 3 m back along the path, at ...: turning there": the same switch, where it turns
    "a new reading blocks the path ahead: cut back to ",
    "no path from the reference ",  # "...: planning from the vehicle" (the next run says where to)
    "waypoint reached: APF again",  # stamped t=0.00s; the arrival line precedes it
    "vehicle mode ",  # "vehicle mode TAKEOFF": the phase lines say it ("taking off to 10 m ...")
)
_PLANNER_STAMP = re.compile(r"^t=\d+(\.\d+)?s ")  # the planner's own time stamp, in older texts
# the planner's arrival: "waypoint 2/2 reached at (x, y)"; at the mission's last waypoint the flight machine says
# "last waypoint reached at ..." too, and with --on-finish return the planner counts the start as one more
_PLANNER_ARRIVAL = re.compile(r"^waypoint (\d+)/\d+ reached at ")


def write_text_whole(path: Path, text: str) -> None:
    """Write `path` so that a reader, or a kill at any moment, finds the old file or the new one, never half of
    one: a sibling temporary file, flushed, then renamed over it (rename is atomic within a folder). What is not
    a regular file (/dev/stdout, a pipe) is written as it is: nothing may be renamed over it."""
    if path.is_symlink() or (path.exists() and not path.is_file()):
        path.write_text(text, encoding="utf-8")
        return
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def clearance_text(clearance_m: float | None, keep_m: float | None = None) -> str:
    """The least clearance as a summary line says it: none known, no obstacle ever in range (an infinite
    clearance), or metres; with keep_m (the centre-to-obstacle distance the planner keeps: the vehicle's radius
    and the safety margin, Mission.inflation_m) a clearance under it says so, for a near miss is not a success
    to read past."""
    if clearance_m is None:
        return "n/a"
    if not math.isfinite(clearance_m):
        return "none (no obstacle on the way)"
    if keep_m is not None and clearance_m < keep_m:
        return f"{clearance_m:.2f} m (inside the {keep_m:.2f} m the planner keeps: radius and safety margin)"
    return f"{clearance_m:.2f} m"


def without_stamp(text: str) -> str:
    """A flight line without the "t=12.34s " stamp that planner events carried in logs recorded before events
    became (t_s, text): replay prints those logs' events under their own time."""
    return _PLANNER_STAMP.sub("", text)


def verbosity_of(text: str, waypoints: int, on_finish: str = "land") -> Verbosity:
    """The least verbosity that prints this line of a flight of `waypoints` mission waypoints: NORMAL, or VERBOSE
    for the planner's reasoning and for an arrival told twice. Each arrival is printed once: the planner's
    "waypoint k/n reached" for all but the last, then the flight machine's "last waypoint reached at ...". With
    --on-finish return the planner counts the start as one waypoint more ("waypoint 2/2" of a 1-waypoint mission)
    and the machine says "last waypoint reached" again there: "back at the start: landing ..." tells that one."""
    line = without_stamp(text)
    if line.startswith(REASONING_PREFIXES):
        return Verbosity.VERBOSE
    arrival = _PLANNER_ARRIVAL.match(line)
    if arrival and int(arrival.group(1)) >= waypoints:
        return Verbosity.VERBOSE
    if on_finish == "return" and line.startswith("last waypoint reached at ") and "returning" not in line:
        return Verbosity.VERBOSE
    return Verbosity.NORMAL


def plot_help(what: str) -> str:
    """The --plot help of every command, so `plan`, `fly` and `replay` say the same about the formats."""
    return f"{what}; the format by the file's suffix ({', '.join(PLOT_SUFFIXES)})"


def check_writable(flag: str, path: str | os.PathLike[str], suffixes: Iterable[str] = ()) -> str | None:
    """None if a file can be written at `path`, else the problem: "FLAG PATH: cannot write there: WHY".

    It really tries (os.access is no answer for root): an existing regular file is opened for appending
    (its content untouched); otherwise a temporary file is created and removed in the nearest folder that
    exists. `suffixes` (e.g. PLOT_SUFFIXES), when given, are the only file types accepted, in any case.
    """
    target = Path(path)
    allowed = [s.lower() for s in suffixes]
    if allowed and target.suffix.lower() not in allowed:
        kind = f"file type {target.suffix!r}" if target.suffix else "a file without a type"
        return f"{flag} {path}: cannot write {kind}: name it {_one_of(allowed)}"
    why = _why_not_writable(target)
    return None if why is None else f"{flag} {path}: cannot write there: {why}"


def _why_not_writable(target: Path) -> str | None:
    if target.is_dir():
        return f"{target} is a directory"
    if target.exists():
        if not target.is_file():
            return None  # a device or a pipe (/dev/null, /dev/stdout): opening it to test could block
        try:
            with open(target, "ab"):
                return None
        except OSError as err:
            return f"{target} is not writable ({err.strerror})"
    folder = target.parent
    while not folder.exists() and folder != folder.parent:  # the nearest existing ancestor
        folder = folder.parent
    if not folder.is_dir():
        return f"{folder} is not a directory"
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".companion-check-"):
            return None
    except OSError as err:
        return f"{folder} is not writable ({err.strerror})"


def _one_of(suffixes: list[str]) -> str:
    """['.png', '.svg', '.pdf'] -> '*.png, *.svg or *.pdf'."""
    names = [f"*{s}" for s in suffixes]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def describe_faults(faults: Faults | None) -> str:
    """The faults a sim injects, in a line, with units ("" when none): what the console and replay summaries
    show, so a flight through a lossy link never reads as a flight through a clean one."""
    if faults is None:
        return ""
    out = []
    for name, link in (("up", faults.uplink), ("down", faults.downlink)):
        if link != LinkFaults():
            parts = [f"loss {link.loss:.0%}" if link.loss else "",
                     f"bursts {link.burst_enter:g}:{link.burst_exit:g}" if link.burst_enter else "",
                     f"latency {link.latency * 1e3:g} ms" if link.latency else "",
                     f"jitter {link.jitter * 1e3:g} ms" if link.jitter else ""]
            out.append(f"{name}link " + " ".join(p for p in parts if p))
    for what, windows in (("blackout", faults.blackouts), ("sensor dropout", faults.sensor_dropouts),
                          ("reboot", faults.reboots)):
        out += [f"{what} at {w.at:g} s for {w.duration:g} s" for w in windows]
    out += [f"GPS jump at {j.at:g} s by ({', '.join(f'{x:g}' for x in j.offset)}) m" for j in faults.position_jumps]
    if faults.sensor_noise:
        out.append(f"range noise {faults.sensor_noise:g} m")
    if faults.false_returns:
        out.append(f"false returns {faults.false_returns:.0%}")
    return (", ".join(out) + f" (seed {faults.seed})") if out else ""
