"""`companion`: the command line. Exit codes: 0 success, 1 mission failed, 2 bad input, 130 Ctrl-C, 143 SIGTERM
(a flight ends as after Ctrl-C).

Only the dispatcher: each command is a module of commands/ with add_parser(sub) and run(args), listed in
COMMANDS by name. Only the module of the command the line names is imported (each declares its own flags), so
`companion --version` loads no command, and `companion plan` neither the flight's nor the sim's; `--help`, no
command or an unknown one build every command's parser, for the list and argparse's "invalid choice". What a
command needs beyond its flags (MAVSDK and the asyncio shells of the flight and the sim, the live view's server,
matplotlib) is imported inside the command when it runs, so `companion plan` never loads MAVSDK
(tests/test_startup.py holds each command to it; docs/bench-startup.md has the times).
"""

from __future__ import annotations

import argparse
import gc
import importlib
import sys
import warnings
from collections.abc import Iterable

import companion
from companion.exitcode import ExitCode

# the commands in the order `companion --help` lists them: name -> its module, with add_parser(sub) and run(args)
COMMANDS = {"plan": "companion.commands.plan", "schema": "companion.commands.schema",
            "convert": "companion.commands.convert", "sim": "companion.commands.sim", "fly": "companion.commands.fly",
            "guard": "companion.commands.guard", "replay": "companion.commands.replay",
            "bench": "companion.commands.bench", "mission": "companion.commands.vehicle_mission"}
_MISSION_MODEL = "companion.world.mission"  # pydantic's: looked at only once a command has loaded it


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """MissionWarning as one line on stderr, the rest as Python shows them."""
    mission = sys.modules.get(_MISSION_MODEL)  # no mission model loaded: no MissionWarning can have been made
    if mission is not None and issubclass(category, mission.MissionWarning):
        print(f"companion: warning: {message}", file=sys.stderr)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning


class _Version(argparse.Action):
    """argparse's version action, with the version looked up only when asked for (`companion.__version__`)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:  # noqa: ANN001 - argparse's
        print(f"companion {companion.__version__}")
        parser.exit()


def named_commands(argv: list[str]) -> Iterable[str]:
    """The commands whose parsers `argv` needs: the one it names, none for a bare --version, else all of them.

    The top-level parser has no option that takes a value, so the first word not starting with "-" is the command."""
    word = next((a for a in argv if not a.startswith("-")), None)
    if word in COMMANDS:
        return (word,)
    if word is None and argv and all(a == "--version" for a in argv):
        return ()
    return tuple(COMMANDS)


def build_parser(commands: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The command line, with the parsers of `commands` (default: every one). No parser takes an abbreviated flag
    (allow_abbrev=False): `fly --auto` must not silently mean `--autopilot`, nor an old command line change its
    meaning when a new flag is added."""
    parser = argparse.ArgumentParser(prog="companion", description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--version", action=_Version, nargs=0, help="show the version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS if commands is None else commands:
        importlib.import_module(COMMANDS[name]).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line `argv`; None: this process's own (the console script, `python -m companion`), which
    ends with the command."""
    whole_process = argv is None
    argv = sys.argv[1:] if whole_process else list(argv)
    args = build_parser(named_commands(argv)).parse_args(argv)
    warnings.showwarning = _show_warning
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("companion: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED
    except BrokenPipeError:
        return ExitCode.OK
    except Exception as err:
        mission = sys.modules.get(_MISSION_MODEL)  # as in _show_warning: not loaded, no MissionError
        if mission is None or not isinstance(err, mission.MissionError):
            raise
        from companion.commands.options import print_error  # noqa: PLC0415 - loaded by every command already

        print_error(str(err))
        return ExitCode.BAD_INPUT
    finally:
        if whole_process:
            # the process ends here, and its memory with it: frozen, the objects numba, LLVM's bindings and pydantic
            # made are not walked again by the interpreter's last collections, which took 1.2 s of a loaded
            # machine's 3.8 s `companion plan` (0.08 s frozen); atexit handlers (MAVSDK's) still run
            gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
