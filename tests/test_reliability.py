"""Issue 23, items 3, 4, 8 and 9: the flight under loss and over long flights, fed socket-free where it can be
(the machine takes synthetic frames, vehicle time only); the loopback flights run the built-in sim in lockstep."""

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from companion.flight.machine import STREAM_RETRY_S, Phase, Tick
from companion.world.mission import Faults, LinkFaults
from tests.test_faults import start
from tests.test_flight import Vehicle


def intervals_asked(v, since=0):
    return [int(c.params[0]) for c in v.commands()[since:] if c.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]


# -- item 4: ArduPilot streams only what is asked, and a request can be lost --------------------------


def test_an_ardupilot_stream_not_seen_is_asked_again_until_it_flows_and_then_no_more():
    v = Vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    v.connect()
    first = intervals_asked(v)
    assert M.MAVLINK_MSG_ID_ATTITUDE in first and M.MAVLINK_MSG_ID_LOCAL_POSITION_NED in first
    n = len(v.commands())
    v.position()  # LOCAL_POSITION_NED flows; nothing else yet (those requests were lost)
    v.event(Tick, STREAM_RETRY_S)
    again = intervals_asked(v, n)
    assert M.MAVLINK_MSG_ID_LOCAL_POSITION_NED not in again
    assert M.MAVLINK_MSG_ID_ATTITUDE in again and M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE in again
    n = len(v.commands())
    v.event(Tick, STREAM_RETRY_S / 2)
    assert intervals_asked(v, n) == []  # once a second, not on every tick
    v.event(Tick, STREAM_RETRY_S / 2)
    assert M.MAVLINK_MSG_ID_ATTITUDE in intervals_asked(v, n)
    v.home()
    v.scan()
    v.feed(M.MAVLink_attitude_message(0, 0, 0, 0.5, 0, 0, 0))
    n = len(v.commands())
    for _ in range(5):
        v.event(Tick, STREAM_RETRY_S)
    assert intervals_asked(v, n) == []  # every stream flows: asked no more
    assert v.phase is not Phase.FAILED


def test_px4_is_never_asked_for_streams():
    v = Vehicle()
    v.connect()
    for _ in range(5):
        v.event(Tick, STREAM_RETRY_S)
    assert intervals_asked(v) == []


# Both flavours reach under 5 % and 20 % loss each way (issue 23 item 4). The default run flies ArduPilot, which lost
# a stream request and then never started (or flew with no ATTITUDE, its yaw 0, into a box), at 20 % loss on 3 seeds
# of each mission (~7 s a flight); the matrix of both flavours, both losses and 10 seeds is `slow`.
IN_EVERY_RUN = [("ardupilot", name, 0.2, seed) for name in ("paper-fig6", "concave-trap") for seed in (1, 2, 3)]
LOSS_MATRIX = [(f, name, loss, seed) for f in ("px4", "ardupilot") for name in ("paper-fig6", "concave-trap")
               for loss in (0.05, 0.2) for seed in range(1, 11)]


@pytest.mark.flight
@pytest.mark.parametrize("flavour, name, loss, seed", IN_EVERY_RUN + [
    pytest.param(*r, marks=pytest.mark.slow) for r in LOSS_MATRIX if r not in IN_EVERY_RUN])
async def test_both_flavours_reach_under_loss(flavour, name, loss, seed):
    lossy = LinkFaults(loss=loss)
    run = await start(name, None, flavour, Faults(seed=seed, uplink=lossy, downlink=lossy))
    report = await run.end(timeout_s=300.0)
    assert report.exit_code == 0 and report.reached, report.reason
    assert run.sim.truth.collisions == [] and not report.collided
    assert run.sim.autopilot.faults.stats()["downlink"]["lost"] > 0
