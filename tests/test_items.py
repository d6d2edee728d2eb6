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
from companion.world import geodesy
from companion.world.load import load_mission
from companion.world.mission import MissionError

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


def test_ardupilots_here_and_keep_the_altitude_and_an_amsl_frame_are_read_as_it_reads_them(tmp_path):
    m = load(wpl(tmp_path, (WP, Z, (30, 0), 0), (WP, Z, None, 25), (WP, Z, (30, 20), HOME[2] + 35, 0),
                 (LAND, Z, None, 0)))
    assert [round(a, 6) for a in m.altitudes] == [15, 25, 35]  # 0: the take-off's; AMSL: about home's 584 m
    assert near(m.waypoints[1], m.waypoints[0])  # lat/lon 0: where the vehicle is, the previous waypoint


def test_loiters_hold_at_their_point_and_an_unlimited_one_ends_the_mission(tmp_path):
    m = load(wpl(tmp_path, (TIME, (12, 0, 5, 0), (20, 0), 15), (TO_ALT, Z, (20, 10), 30), (UNLIM, Z, (0, 10), 0)))
    assert m.tasks[0].hold == 12 and m.altitudes[1] == 30 and m.altitudes[2] == 30
    assert near(m.waypoints[2], (0, 10))
    _, words = said(wpl(tmp_path, (UNLIM, Z, (0, 10), 15)))
    assert any("line 4: NAV_LOITER_UNLIM" in w and "--on-finish hold" in w for w in words), words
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


def test_a_delay_holds_where_the_vehicle_is_and_a_time_of_day_is_refused(tmp_path):
    m = load(wpl(tmp_path, (WP, (2, 0, 0, 0), (30, 0), 15), (DELAY, (8, 0, 0, 0), None, 0), (LAND, Z, None, 0)))
    assert len(m.waypoints) == 1 and m.tasks[0].hold == 10
    with pytest.raises(MissionError, match=r"line 5 column 5 \(params\): NAV_DELAY until a time of day"):
        load_mission(wpl(tmp_path, (WP, Z, (30, 0), 15), (DELAY, (-1, 14, 30, 0), None, 0)))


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
    ([(WP, Z, (30, 0), 15), (LAND, Z, None, 0), (TAKEOFF, Z, None, 15)], "line 6", "fly it as two missions"),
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


def test_a_spline_waypoint_is_flown_through_its_point_and_the_return_is_said(tmp_path):
    m, words = said(wpl(tmp_path, (SPLINE, Z, (30, 0), 15), (SPLINE, Z, (30, 30), 15), (RTL, Z, None, 0)))
    assert [(round(x), round(y)) for x, y in m.waypoints] == [(30, 0), (30, 30), (0, 0)]
    assert any("NAV_SPLINE_WAYPOINT" in w for w in words) and any("return home" in w for w in words), words
