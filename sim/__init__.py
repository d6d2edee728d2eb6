"""The built-in simulated autopilot: a kinematic copter that speaks MAVLink like PX4 or ArduPilot.

    from companion.sim.shell import SimShell
    sim = await SimShell.start(mission, autopilot="px4", out=["udpout:127.0.0.1:14540"], speedup=10)
    ...  # fly it with MAVSDK ("udpin://127.0.0.1:14540") or pymavlink
    sim.truth  # true trajectory, collisions, mode changes
    await sim.stop()

Modules, one idea each: vehicle.py (point mass + position controller), sensor.py (true obstacles,
range sensor, collisions; geometry from companion.world.geometry), autopilot.py (the one state table,
messages in and out), px4.py / ardupilot.py (flavours: modes, parameters, streams, policies),
params.py (the parameter table), protocol.py (MAVLink bytes <-> messages), truth.py (ground
truth), shell.py (asyncio sockets and the speedup clock: the only module with I/O).
"""
