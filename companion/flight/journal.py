"""The shell's own inputs to the flight machine, as records in the flight's .tlog.

Replay must never guess who did what: every input the shell gives the machine that is not a vehicle
frame (time passing, Ctrl-C, stdout closed, the result of a MAVSDK action) and every MAVSDK action the
machine asked for is written to the log, in the order the machine saw it, as a NAMED_VALUE_INT with
link id 2 in the timestamp (0 is received, 3 is sent; 2 is the companion's own journal, never sent):

    name         value                          time_boot_ms
    tick         0                              the event's vehicle time, ms
    interrupt    the signal (2 Ctrl-C, 15 SIGTERM; 0 in older logs: Ctrl-C)
    out_closed   0
    run          Action                         (what the machine asked MAVSDK to do)
    done         Action * 16 + Outcome

pymavlink and mavlogdump read these like any other message. The event's time is the record's
time_boot_ms, so a replay hands the machine exactly the time the flight did.
"""

from __future__ import annotations

import signal

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.flight.vocabulary import Action, ActionDone, Event, Interrupt, Outcome, OutputClosed, Run, Tick
from companion.link.ids import LINK_JOURNAL as LINK_JOURNAL  # the shell stamps its records with it


def quantize(t_s: float) -> float:
    """Journal times are whole milliseconds: the machine is handed the time the log can carry."""
    return round(t_s * 1000.0) / 1000.0


def encode(item: Event | Run, t_s: float) -> mavlink.MAVLink_named_value_int_message:
    """The record for a shell event (or a Run the shell carried out at t_s)."""
    if isinstance(item, Tick):
        name, value = "tick", 0
    elif isinstance(item, Interrupt):
        name, value = "interrupt", int(item.signum)
    elif isinstance(item, OutputClosed):
        name, value = "out_closed", 0
    elif isinstance(item, ActionDone):
        name, value = "done", int(item.action) * 16 + int(item.outcome)
    elif isinstance(item, Run):
        name, value = "run", int(item.action)
    else:
        raise TypeError(f"not a journal item: {item!r}")
    return mavlink.MAVLink_named_value_int_message(int(round(t_s * 1000.0)) & 0xFFFFFFFF, name.encode(), value)


def decode(msg) -> Event | Run | None:
    """The shell event (or Run) a NAMED_VALUE_INT journal record carries; None for anything else."""
    if msg.get_type() != "NAMED_VALUE_INT":
        return None
    name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
    name = name.rstrip("\x00")
    t_s = msg.time_boot_ms / 1000.0
    try:
        if name == "tick":
            return Tick(t_s)
        if name == "interrupt":
            signum = msg.value or signal.SIGINT
            return Interrupt(t_s, signum) if signum in (signal.SIGINT, signal.SIGTERM) else None
        if name == "out_closed":
            return OutputClosed(t_s)
        if name == "done":
            return ActionDone(t_s, Action(msg.value // 16), Outcome(msg.value % 16))
        if name == "run":
            return Run(Action(msg.value))
    except ValueError:
        return None
    return None
