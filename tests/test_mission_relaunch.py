"""A NAV_LAND then a NAV_TAKEOFF mid-mission: the vehicle lands at the waypoint, takes off again to the take-off's
altitude and flies on, as ArduCopter (MIS_OPTIONS bit 2) and PX4 fly it; the companion lands with the autopilot's
LAND (which disarms on both), then arms and takes off again as at the start. One flavour flies in every run, the
other with -m slow."""

import math
import warnings

import pytest

from companion.commands.cli import main
from tests.lockstep import fly_against_the_sim
from tests.test_items import LAND, TAKEOFF, WP, Z, load, same_route, wpl


def relaunch(tmp_path):
    """Out to (30, 0) at 15 m, land there, take off to 10 m, on to (30, 30), land."""
    return wpl(tmp_path, (WP, Z, (30, 0), 15), (LAND, Z, None, 0), (TAKEOFF, Z, None, 10), (WP, Z, (30, 30), 10),
               (LAND, Z, None, 0))


def test_a_land_then_a_take_off_is_a_landing_at_the_waypoint_and_the_next_legs_start_at_the_take_offs_altitude(
        tmp_path, capsys):
    m = load(relaunch(tmp_path))
    assert [(round(x), round(y)) for x, y in m.waypoints] == [(30, 0), (30, 30)]
    assert m.task(0).land_and_take_off == 10 and m.task(1).land_and_take_off is None
    assert not m.flies_through(0)
    assert m.leg_band(1) == (10, 10)  # the leg after the landing flies from the take-off's altitude
    assert main(["plan", str(relaunch(tmp_path))]) == 0


@pytest.mark.flight
@pytest.mark.parametrize("flavour", ["ardupilot", pytest.param("px4", marks=pytest.mark.slow)])
async def test_the_vehicle_lands_at_the_waypoint_takes_off_again_and_flies_on(tmp_path, flavour):
    mission = load(relaunch(tmp_path))
    code, flight, sim = await fly_against_the_sim(mission, flavour, tmp_path / "relaunch.tlog", "m.waypoints")
    report = flight.report
    assert code == 0 and report.reached and report.waypoints_reached == 2 and sim.truth.collisions == [], report.reason
    phases = [p for _, p in flight.machine.record.phases]
    assert phases.count("taking-off") == 2 and "landing-midway" in phases
    # on the ground at the first waypoint (the sim's truth), then up again and on to the second
    down = [s for s in sim.truth.samples if -s.down_m < 0.2 and math.dist((s.x_m, s.y_m), (30, 0)) < 1.0]
    assert down, "never on the ground at the first waypoint"
    later = [s for s in sim.truth.samples if s.t_s > down[-1].t_s]
    assert max(-s.down_m for s in later) > 9.0
    assert min(math.dist((s.x_m, s.y_m), (30, 30)) for s in later) < 1.0
    assert main(["replay", str(tmp_path / "relaunch.tlog"), "--check"]) == 0


def test_convert_keeps_the_landing_and_the_take_off_again(tmp_path):
    first = load(relaunch(tmp_path))
    paths = [relaunch(tmp_path), tmp_path / "r.json", tmp_path / "r.waypoints", tmp_path / "r.plan"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for a, b in zip(paths, paths[1:], strict=False):
            assert main(["convert", str(a), str(b)]) == 0
    for path in paths[1:]:
        same_route(first, load(path))
