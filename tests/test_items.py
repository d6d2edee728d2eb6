"""The multicopter mission vocabulary: what each item of a QGC plan or Mission Planner file makes of the route.

What a user relies on: the items QGroundControl and Mission Planner write for an ordinary copter flight load
as PX4 and ArduCopter fly them (holds, loiters, circles, delays, speed and heading changes, jumps, commands for
the autopilot, ArduPilot's "here" and "keep the altitude"), and anything the companion does not fly is refused
in one line naming the item, its line and what to do instead.
"""

import json
import math
import warnings

import pytest

from companion.commands.cli import main
from companion.flight.machine import MachineOptions, Phase
from companion.flight.navigator import ItemRunner
from companion.world import geodesy
from companion.world.load import load_mission
from companion.world.mission import MissionError, mission_dict, parse_mission
from companion.world.qgc import plan_lists
from tests.conftest import MISSIONS
from tests.lockstep import fly_against_the_sim
from tests.test_flight import Vehicle, mission

HOME = (-35.363261, 149.165230, 584.0)
REF = geodesy.Reference(HOME[0], HOME[1])


def at(north, east):
    return REF.reproject(north, east)


def wpl(tmp_path, *rows, name="m.waypoints"):
    """A Mission Planner file: home, a take-off to 15 m, then rows (command, p1-p4, (north, east) or None, alt,
    frame=3), numbered from 2 as Mission Planner numbers them."""
    lines = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{HOME[0]}\t{HOME[1]}\t{HOME[2]}\t1",
             "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t15\t1"]
    for n, row in enumerate(rows, 2):
        command, p, where, alt, *frame = row
        lat, lon = at(*where) if where is not None else (0, 0)
        lines.append("\t".join(map(str, (n, 0, frame[0] if frame else 3, command, *p, lat, lon, alt, 1))))
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def said(path):
    """The mission and what loading it warned of."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = load_mission(path)
    return m, [str(w.message) for w in caught]


def load(path):
    return said(path)[0]


def near(a, b, tol=0.05):
    return math.dist(a, b) <= tol


WP, SPLINE, UNLIM, TURNS, TIME, RTL, LAND, TAKEOFF, TO_ALT, DELAY = 16, 82, 17, 18, 19, 20, 21, 22, 31, 93
C_DELAY, C_DISTANCE, C_YAW, SPEED, JUMP, ROI, ROI_LOCATION, ROI_NONE = 112, 114, 115, 178, 177, 201, 195, 197
GRIPPER, SERVO = 211, 183
Z = (0, 0, 0, 0)


def test_a_waypoints_hold_and_acceptance_radius_and_each_altitude_are_kept(tmp_path):
    m = load(wpl(tmp_path, (WP, (5, 3, 0, 0), (30, 0), 20), (WP, Z, (30, 20), 40), (LAND, Z, None, 0)))
    assert [round(a, 6) for a in m.altitudes] == [20, 40] and m.altitude == 20
    assert m.tasks[0].hold == 5 and m.tasks[0].acceptance == 3
    assert m.tasks[1].hold == 0 and m.tasks[1].acceptance is None and m.tasks[1].source == "line 5"
    _, words = said(wpl(tmp_path, (WP, (0, 0, 0, 90), (30, 0), 20), (WP, (0, 0, 0, 45), (30, 20), 40)))
    assert [w.split(": ", 1)[1] for w in words if "param4" in w] == [
        "line 4: NAV_WAYPOINT param4, the heading at the waypoint (90 deg), is ignored, as ArduCopter ignores it (PX4 "
        "turns to it): give a CONDITION_YAW after it"]  # said once, of the first


def test_ardupilots_here_and_keep_the_altitude_and_an_amsl_frame_are_read_as_it_reads_them(tmp_path):
    m = load(wpl(tmp_path, (WP, Z, (30, 0), 0), (WP, Z, None, 25), (WP, Z, (30, 20), HOME[2] + 35, 0),
                 (LAND, Z, None, 0)))
    assert [round(a, 6) for a in m.altitudes] == [15, 25, 35]  # 0: the take-off's; AMSL: about home's 584 m
    assert near(m.waypoints[1], m.waypoints[0])  # lat/lon 0: where the vehicle is, the previous waypoint


def test_loiters_hold_at_their_point_and_an_unlimited_one_ends_the_mission(tmp_path):
    m = load(wpl(tmp_path, (TIME, (12, 0, 5, 0), (20, 0), 15), (TO_ALT, Z, (20, 10), 30), (UNLIM, Z, (0, 10), 0)))
    assert m.tasks[0].hold == 12 and m.altitudes[1] == 30 and m.altitudes[2] == 30
    assert near(m.waypoints[2], (0, 10))
    assert m.finish == "hold"  # it holds there for good: the companion ends with the autopilot's hold
    _, words = said(wpl(tmp_path, (UNLIM, Z, (0, 10), 15)))
    assert any("line 4: NAV_LOITER_UNLIM" in w and "autopilot's hold" in w for w in words), words
    # a waypoint and then the loiter at that very point: one waypoint, held there
    m = load(wpl(tmp_path, (WP, Z, (20, 0), 15), (UNLIM, Z, (20, 0), 15)))
    assert len(m.waypoints) == 1 and m.finish == "hold"
    assert load(wpl(tmp_path, (WP, Z, (20, 0), 15), (LAND, Z, None, 0))).finish is None
    with pytest.raises(MissionError, match=r"line 5: an item after MAV_CMD_NAV_LOITER_UNLIM \(17\) at line 4"):
        load_mission(wpl(tmp_path, (UNLIM, Z, (0, 10), 15), (WP, Z, (20, 10), 15)))


@pytest.mark.parametrize("turns, radius", [(2, 10), (1.5, -8), (1, 30)])
def test_loiter_turns_is_a_circle_of_its_radius_and_turns_from_the_point_nearest_the_vehicle(tmp_path, turns,
                                                                                             radius):
    m = load(wpl(tmp_path, (WP, Z, (0, 40), 15), (TURNS, (turns, 0, radius, 0), (0, 80), 20), (RTL, Z, None, 0)))
    circle = m.waypoints[1:-1]
    assert all(abs(math.dist(p, (0, 80)) - abs(radius)) < 0.05 for p in circle)
    assert near(circle[0], (0, 80 - abs(radius)))  # the point of the circle nearest the last waypoint
    bearings = [math.atan2(p[1] - 80, p[0]) for p in circle]
    swept = sum(math.remainder(b - a, 2 * math.pi) for a, b in zip(bearings, bearings[1:], strict=False))
    assert math.isclose(swept, math.copysign(2 * math.pi * turns, radius), abs_tol=1e-6)  # clockwise if positive
    chord = max(math.dist(a, b) for a, b in zip(circle, circle[1:], strict=False))
    sagitta = abs(radius) - math.sqrt(radius ** 2 - (chord / 2) ** 2)
    assert sagitta <= 0.25 + 1e-6 and all(a == 20 for a in m.altitudes[1:-1])
    assert all(m.flies_through(k) for k in range(2, len(m.waypoints) - 1))  # round without a stop


def test_a_delay_holds_where_the_vehicle_is_and_a_time_of_day_is_refused(tmp_path):
    m = load(wpl(tmp_path, (WP, (2, 0, 0, 0), (30, 0), 15), (DELAY, (8, 0, 0, 0), None, 0), (LAND, Z, None, 0)))
    assert len(m.waypoints) == 1 and m.tasks[0].hold == 10
    with pytest.raises(MissionError, match=r"line 5 column 5 \(params\): NAV_DELAY until a time of day"):
        load_mission(wpl(tmp_path, (WP, Z, (30, 0), 15), (DELAY, (-1, 14, 30, 0), None, 0)))


def test_a_delay_before_any_waypoint_holds_at_the_start_at_the_take_off_altitude(tmp_path):
    m = load(wpl(tmp_path, (DELAY, (6, 0, 0, 0), None, 0), (WP, Z, (30, 0), 0), (LAND, Z, None, 0)))
    assert near(m.waypoints[0], m.start) and m.tasks[0].hold == 6 and m.altitudes == [15, 15]


def test_do_and_condition_items_act_on_the_next_leg_in_order_held_back_by_the_conditions(tmp_path):
    m = load(wpl(tmp_path, (SPEED, (1, 3, -1, 0), None, 0, 2), (WP, Z, (30, 0), 15),
                 (C_DELAY, (4, 0, 0, 0), None, 0, 2), (C_YAW, (90, 20, 1, 0), None, 0, 2),
                 (C_DISTANCE, (10, 0, 0, 0), None, 0, 2), (GRIPPER, (1, 0, 0, 0), None, 0, 2),
                 (ROI_LOCATION, Z, (50, 50), 0), (WP, Z, (30, 30), 15), (ROI_NONE, Z, None, 0, 2),
                 (SERVO, (9, 1900, 0, 0), None, 0, 2), (LAND, Z, None, 0)))
    first, second = m.tasks
    assert [a.kind for a in first.leg] == ["speed"] and first.leg[0].speed == 3 and first.leg[0].after == 0
    heading, gripper, point = second.leg
    assert heading.kind == "heading" and heading.heading == 90 and not heading.relative and heading.after == 4
    assert heading.within is None and gripper.within == 10 and gripper.after == 4 and point.within == 10
    assert gripper.command == 211 and gripper.params[0] == 1 and gripper.source == "line 9"
    assert near(point.at, (50, 50))
    assert [a.kind for a in second.reached] == ["roi", "command"] and second.reached[0].at is None
    assert second.reached[1].params[:2] == [9, 1900]  # after the last waypoint: once it is reached


def test_a_jump_is_unrolled_its_repeat_count_of_times_and_a_jump_for_ever_is_refused(tmp_path):
    m = load(wpl(tmp_path, (WP, Z, (20, 0), 15), (WP, Z, (20, 20), 15), (JUMP, (2, 2, 0, 0), None, 0, 2),
                 (WP, Z, (0, 20), 15), (LAND, Z, None, 0)))
    corners = [(round(x), round(y)) for x, y in m.waypoints]
    assert corners == [(20, 0), (20, 20)] * 3 + [(0, 20)]  # jumped twice: flown three times
    with pytest.raises(MissionError, match=r"line 6 column 5 \(params\): DO_JUMP repeating for ever"):
        load_mission(wpl(tmp_path, (WP, Z, (20, 0), 15), (WP, Z, (20, 20), 15), (JUMP, (2, -1, 0, 0), None, 0, 2)))
    with pytest.raises(MissionError, match=r"line 4 column 5 \(params\): DO_JUMP to item 9"):
        load_mission(wpl(tmp_path, (JUMP, (9, 1, 0, 0), None, 0, 2), (WP, Z, (20, 0), 15)))
    with pytest.raises(MissionError, match=r"line 4: the mission's jumps run more than"):
        load_mission(wpl(tmp_path, (JUMP, (2, 100000, 0, 0), None, 0, 2), (WP, Z, (20, 0), 15)))


def test_a_plans_jump_names_its_target_by_do_jump_id(tmp_path):
    items = [{"type": "SimpleItem", "command": TAKEOFF, "frame": 3, "params": [0, 0, 0, None, None, None, 15],
              "doJumpId": 1, "autoContinue": True}]
    for k, (n, e) in enumerate([(20, 0), (20, 20)], 2):
        items.append({"type": "SimpleItem", "command": WP, "frame": 3, "params": [0, 0, 0, None, *at(n, e), 15],
                      "doJumpId": k, "autoContinue": True})
    items.append({"type": "SimpleItem", "command": JUMP, "frame": 2, "params": [3, 1, 0, 0, 0, 0, 0], "doJumpId": 4,
                  "autoContinue": True})
    plan = {"fileType": "Plan", "version": 1, "geoFence": {}, "rallyPoints": {"points": []},
            "mission": {"plannedHomePosition": list(HOME), "items": items, "version": 2}}
    (tmp_path / "j.plan").write_text(json.dumps(plan))
    m = load(tmp_path / "j.plan")
    assert [(round(x), round(y)) for x, y in m.waypoints] == [(20, 0), (20, 20), (20, 20)]


@pytest.mark.parametrize("rows, where, says", [
    ([(WP, Z, (30, 0), 15, 10)], "line 4 column 3 (frame)", "above terrain"),
    ([(WP, Z, (30, 0), 15), (179, Z, None, 0, 2)], "line 5 column 4 (command)", "DO_SET_HOME (179) is not supported"),
    ([(WP, Z, (30, 0), 15), (LAND, Z, None, 0), (DELAY, (2, 0, 0, 0), None, 0), (TAKEOFF, Z, None, 15)], "line 6",
     "a NAV_TAKEOFF right after it takes off again"),
    ([(WP, Z, (30, 0), 15), (LAND, Z, None, 0), (TAKEOFF, Z, None, 0)], "line 6 column 11 (alt)",
     "a NAV_TAKEOFF after a NAV_LAND needs its altitude"),
    ([(WP, Z, (30, 0), 15), (TAKEOFF, Z, None, 15)], "line 5", "takes off once"),
    ([(TURNS, (2, 0, 0, 0), (30, 0), 15)], "line 4 column 5 (params)", "radius"),
    ([(ROI, (2, 0, 0, 0), None, 0, 2), (WP, Z, (30, 0), 15)], "line 4 column 5 (params)", "DO_SET_ROI mode 2"),
    ([(C_DISTANCE, Z, None, 0, 2), (WP, Z, (30, 0), 15)], "line 4 column 5 (params)", "CONDITION_DISTANCE"),
    ([(WP, (-3, 0, 0, 0), (30, 0), 15)], "line 4 column 5 (params)", "param1 is a time in seconds"),
])
def test_what_is_not_flown_is_refused_in_one_line_naming_the_item_and_its_line(capsys, tmp_path, rows, where, says):
    path = wpl(tmp_path, *rows)
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}: {where}" in err[0] and says in err[0], err


def test_a_spline_waypoint_is_flown_through_its_point_and_a_return_ends_at_home(tmp_path):
    m, words = said(wpl(tmp_path, (SPLINE, Z, (30, 0), 15), (SPLINE, Z, (30, 30), 15), (RTL, Z, None, 0)))
    assert [(round(x), round(y)) for x, y in m.waypoints] == [(30, 0), (30, 30), (0, 0)]
    assert any("NAV_SPLINE_WAYPOINT" in w for w in words), words


# -- flown: the flight machine and its navigator, fed by a scripted ideal vehicle (tests/test_flight.py) ----------


def flown(tasks, waypoints=((20, 0), (20, 10)), options=None, limit=4000):
    """A flight of the items' tasks, in vehicle time, to its end: the scripted vehicle, its setpoints."""
    m = mission(waypoints=[list(w) for w in waypoints], tasks=tasks,
                world={"bounds": [[-10, -10], [40, 30]], "obstacles": []})
    v = Vehicle(m=m, options=options or MachineOptions(known_map=True))
    v.offboard()
    v.fly_to_end(limit)
    assert v.phase is Phase.FINISHING, v.said()
    return v


def at_point(v, point, tol=0.3):
    """The vehicle's times at a point of the mission frame: (first, last)."""
    times = [t for t, x, y, _ in v.machine.record.track if math.dist((x, y), point) <= tol]
    return (min(times), max(times)) if times else None


def test_a_hold_keeps_the_vehicle_at_its_waypoint_for_its_seconds_of_vehicle_time_then_it_flies_on():
    plain = flown([{"stop": True}, {}])  # stopping at the first waypoint as the held flight does, no hold
    held = flown([{"hold": 6, "source": "line 3"}, {"hold": 4, "source": "line 4"}])
    first, last = at_point(held, (20, 0))
    assert 6.0 <= last - first <= 6.6  # held, counted in vehicle time from arrival
    assert held.setpoints()[-1].mode == "HOLD" and "holding 6 s at waypoint 1 (line 3)" in held.said()
    # the last waypoint's hold comes before the landing: the flight is ~10 s longer than without
    assert 9.5 <= held.machine.record.phases[-1][0] - plain.machine.record.phases[-1][0] <= 11.5
    first, last = at_point(held, (20, 10))
    assert last - first >= 4.0


def test_a_speed_change_is_the_cruise_speed_from_its_leg_on():
    def top_speed(v, north_from, north_to):
        speeds = [math.hypot(sp.vn_m_s, sp.ve_m_s) for sp in v.setpoints() if sp.mode == "APF"
                  and north_from <= sp.north_m <= north_to]
        return max(speeds)
    plain = flown(None, waypoints=((30, 0), (30, 30)))
    slow = flown([{}, {"leg": [{"kind": "speed", "speed": 2.0, "source": "line 4"}]}], waypoints=((30, 0), (30, 30)))
    assert top_speed(plain, 5, 25) > 4.5 and top_speed(slow, 5, 25) > 4.5  # the first leg at cruise
    east = [math.hypot(sp.vn_m_s, sp.ve_m_s) for sp in slow.setpoints() if sp.mode == "APF" and sp.east_m > 5]
    assert east and max(east) <= 2.0 + 1e-6  # the second leg at the changed speed
    assert "line 4: cruise speed 2 m/s" in slow.said()


def test_condition_yaw_holds_the_heading_for_its_leg_and_an_roi_points_the_nose_at_its_point():
    v = flown([{"leg": [{"kind": "heading", "heading": 90, "source": "line 3"}]},
               {"leg": [{"kind": "roi", "at": [40, 10], "source": "line 5"}]}])
    first_leg = [sp.yaw_rad for sp in v.setpoints() if sp.mode == "APF" and sp.north_m < 18]
    assert first_leg and all(abs(y - math.pi / 2) < 1e-9 for y in first_leg)  # east, as asked, not along the path
    second = [(sp, sp.yaw_rad) for sp in v.setpoints() if sp.mode == "APF" and sp.east_m > 2]
    assert second and all(abs(y - math.atan2(10 - sp.east_m, 40 - sp.north_m)) < 0.05 for sp, y in second)


def test_an_acceptance_radius_counts_the_waypoint_reached_that_far_from_it_and_items_left_waiting_are_dropped():
    v = flown([{"acceptance": 6, "leg": [{"kind": "heading", "heading": 45, "within": 0.1, "source": "line 3"}]},
               {}])
    (t, text), = [(t, s) for t, s in v.machine.record.events if s.startswith("waypoint 1/2 reached")]
    where = [(x, y) for tt, x, y, _ in v.machine.record.track if tt <= t][-1]
    assert 4.0 <= math.dist(where, (20, 0)) <= 6.0  # reached 6 m out, not at the default 0.5 m
    assert "waypoint 1 reached before 1 item(s) of its leg took effect (line 3 first): dropped" in v.said()


def test_a_device_item_is_recorded_for_the_autopilot_when_its_leg_starts_after_the_hold():
    v = flown([{"hold": 3, "source": "line 3"},
               {"leg": [{"kind": "command", "command": 211, "params": [1, 0, 0, 0, 0, 0, 0], "source": "line 4"}]}])
    (t, command), = v.machine.nav.items.commands
    first, last = at_point(v, (20, 0))
    assert command.command == 211 and abs(t - (first + 3)) <= 0.2 and t < last  # once the hold is over
    assert "line 4: MAV_CMD_DO_GRIPPER (211) (1, 0, 0, 0, 0, 0, 0) reached: sent to the autopilot" in v.said()


# -- the shipped examples: offline, and against the built-in sim --------------------------------------------------


@pytest.mark.parametrize("name", ["loiter-jump", "circle"])
def test_the_shipped_examples_are_the_same_mission_as_plan_and_as_waypoints_and_plan_offline(capsys, name):
    plan, waypoints = load(MISSIONS / f"{name}.plan"), load(MISSIONS / f"{name}.waypoints")
    assert len(plan.waypoints) == len(waypoints.waypoints) and plan.altitudes == waypoints.altitudes
    assert all(math.dist(a, b) < 0.01 for a, b in zip(plan.waypoints, waypoints.waypoints, strict=True))
    strip = [[(a.kind, a.after, a.within) for a in t.leg + t.reached] + [t.hold, t.acceptance]
             for t in (plan.tasks or [])]
    assert strip == [[(a.kind, a.after, a.within) for a in t.leg + t.reached] + [t.hold, t.acceptance]
                     for t in (waypoints.tasks or [])]
    for suffix in (".plan", ".waypoints"):
        assert main(["plan", str(MISSIONS / f"{name}{suffix}")]) == 0
        assert f"waypoints {len(plan.waypoints)}/{len(plan.waypoints)}" in capsys.readouterr().out


def test_the_loiter_and_jump_example_unrolls_its_jump_and_holds_where_its_items_say():
    m = load(MISSIONS / "loiter-jump.plan")
    corners = [(round(x), round(y)) for x, y in m.waypoints]
    assert corners == [(40, 0), (40, 30), (10, 30)] * 2 + [(10, 30), (10, 0), (0, 0)]  # jumped back once
    assert [t.hold for t in m.tasks] == [0, 8, 0, 0, 8, 0, 5, 4, 0] and m.tasks[0].acceptance == 2
    assert m.altitudes == [15, 20, 20, 15, 20, 20, 20, 15, 15]  # 0 keeps the altitude flown
    assert [a.kind for a in m.tasks[2].leg] == ["speed"] and m.tasks[2].leg[0].after == 3
    assert [a.kind for a in m.tasks[7].leg] == ["roi", "heading"]


def test_the_circle_example_goes_round_the_mast_twice_at_its_radius():
    m = load(MISSIONS / "circle.plan")
    circle = [w for w in m.waypoints if abs(math.dist(w, (45, 0)) - 15) < 0.05]
    assert len(circle) >= 2 * 8 + 1 and m.tasks[1].leg[0].kind == "roi"


@pytest.mark.flight
@pytest.mark.parametrize("flavour, suffix", [  # ArduPilot flies the device items' .waypoints in every run
    pytest.param("px4", ".plan", marks=pytest.mark.slow),  # the delivery flights fly items in every run
    pytest.param("ardupilot", ".waypoints", marks=pytest.mark.slow)])
async def test_the_loiter_and_jump_example_flies_against_the_built_in_sim(tmp_path, flavour, suffix):
    mission = load(MISSIONS / f"loiter-jump{suffix}")
    code, flight, sim = await fly_against_the_sim(mission, flavour, tmp_path / "items.tlog", f"loiter-jump{suffix}")
    report = flight.report
    assert code == 0 and report.reached and sim.truth.collisions == [], report.reason
    airborne = [s for s in sim.truth.samples if s.phase == "offboard"]
    for w in mission.waypoints:
        assert min(math.dist((s.x_m, s.y_m), w) for s in airborne) < 2.1  # the first within its 2 m radius
    # the loiter at (40, 30): twice 8 s (the jump), the vehicle still there
    still = [s.t_s for s in airborne if math.dist((s.x_m, s.y_m), (40, 30)) < 1.0]  # the sim overshoots 0.7 m
    spans, start = [], still[0]
    for a, b in zip(still, still[1:] + [math.inf], strict=True):
        if b - a > 1.0:
            spans.append(a - start)
            start = b
    assert len(spans) == 2 and all(8.0 <= s <= 10.5 for s in spans), spans
    said = [text for _, text in flight.machine.record.events]
    assert any("cruise speed 2.5 m/s" in t for t in said) and any("the nose at (25.0, 15.0)" in t for t in said)
    # the nose: at the ROI (25, 15) while held at (10, 30), then south (CONDITION_YAW 180) on the leg west
    at_roi = [s for s in airborne if math.dist((s.x_m, s.y_m), (10, 30)) < 0.5
              and abs(math.remainder(s.yaw_rad - math.atan2(15 - 30, 25 - 10), math.tau)) < math.radians(5)]
    assert at_roi and at_roi[-1].t_s - at_roi[0].t_s >= 2.0
    west = [s for s in airborne if abs(s.x_m - 10) < 1.0 and 2 < s.y_m < 20]
    assert west and sum(abs(math.remainder(s.yaw_rad - math.pi, math.tau)) < math.radians(5) for s in west) >= \
        0.8 * len(west)
    assert main(["replay", str(tmp_path / "items.tlog"), "--check"]) == 0


def test_a_missions_tasks_survive_the_logs_sidecar_which_leaves_out_what_is_null():
    m = load(MISSIONS / "loiter-jump.plan")
    assert parse_mission(mission_dict(m)) == m  # an ROI cleared (at null) and a speed back to the default


def same_route(a, b):
    """Two missions fly the same route: waypoints within 1 cm, the same altitudes and tasks (but where they were)."""
    def tasks(m):
        return [t.model_dump(exclude={"source"}, exclude_none=True) | {
            "leg": [x.model_dump(exclude={"source", "at"}) for x in t.leg],
            "reached": [x.model_dump(exclude={"source", "at"}) for x in t.reached]} for t in (m.tasks or [])]
    assert len(a.waypoints) == len(b.waypoints)
    assert all(math.dist(p, q) < 0.01 for p, q in zip(a.waypoints, b.waypoints, strict=True))
    assert [round(x, 6) for x in a.altitudes] == [round(x, 6) for x in b.altitudes]
    assert tasks(a) == tasks(b)
    rois = [(x.at is None, x.at) for m in (a, b) for t in (m.tasks or []) for x in t.leg + t.reached if x.kind == "roi"]
    half = len(rois) // 2
    assert all(n == m and (p is None or math.dist(p, q) < 0.01) for (n, p), (m, q) in zip(rois[:half], rois[half:],
                                                                                        strict=True))


@pytest.mark.parametrize("name", ["loiter-jump.plan", "loiter-jump.waypoints", "circle.plan"])
def test_convert_plan_to_json_to_waypoints_to_plan_keeps_every_item_the_companion_flies(tmp_path, name):
    first = load(MISSIONS / name)
    json_path, wpl_path, plan_path = tmp_path / "m.json", tmp_path / "m.waypoints", tmp_path / "m.plan"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["convert", str(MISSIONS / name), str(json_path)]) == 0
        assert main(["convert", str(json_path), str(wpl_path)]) == 0
        assert main(["convert", str(wpl_path), str(plan_path)]) == 0
    for path in (json_path, wpl_path, plan_path):
        same_route(first, load(path))


def survey_plan(tmp_path, kind="survey", generated=True):
    """A plan whose survey QGC saved with its generated items (TransectStyleComplexItem.Items), as QGC 4 writes it."""
    def simple(command, frame, params, n):
        return {"autoContinue": True, "command": command, "doJumpId": n, "frame": frame, "params": params,
                "type": "SimpleItem"}
    legs = [(10, 0), (10, 30), (20, 30), (20, 0)]
    inner = [simple(206, 2, [25, 0, 1, 0, 0, 0, 0], 2)]
    inner += [simple(WP, 3, [0, 0, 0, 0, *at(n, e), 30], k) for k, (n, e) in enumerate(legs, 3)]
    inner.append(simple(206, 2, [0, 0, 1, 0, 0, 0, 0], 7))
    survey = {"type": "ComplexItem", "complexItemType": kind, "version": 5, "angle": 0,
              "polygon": [list(at(10, 0)), list(at(10, 30)), list(at(20, 30)), list(at(20, 0))],
              "TransectStyleComplexItem": {"version": 1, "Items": inner if generated else [], "CameraShots": 8,
                                           "VisualTransectPoints": [list(at(n, e)) for n, e in legs]}}
    items = [simple(TAKEOFF, 3, [0, 0, 0, None, None, None, 30], 1), survey, simple(RTL, 2, [0] * 7, 8)]
    plan = {"fileType": "Plan", "version": 1, "geoFence": {}, "rallyPoints": {"points": []},
            "mission": {"plannedHomePosition": list(HOME), "items": items, "version": 2, "hoverSpeed": 5}}
    path = tmp_path / "survey.plan"
    path.write_text(json.dumps(plan))
    return path


def test_a_qgc_survey_is_flown_as_the_items_qgc_generated_for_it(tmp_path):
    m, words = said(survey_plan(tmp_path))
    assert [(round(x), round(y)) for x, y in m.waypoints] == [(10, 0), (10, 30), (20, 30), (20, 0), (0, 0)]
    assert m.altitudes == [30] * 5
    trigger_on, trigger_off = m.tasks[0].leg[0], m.tasks[4].leg[0]
    assert (trigger_on.command, trigger_on.params[0], trigger_off.params[0]) == (206, 25, 0)
    assert trigger_on.source == "$.mission.items[1].TransectStyleComplexItem.Items[0]"
    assert any("$.mission.items[1]: survey flown as the 6 items QGC generated" in w for w in words), words


@pytest.mark.parametrize("kind, generated", [("StructureScan", True), ("survey", False)])
def test_a_complex_item_without_generated_items_is_refused_in_one_line(capsys, tmp_path, kind, generated):
    path = survey_plan(tmp_path, kind, generated)
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"$.mission.items[1]: complex item {kind!r} is not supported" in err[0], err


def test_a_condition_delay_and_distance_hold_back_the_items_after_them_in_vehicle_time_and_space():
    v = flown([{"hold": 2, "source": "line 3"},
               {"leg": [{"kind": "command", "command": 183, "params": [9, 1900, 0, 0, 0, 0, 0], "after": 3,
                         "source": "line 5"},
                        {"kind": "command", "command": 183, "params": [9, 1100, 0, 0, 0, 0, 0], "after": 3,
                         "within": 4, "source": "line 7"}]}])
    (t_delay, _), (t_near, _) = v.machine.nav.items.commands
    first, _ = at_point(v, (20, 0))
    assert abs(t_delay - (first + 2 + 3)) <= 0.2  # 3 s into the leg, which starts once the 2 s hold is over
    where = [(x, y) for t, x, y, _ in v.machine.record.track if t <= t_near][-1]
    assert 3.0 <= math.dist(where, (20, 10)) <= 4.0 + 1e-6  # once 4 m from the leg's waypoint, not before


@pytest.mark.flight
@pytest.mark.slow
async def test_the_circle_example_flies_round_the_mast_against_the_built_in_sim(tmp_path):
    mission = load(MISSIONS / "circle.plan")
    code, flight, sim = await fly_against_the_sim(mission, "px4", tmp_path / "circle.tlog", "circle.plan")
    assert code == 0 and flight.report.reached and sim.truth.collisions == [], flight.report.reason
    airborne = [s for s in sim.truth.samples if s.phase == "offboard"]
    on = [k for k, s in enumerate(airborne) if abs(math.dist((s.x_m, s.y_m), (45, 0)) - 15) < 0.5]
    circling = airborne[on[0]:on[-1] + 1]  # from the vehicle's first point on the circle to its last
    radii = [math.dist((s.x_m, s.y_m), (45, 0)) for s in circling]
    assert min(radii) > 13.5 and max(radii) < 16.5  # on the 15 m circle, round the mast's 4 m exclusion
    bearings = [math.atan2(s.y_m, s.x_m - 45) for s in circling]
    swept = sum(math.remainder(b - a, 2 * math.pi) for a, b in zip(bearings, bearings[1:], strict=False))
    assert swept > 2 * 2 * math.pi - 0.5  # twice round, clockwise
    # round without a stop at each chord, near the speed the radius allows (sqrt(2.1 m/s^2 x 15 m) is above
    # max_speed 5 m/s): measured 3.3 m/s in vehicle time (2.2 m/s when each chord point was a stop)
    mean_speed = swept * 15.0 / (circling[-1].t_s - circling[0].t_s)
    assert mean_speed > 2.8, mean_speed


def test_a_relative_heading_turns_from_the_heading_then_and_a_speed_above_the_vehicles_is_its_limit():
    m = mission(waypoints=[[20, 0]], tasks=[{"leg": [
        {"kind": "heading", "heading": 90, "relative": True, "source": "line 3"},
        {"kind": "speed", "speed": 12, "source": "line 4"}]}])
    items = ItemRunner(m)
    items.start(0.0)
    items.update(0.1, (0.0, 0.0), 0, math.radians(135))
    assert math.isclose(items.yaw((0.0, 0.0)), math.radians(-135))  # 135 + 90 = 225 deg, wrapped
    assert items.speed_m_s == m.vehicle.max_speed == 5
    assert [text for _, text in items.events] == ["line 3: heading 225 deg",
                                                  "line 4: cruise speed 5 m/s (asked 12, vehicle.max_speed is 5)"]


def test_a_take_off_then_do_items_then_a_landing_here_is_one_waypoint_where_it_took_off(tmp_path):
    m = load(wpl(tmp_path, (GRIPPER, (0, 1, 0, 0), None, 0, 0), (GRIPPER, Z, None, 0, 0), (LAND, Z, None, 0)))
    assert len(m.waypoints) == 1 and near(m.waypoints[0], m.start) and m.altitudes == [15]
    assert [(a.command, a.params[1]) for a in m.tasks[0].leg] == [(211, 1), (211, 0)]  # after the take-off
    parachute = load(wpl(tmp_path, (208, (2, 0, 0, 0), None, 0, 0)))  # no ending at all: hover, then as --on-finish
    assert len(parachute.waypoints) == 1 and parachute.tasks[0].leg[0].command == 208


def test_a_heading_of_more_than_a_turn_is_flown_as_the_autopilot_wraps_it():
    m = mission(waypoints=[[20, 0]], tasks=[{"leg": [{"kind": "heading", "heading": 640, "source": "line 5"}]}])
    items = ItemRunner(m)
    items.start(0.0)
    items.update(0.1, (0.0, 0.0), 0, 0.0)
    assert math.isclose(items.yaw((0.0, 0.0)), math.radians(280 - 360))


def test_a_survey_goes_up_to_the_vehicle_as_qgc_uploads_it_its_generated_items(tmp_path):
    lists = plan_lists(json.loads(survey_plan(tmp_path).read_text()), "survey.plan")
    assert [it.command for it in lists.mission] == [TAKEOFF, 206, WP, WP, WP, WP, 206, RTL]
