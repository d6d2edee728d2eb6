"""`companion`: the command line. Exit codes: 0 success, 1 mission failed, 2 bad input, 130 Ctrl-C.

Only the dispatcher: each command is a module of commands/ with add_parser(sub) and run(args), listed in
COMMANDS. Every command's module is imported to build the parser (each declares its own flags); what a
command needs beyond its flags (MAVSDK and the asyncio shells of the flight and the sim, the live view's
server, matplotlib) is imported inside the command when it runs, so `companion plan` never loads MAVSDK.
"""

from __future__ import annotations

import argparse
import sys
import warnings

from companion import __version__
from companion.commands import bench, convert, fly, plan, replay, schema, sim, vehicle_mission
from companion.commands.options import print_error
from companion.exitcode import ExitCode
from companion.world.mission import MissionError, MissionWarning

# the commands in the order `companion --help` lists them, each a module with add_parser(sub) and run(args)
COMMANDS = (plan, schema, convert, sim, fly, replay, bench, vehicle_mission)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """MissionWarning as one line on stderr, the rest as Python shows them."""
    if issubclass(category, MissionWarning):
        print(f"companion: warning: {message}", file=sys.stderr)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning


def build_parser() -> argparse.ArgumentParser:
    """The whole command line. No parser takes an abbreviated flag (allow_abbrev=False): `fly --auto` must not
    silently mean `--autopilot`, nor an old command line change its meaning when a new flag is added."""
    parser = argparse.ArgumentParser(prog="companion", description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warnings.showwarning = _show_warning
    try:
        return args.func(args)
    except MissionError as err:
        print_error(str(err))
        return ExitCode.BAD_INPUT
    except KeyboardInterrupt:
        print("companion: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED
    except BrokenPipeError:
        return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
