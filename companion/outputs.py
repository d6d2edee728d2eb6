"""Output files named on the command line (--plot, --out, --truth, ...), checked before the work runs.

A command checks every output it was given first, so a bad path fails in a second with one line naming
the flag, instead of with a traceback after the flight or the plan. The check writes nothing that stays:

    if args.plot and (problem := check_writable("--plot", args.plot, PLOT_SUFFIXES)):
        return bad_input(problem)  # companion/commands/options.py: one line, ExitCode.BAD_INPUT

A path whose folder does not exist yet passes when that folder can be created: the writer must then
create it (`Path(path).parent.mkdir(parents=True, exist_ok=True)`, as `companion.plot.save` does).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

PLOT_SUFFIXES = (".png", ".svg", ".pdf")  # what the --plot figures are written as (matplotlib, by suffix)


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
