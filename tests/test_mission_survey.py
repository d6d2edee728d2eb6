"""A QGroundControl survey with altitude steps (missions/survey-steps.plan: terrain following stepped its last two
transects from 15 to 25 m), over a 20 m building the plan knows nothing of (a plan holds no obstacle heights, and
this one is sensed in flight): the 25 m transects fly straight over it, undeflected, and every waypoint is reached
at its altitude. The same building 30 m tall is in their band and is flown round (the check can fail).

Offline (`run_offline`) and one flight against the built-in sim (ArduPilot: the one that proves the feature; PX4
with -m slow)."""

import warnings

import pytest

from companion.commands.cli import main
from companion.planner.offline import run_offline
from companion.world.load import load_mission
from companion.world.mission import mission_dict, parse_mission
from tests.conftest import MISSIONS
from tests.lockstep import fly_against_the_sim

BUILDING = {"min": [30, 30], "max": [40, 42]}  # under the 25 m transects at east 36, 18 m from the 15 m ones
TRANSECT_EAST_M = 36.0


def survey(height_m):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the survey is flown as its generated items: said once
        m = load_mission(MISSIONS / "survey-steps.plan")
    building = {"type": "box", **BUILDING, "height": height_m, "name": "building"}
    doc = mission_dict(m)
    doc["world"]["obstacles"] = [*doc["world"].get("obstacles", []), building]
    return parse_mission(doc)


def over_the_building(points):
    (x0, y0), (x1, y1) = BUILDING["min"], BUILDING["max"]
    return [p for p in points if x0 <= p[0] <= x1 and y0 <= p[1] <= y1]


def test_the_survey_steps_up_and_plans_offline(capsys):
    assert main(["plan", str(MISSIONS / "survey-steps.plan")]) == 0
    m = survey(20)
    assert sorted(set(m.altitudes)) == [15, 25] and len(m.waypoints) == 9


@pytest.mark.parametrize("height_m, deflected", [(20, False), (30, True)])
def test_a_building_lower_than_a_legs_band_does_not_deflect_it_offline(height_m, deflected):
    r = run_offline(survey(height_m))
    assert r.reached and not r.collided
    over = over_the_building(r.path)
    if deflected:
        assert not over  # in the band: flown round
    else:
        assert over and all(abs(y - TRANSECT_EAST_M) < 0.01 for _, y in over)  # straight over, on the transect


@pytest.mark.flight
@pytest.mark.parametrize("flavour", ["ardupilot", pytest.param("px4", marks=pytest.mark.slow)])
async def test_the_survey_flies_each_transect_at_its_altitude_over_the_lower_building(tmp_path, flavour):
    mission = survey(20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = load_mission(MISSIONS / "survey-steps.plan")
    # the sim's world has the building; the companion's mission (the plan) does not: it is sensed, or not, in flight
    code, flight, sim = await fly_against_the_sim(plan, flavour, tmp_path / "survey.tlog", "survey-steps.plan",
                                                  sim_mission=mission, timeout_s=600.0)
    report = flight.report
    assert code == 0 and report.reached and sim.truth.collisions == [], report.reason
    assert len(report.altitude_errors_m) == 9 and all(abs(e) <= 0.5 for e in report.altitude_errors_m), \
        report.altitude_errors_m
    airborne = [s for s in sim.truth.samples if s.phase == "offboard"]
    over = [s for s in airborne if over_the_building([(s.x_m, s.y_m)])]
    assert over, "the 25 m transect did not cross the building"
    assert all(-s.down_m > 23.0 and abs(s.y_m - TRANSECT_EAST_M) < 1.0 for s in over)  # over it, on its line
    assert main(["replay", str(tmp_path / "survey.tlog"), "--check"]) == 0
