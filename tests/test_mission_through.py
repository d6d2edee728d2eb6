"""Waypoints flown through: a waypoint with no hold that is not the last is passed without a stop, as ArduCopter
flies a waypoint whose next item is another (and PX4 switches inside its acceptance radius); the vehicle's speed
is carried round the turn, braked only as much as the turn needs, and the waypoint still counts only once the
vehicle itself gets there. A stop is kept where a hold, a stop asked by the item, or an altitude change is.

Socket-free: the planner in its flight configuration and an ideal vehicle that flies the speed profile's
velocity (vehicle time only)."""

import json
import math

from companion.commands.cli import main
from companion.flight.navigator import ItemRunner
from companion.planner import Planner
from companion.planner.profile import Limits, SpeedProfile
from companion.world.mission import parse_mission

DT = 0.05


def mission(waypoints, **extra):
    return parse_mission({"name": "through", "start": [0, 0], "waypoints": waypoints, "altitude": 10,
                          "world": {"bounds": [[-20, -20], [120, 120]], "obstacles": []}, **extra})


def fly(m, max_t=120.0):
    """The planner stepped every DT for a vehicle that flies the profile's velocity: [(t, pos, speed, index)]."""
    planner = Planner(m, lookahead_m=m.planner.lookahead)
    limits = Limits(m.vehicle.max_speed, m.vehicle.max_acceleration)
    pos, vel, last, t, track = (0.0, 0.0), (0.0, 0.0), None, 0.0, []
    while t < max_t:
        out = planner.step(t, pos)
        track.append((t, pos, math.hypot(*vel), out.waypoint_index))
        if out.waypoint_index >= len(m.waypoints):
            break
        ref = SpeedProfile(out.path, limits, stops=out.stops).reference(pos, vel, True, last)
        vel, last = ref.velocity, ref.speed_m_s
        if ref.speed_m_s < 0.3:  # stopped short of the end: the creep's position target, closed at its pace
            dx, dy = ref.position[0] - pos[0], ref.position[1] - pos[1]
            d = math.hypot(dx, dy)
            vel = (0.0, 0.0) if d < 1e-9 else (min(d, 0.3) * dx / d, min(d, 0.3) * dy / d)
        pos = (pos[0] + vel[0] * DT, pos[1] + vel[1] * DT)
        t += DT
    return track


def near(track, point, radius=1.0):
    return [s for _, p, s, _ in track if math.dist(p, point) <= radius]


def test_a_waypoint_on_the_way_is_flown_through_at_cruise_speed():
    m = mission([[50, 0], [100, 0]])
    assert m.flies_through(0) and not m.flies_through(1)
    track = fly(m)
    assert track[-1][3] == 2
    assert min(near(track, (50, 0))) > 0.8 * m.vehicle.max_speed  # no braking on a straight line
    # the waypoint counts once the vehicle is there, not when the planner's reference passed it
    t, p, _, _ = next(x for x in track if x[3] == 1)
    assert math.dist(p, (50, 0)) <= 1.0


def test_a_turn_is_braked_for_only_as_much_as_it_needs():
    track = fly(mission([[50, 0], [50, 50]]))
    assert track[-1][3] == 2
    assert min(near(track, (50, 0))) > 0.5  # a right angle: slowed for the corner, never to a stop


def test_a_stop_hold_or_altitude_change_still_stops():
    stop = mission([[50, 0], [100, 0]], tasks=[{"stop": True}, {}])
    hold = mission([[50, 0], [100, 0]], tasks=[{"hold": 1}, {}])
    climb = mission([[50, 0], [100, 0]], altitudes=[10, 20])
    assert not any(m.flies_through(0) for m in (stop, hold, climb))
    track = fly(stop)
    assert track[-1][3] == 2
    assert min(near(track, (50, 0))) < 0.35


def test_a_waypoint_the_reference_flew_through_is_flown_to_again_when_a_new_obstacle_cuts_the_path_before_it():
    m = mission([[30, 0], [30, 30]])
    planner = Planner(m, lookahead_m=m.planner.lookahead)
    for k in range(40):  # the vehicle at (22, 0): the reference walks on past the waypoint, 8 m ahead, and round
        out = planner.step(k * DT, (22.0, 0.0))
    assert planner.passing == [0] and out.waypoint_index == 0 and planner.wp == 1
    # an obstacle appears between the vehicle and the waypoint: the path is cut back short of the waypoint
    box = parse_mission({"name": "b", "start": [0, 0], "waypoints": [[1, 1]], "altitude": 10,
                         "world": {"bounds": [[-20, -20], [120, 120]],
                                   "obstacles": [{"type": "box", "min": [25, -3], "max": [27, 3], "known": True}]}})
    planner.memory.set_known(box.shapes(known_only=True))
    out = planner.step(40 * DT, (22.0, 0.0))
    assert planner.wp == 0 and planner.passing == [] and out.waypoint_index == 0
    assert any("no longer passes waypoint 1" in text for _, text in out.events)


def test_the_items_of_a_leg_flown_in_no_time_take_effect_when_both_waypoints_count_at_once():
    # a waypoint flown through onto one at the same point (a NAV_DELAY after it, with an ROI between): the vehicle
    # counts both at once, and the ROI of the leg between them still takes effect, as it does at a stop
    m = mission([[30, 0], [30, 0], [60, 0]], tasks=[
        {}, {"hold": 2, "leg": [{"kind": "roi", "at": [40, 10], "source": "line 5"}]}, {}])
    assert m.flies_through(0)
    items = ItemRunner(m)
    items.start(0.0)
    items.update(10.0, (30.0, 0.0), 2, 0.0)
    assert items.roi == (40.0, 10.0)
    assert not any("dropped" in text for _, text in items.events)


def test_convert_says_a_stop_with_no_hold_is_not_in_a_plan(tmp_path, capsys):
    doc = {"name": "st", "home": {"lat": 47.397742, "lon": 8.545594, "alt": 488.0}, "start": [0, 0],
           "waypoints": [[20, 0], [20, 20]], "world": {"bounds": [[-10, -10], [40, 40]], "obstacles": []},
           "tasks": [{"stop": True}, {}]}
    (tmp_path / "st.json").write_text(json.dumps(doc))
    assert main(["convert", str(tmp_path / "st.json"), str(tmp_path / "st.plan")]) == 0
    assert "waypoint(s) 1: a stop with no hold" in capsys.readouterr().err
