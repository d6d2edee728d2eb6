"""The exit codes of every `companion` command, in one place: the shell, scripts and CI read them.

The flight machine decides a flight's code (its ending), the commands return it; nothing else invents one.
"""

from __future__ import annotations

import enum


class ExitCode(enum.IntEnum):
    OK = 0  # the mission was flown (or the command did what it was asked)
    FAILED = 1  # the mission was not flown: not reached, refused, handed over, link lost
    BAD_INPUT = 2  # the command line or an input file is wrong; nothing was flown
    SIM_FAILED = 3  # the built-in sim could not start or failed under the flight
    INTERRUPTED = 130  # Ctrl-C (128 + SIGINT), as shells report it
    TERMINATED = 143  # SIGTERM (128 + 15): `kill`, systemd's or docker's stop; the flight ends as after Ctrl-C
