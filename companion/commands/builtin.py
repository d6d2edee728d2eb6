"""The built-in sim's wiring: start it on a loopback port of its own, fly against it, stop it.

`companion fly` (without --connect) and `companion bench --flights` fly this way; `companion sim` serves the
same sim to clients of your own. This is the only place a flight meets the simulator: the flight itself
neither imports nor asks about it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from companion.link import udp
from companion.sim.faults import FaultPlan
from companion.world import geodesy
from companion.world.mission import Faults, Home, Mission

if TYPE_CHECKING:
    from companion.flight.shell import Flight, FlyOptions
    from companion.sim.shell import SimShell

Prepare = Callable[[str, "FlyOptions"], Awaitable["FlyOptions"]]


class SimFailed(Exception):
    """The sim's clock task ended with an error: a bug in the sim, not bad input (exit code SIM_FAILED)."""


async def fly_builtin(mission: Mission, options: FlyOptions, autopilot: str, speedup: float,
                      quiet: bool = False, lockstep: bool = True, faults: Faults | None = None,
                      prepare: Prepare | None = None, **sim: Any) -> Flight:
    """Start the built-in sim on a loopback port of its own, fly against it, stop it; returns the flight.

    lockstep (the default): the sim waits for the companion's answer to each position in offboard, and
    speedup (math.inf: none) is only a cap; without it the sim runs at speedup x wall time, come what may.
    faults: what the sim injects (default: the mission's own faults block); the sim gets the flight's signing key.
    prepare: run on the sim's link (MAVSDK syntax) before the flight opens it, returns the options to fly with
    (`fly --guard` uploads the mission there, on a session of its own)."""
    port = udp.reserve("127.0.0.1")  # held bound until the flight's link takes it: nothing else can bind it first
    try:
        return await _fly_on(port, mission, options, autopilot, speedup, quiet, lockstep, faults, prepare, **sim)
    finally:
        udp.release("127.0.0.1", port)  # a flight that never opened its link (the guard's upload refused)


async def _fly_on(port: int, mission: Mission, options: FlyOptions, autopilot: str, speedup: float, quiet: bool,
                  lockstep: bool, faults: Faults | None, prepare: Prepare | None, **sim: Any) -> Flight:
    from companion.flight.shell import Flight  # noqa: PLC0415 - the asyncio shells: when a flight starts (cli.py)
    from companion.sim.shell import SimShell  # noqa: PLC0415 - as Flight

    shell = await SimShell.start(mission, autopilot, out=[f"udpout:127.0.0.1:{port}"], speedup=speedup,
                                 lockstep=lockstep, faults=FaultPlan(faults if faults is not None else mission.faults),
                                 signing_key=options.signing_key, **sim)
    if not quiet:
        pace = f"{speedup:g}x speed" if math.isfinite(speedup) else "full speed"
        with contextlib.suppress(OSError):
            print(f"built-in sim: {autopilot} at {pace}{' in lockstep' if lockstep else ''} on 127.0.0.1:{port}",
                  flush=True)
    failure: Exception | None = None
    try:
        fly = replace(options, url=f"udpin://127.0.0.1:{port}", speedup=None if lockstep else speedup,
                      lockstep=lockstep, inline_machine=lockstep, vehicle_link=lambda: vehicle_link(shell))
        if prepare is not None:
            fly = await prepare(fly.url, fly)
        flight = Flight(mission, fly)
        await flight.run()
    finally:
        try:
            await shell.stop()  # re-raises what ended the sim's clock task, if anything did
        except Exception as err:  # noqa: BLE001 - reported as the sim's failure, whatever it was
            failure = err
    if failure is not None:
        raise SimFailed(f"{type(failure).__name__}: {failure}") from failure
    return flight


def vehicle_link(shell: SimShell) -> dict[str, Any]:
    """What the built-in sim saw of the companion's link, for the report's link health."""
    arrivals, stats = shell.truth.setpoints, shell.stats()
    return {"vehicle_setpoints": arrivals.in_offboard, "vehicle_max_setpoint_gap_s": arrivals.max_gap_s,
            "vehicle_setpoint_gaps_over_0_5_s": arrivals.gaps_over_0_5_s,
            "sim": {"rejected": stats["rejected"], "invalid": stats["invalid"], "lost_in": stats["lost_in"],
                    "setpoints_in": stats["setpoints"], "faults": stats["faults"]}}


def anchored(mission: Mission, autopilot: str) -> Mission:
    """The mission placed on the map as the built-in sim and `fly` place it: one without a home of its own gets
    the home (its frame's origin) that puts its start at the sim's spawn point, the flavour's SITL home. So the
    latitudes and longitudes uploaded to the sim (`fly --guard`) are where the flight's frame has its points;
    `companion mission upload --home` puts the origin itself at the home given, which is another map."""
    if mission.home is not None:
        return mission
    from companion.sim.autopilot import FLAVOURS  # noqa: PLC0415 - the sim's core: only when a guard flight starts

    lat, lon, alt = FLAVOURS[autopilot].home
    origin = geodesy.Reference(lat, lon).reproject(-float(mission.start[0]), -float(mission.start[1]))
    return mission.model_copy(update={"home": Home(lat=origin[0], lon=origin[1], alt=alt)})
