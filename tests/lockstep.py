"""A mission flown from a test as `companion fly` flies the built-in sim: the sim on loopback in lockstep (speedup a
cap), the companion's Flight against it, and the sim kept for its truth."""

from __future__ import annotations

import asyncio
from pathlib import Path

from companion.flight.shell import Flight, FlyOptions
from companion.flight.vocabulary import MachineOptions
from companion.sim.shell import SimShell
from companion.world.mission import Mission
from tests.conftest import free_port


async def fly_against_the_sim(mission: Mission, flavour: str, log: Path, mission_file: str, *,
                              sim_mission: Mission | None = None, speedup: float = 20.0, timeout_s: float = 300.0,
                              **sim_core) -> tuple[int, Flight, SimShell]:
    """Fly `mission` against a sim of `sim_mission` (default: the same; another world: what the companion does not
    know), logged to `log`; the exit code, the flight and the stopped sim. sim_core: Autopilot's keywords (home)."""
    port = free_port()
    sim = await SimShell.start(sim_mission or mission, flavour, out=[f"udpout:127.0.0.1:{port}"], speedup=speedup,
                               lockstep=True, arm_delay_s=1.0, **sim_core)
    try:
        options = FlyOptions(url=f"udpin://127.0.0.1:{port}", speedup=None, lockstep=True, inline_machine=True,
                             echo=False, machine=MachineOptions(where="the built-in sim"), log=log,
                             mission_file=mission_file)  # as fly_builtin flies the built-in sim
        flight = Flight(mission, options)
        code = await asyncio.wait_for(flight.run(), timeout_s)
    finally:
        await sim.stop()
    return code, flight, sim
