"""The flight machine without sockets: every phase, every ending, fed events by a scripted vehicle."""

import math
import signal

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega

from companion.exitcode import ExitCode
from companion.flight import journal, machine
from companion.flight.machine import FlightMachine
from companion.flight.requests import FINAL_ASKS
from companion.flight.vocabulary import (
    ENDING_TEXTS,
    ENDINGS,
    TRANSITIONS,
    Action,
    ActionDone,
    Frame,
    Interrupt,
    MachineOptions,
    Outcome,
    OutputClosed,
    Phase,
    Run,
    Say,
    SendCommand,
    SendSetpoint,
    Tick,
    Trigger,
)
from companion.link.clock import VehicleClock
from companion.world import geometry
from companion.world.mission import parse_mission

M = ardupilotmega
mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_OFFBOARD = 6 << 16
PX4_LAND = (4 << 16) | (6 << 24)
PX4_RTL = (4 << 16) | (5 << 24)


def wire(m):
    """Round-trip through the codec, as the relay hands frames over (source ids set)."""
    return mav.parse_buffer(m.pack(mav))[0]


def mission(**changes):
    doc = {"name": "unit", "start": [0, 0], "waypoints": [[20, 0]], "altitude": 10.0,
           "world": {"bounds": [[-10, -10], [40, 20]],
                     "obstacles": [{"type": "box", "min": [5, 8], "max": [15, 12], "name": "shed"}]}}
    doc.update(changes)
    return parse_mission(doc, source="unit")


class Vehicle:
    """A scripted vehicle: it reports what the test says, flies to every setpoint at once (an ideal
    position controller), and its local origin is the mission's start (it booted there)."""

    def __init__(self, autopilot=M.MAV_AUTOPILOT_PX4, options=None, m=None):
        self.m = m or mission()
        self.machine = FlightMachine(self.m, options or MachineOptions())
        self.autopilot = autopilot
        self.t = 0.0
        self.out = list(self.machine.start(0.0))
        self.mode = PX4_HOLD if autopilot == M.MAV_AUTOPILOT_PX4 else 0  # ArduPilot STABILIZE
        self.armed = False
        self.local = [0.0, 0.0, 0.0]
        self.velocity = (0.0, 0.0)  # what the next position reports, m/s north, east

    # what the machine is told
    def feed(self, msg, dt=0.05):
        self.t += dt
        got = self.machine.handle(Frame(self.t, wire(msg)))
        self.out += got
        return got

    def event(self, make, dt=0.0, *args):
        self.t += dt
        got = self.machine.handle(make(self.t, *args))
        self.out += got
        return got

    def done(self, action, outcome=Outcome.OK):
        return self.event(lambda t: ActionDone(t, action, outcome))

    def heartbeat(self, dt=0.05):
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        return self.feed(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, self.autopilot, base, self.mode, 4, 3), dt)

    def position(self, dt=0.05):
        x, y, z = self.local
        vx, vy = self.velocity
        return self.feed(M.MAVLink_local_position_ned_message(int(round((self.t + dt) * 1000)), x, y, z, vx, vy, 0),
                         dt)

    def home(self):
        return self.feed(M.MAVLink_home_position_message(0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))

    def scan(self):
        x, y = self.mission_xy()
        f = geometry.cast_scan(self.m.shapes(), (x, y), 0.0, 72, self.m.sensor.range).to_obstacle_distance()
        return self.feed(M.MAVLink_obstacle_distance_message(0, 0, f["distances"], f["increment"], f["min_distance"],
                                                             f["max_distance"], f["increment_f"], f["angle_offset"],
                                                             M.MAV_FRAME_BODY_FRD))

    def statustext(self, text, severity=M.MAV_SEVERITY_CRITICAL):
        return self.feed(M.MAVLink_statustext_message(severity, text.encode()))

    def mission_xy(self):
        return (self.local[0] + self.m.start[0], self.local[1] + self.m.start[1])

    # the outputs
    def runs(self):
        return [a.action for a in self.out if isinstance(a, Run)]

    def commands(self):
        return [a for a in self.out if isinstance(a, SendCommand)]

    def setpoints(self, since=0):
        return [a.setpoint for a in self.out[since:] if isinstance(a, SendSetpoint)]

    def said(self):
        return "\n".join(a.text for a in self.out if isinstance(a, Say))

    @property
    def phase(self):
        return self.machine.phase

    # the nominal sequence, one step at a time
    def connect(self):
        self.heartbeat()
        self.done(Action.CONNECT)
        assert self.phase is Phase.WAIT_POSITION

    def ready_to_arm(self):
        self.connect()
        self.position()
        self.home()
        self.scan()
        if self.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self.mode = M.COPTER_MODE_GUIDED
            self.heartbeat()
        assert self.phase is Phase.ARMING

    def take_off(self):
        self.ready_to_arm()
        self.done(Action.ARM)
        self.armed = True
        self.heartbeat()
        assert self.phase is Phase.TAKING_OFF
        self.position()  # the anchor: the first position once armed
        self.done(Action.TAKEOFF)
        assert self.phase is Phase.CLIMBING

    def climb(self):
        self.take_off()
        while self.phase is Phase.CLIMBING:
            self.local[2] -= 1.0
            self.position()
            self.scan()
        # ArduPilot is in GUIDED already: the first setpoint at altitude starts the flight
        assert self.phase in (Phase.STARTING_OFFBOARD, Phase.FLYING)

    def offboard(self):
        self.climb()
        for _ in range(4 if self.phase is Phase.STARTING_OFFBOARD else 0):
            self.position()
            self.scan()
        if self.autopilot == M.MAV_AUTOPILOT_PX4:
            assert self.phase is Phase.STARTING_OFFBOARD
            self.mode = PX4_OFFBOARD
            self.heartbeat()
        assert self.phase is Phase.FLYING

    def fly_step(self):
        """One position at the newest setpoint (an ideal vehicle), with a fresh scan."""
        sps = self.setpoints()
        if sps:
            old = tuple(self.local[:2])
            self.local[0], self.local[1] = sps[-1].north_m, sps[-1].east_m
            self.velocity = ((self.local[0] - old[0]) / 0.05, (self.local[1] - old[1]) / 0.05)
        self.scan()
        self.position()

    def fly_to_end(self, limit=2000):
        for _ in range(limit):
            if self.phase is not Phase.FLYING and self.phase is not Phase.HOLDING:
                return
            self.fly_step()
        raise AssertionError("the flight did not finish")

    def land(self):
        while self.local[2] < 0:
            self.local[2] = min(self.local[2] + 2.0, 0.0)
            self.position()
        self.armed = False
        self.heartbeat()


# -- the table ----------------------------------------------------------------------------------

def test_every_phase_can_be_left_and_every_ending_is_final():
    sources = {p for p, _ in TRANSITIONS}
    ends = {Phase.FINISHED, Phase.FAILED, Phase.HANDED_OVER, Phase.LINK_LOST, Phase.INTERRUPTED}
    assert sources == set(Phase) - ends  # every phase that is not an ending has a way out
    assert ends <= set(TRANSITIONS.values())
    for p in set(Phase) - ends:  # and from every one of them, a lost link and Ctrl-C are handled
        assert (p, Trigger.LINK_LOST) in TRANSITIONS and (p, Trigger.INTERRUPT) in TRANSITIONS


def test_every_way_into_an_ending_says_why_and_what_the_vehicle_is_doing():
    into_ending = {key for key, to in TRANSITIONS.items() if to in set(Phase) - {p for p, _ in TRANSITIONS}}
    assert into_ending == set(ENDING_TEXTS)  # no ending without its words, no words for a way that is not there
    assert all(text.vehicle for text in ENDING_TEXTS.values())


def test_every_rule_the_tables_name_is_a_method_of_the_machine():
    tables = [machine.ON_EVENT, machine.ON_ENTRY, machine.ON_NEWS, machine.ON_HEARTBEAT, machine.ON_POSITION,
              machine.ON_ANSWER, machine.ON_RETRY, machine.ON_DEADLINE]
    assert all(callable(getattr(FlightMachine, name)) for table in tables for name in table.values())
    assert not set(machine.ON_ENTRY) & ENDINGS  # an ending does nothing on entry: its words are ENDING_TEXTS'


def test_a_transition_that_is_not_in_the_table_is_an_error():
    v = Vehicle()
    with pytest.raises(RuntimeError, match="no transition from CONNECTING on MISSION_DONE"):
        v.machine._go(Trigger.MISSION_DONE, 1.0)


# -- the happy path, both flavours ----------------------------------------------------------------

def test_px4_flight_goes_through_every_phase_and_lands():
    v = Vehicle()
    assert v.runs() == [Action.CONNECT]
    v.offboard()
    # PX4 refuses OFFBOARD without a stream: the mode command comes after three READY setpoints
    mode_cmds = [c for c in v.commands() if c.command == M.MAV_CMD_DO_SET_MODE]
    assert len(mode_cmds) == 1 and mode_cmds[0].params[1] == mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD
    assert len([s for s in v.setpoints() if s.mode == "READY"]) >= 3
    v.fly_to_end()
    assert v.phase is Phase.FINISHING and v.runs()[-1] is Action.LAND
    v.done(Action.LAND)
    assert v.phase is Phase.LANDING and not v.machine.streaming
    v.mode = PX4_LAND
    v.land()
    e = v.machine.ending
    assert (e.phase, e.exit_code, e.vehicle) == (Phase.FINISHED, ExitCode.OK, "landed and disarmed")
    assert [p for _, p in v.machine.record.phases] == [
        "connecting", "wait-position", "wait-readings", "select-mode", "arming", "taking-off", "climbing",
        "starting-offboard", "flying", "finishing", "landing", "finished"]
    assert v.runs() == [Action.CONNECT, Action.ARM, Action.TAKEOFF, Action.LAND]
    assert v.machine.record.waypoints_reached == 1


def test_the_wait_for_land_to_be_accepted_lasts_while_mavsdk_still_resends_it():
    # MAVSDK resends a command whose answer was lost on a wall-clock timer (4 sends 0.5 s apart); at a high
    # speed-up its 2 s are many vehicle seconds. The vehicle-time wait must not give up while the answer is due:
    # it did under 5 % loss at max speed, and the flight "timed out waiting for the autopilot to accept land"
    # as the vehicle landed.
    v = Vehicle()
    v.offboard()
    v.fly_to_end()
    assert v.phase is Phase.FINISHING and v.runs()[-1] is Action.LAND
    sent = len(v.setpoints())
    for _ in range(300):  # 30 s of vehicle time, three times the wait, and no answer yet
        v.position(dt=0.05)
        v.heartbeat(dt=0.05)
    assert v.phase is Phase.FINISHING and v.machine.ending is None
    assert len(v.setpoints()) > sent and v.setpoints()[-1].mode == "HOLD"  # held where it is meanwhile
    v.done(Action.LAND)
    assert v.phase is Phase.LANDING and not v.machine.streaming
    v.mode = PX4_LAND
    v.land()
    assert (v.machine.ending.phase, v.machine.ending.exit_code) == (Phase.FINISHED, ExitCode.OK)


def test_arm_and_take_off_answered_late_in_vehicle_time_go_on():
    v = Vehicle()
    v.ready_to_arm()
    for _ in range(700):  # 70 s of vehicle time before MAVSDK's answer: more than the 60 s arming wait
        v.heartbeat(0.05)
        v.position(0.05)
    assert v.phase is Phase.ARMING and v.runs().count(Action.ARM) == 1
    v.done(Action.ARM)
    v.armed = True
    v.heartbeat()
    v.position()
    assert v.phase is Phase.TAKING_OFF
    for _ in range(400):  # 40 s: more than the 30 s wait for the take-off to be accepted
        v.heartbeat(0.05)
        v.position(0.05)
    assert v.phase is Phase.TAKING_OFF and v.machine.ending is None
    v.done(Action.TAKEOFF)
    assert v.phase is Phase.CLIMBING


def _finishing_after_a_long_wait() -> Vehicle:
    v = Vehicle()
    v.offboard()
    v.fly_to_end()
    for _ in range(200):  # the answer takes long (wall time at a speed-up): the wait does not run out meanwhile
        v.position(dt=0.05)
        v.heartbeat(dt=0.05)
    assert v.phase is Phase.FINISHING
    return v


def test_a_land_unanswered_once_is_asked_again_and_a_landing_then_is_a_finished_flight():
    v = _finishing_after_a_long_wait()
    lands = v.runs().count(Action.LAND)
    v.done(Action.LAND, Outcome.TIMEOUT)  # MAVSDK's resends all lost (20 % loss each way: ~5 % of the time)
    assert v.phase is Phase.FINISHING and v.runs().count(Action.LAND) == lands + 1 and v.machine.ending is None
    v.done(Action.LAND)
    v.mode = PX4_LAND
    v.land()
    e = v.machine.ending
    assert e.exit_code == ExitCode.OK and e.vehicle == "landed and disarmed", e


def test_land_unanswered_after_three_rounds_of_resends_is_a_fault_that_lands_again():
    v = _finishing_after_a_long_wait()
    for _ in range(FINAL_ASKS - 1):
        v.done(Action.LAND, Outcome.TIMEOUT)
        assert v.phase is Phase.FINISHING and v.runs()[-1] is Action.LAND
    v.done(Action.LAND, Outcome.TIMEOUT)
    assert v.phase is not Phase.FINISHING and v.runs()[-1] is Action.LAND  # asked again, holding meanwhile
    v.done(Action.LAND)
    v.mode = PX4_LAND
    v.land()
    e = v.machine.ending
    assert e.exit_code != ExitCode.OK and "land refused: TIMEOUT" in e.reason and e.vehicle == "landed and disarmed"


def test_setpoints_are_in_the_vehicles_frame_at_the_mission_altitude_and_inside_the_bounds():
    v = Vehicle(m=mission(start=[3, 4]))  # its local origin, where it booted, is the mission's start (3, 4)
    v.offboard()
    v.fly_to_end()
    (x0, y0), (x1, y1) = v.m.world.bounds
    for sp in v.setpoints():
        assert sp.down_m == pytest.approx(-10.0)  # the anchor is at z = 0, the mission altitude 10 m
        assert x0 - 3.0 <= sp.north_m <= x1 - 3.0 and y0 - 4.0 <= sp.east_m <= y1 - 4.0
    last = v.setpoints()[-1]
    assert (last.north_m + 3.0, last.east_m + 4.0) == pytest.approx((20.0, 0.0), abs=0.6)


def test_a_vehicle_outside_the_missions_bounds_is_not_armed_and_told_where_it_stands_and_where_the_start_is():
    v = Vehicle()
    v.local = [100.0, 0.0, 0.0]  # 100 m north of the autopilot's local origin, the mission's start
    v.connect()
    v.position()
    v.home()
    v.scan()
    assert v.phase is Phase.FAILED and Action.ARM not in v.runs()
    assert v.machine.ending.reason.startswith("the vehicle stands at (100.0, 0.0) in the mission's frame, 100.0 m "
                                              "from its start (0, 0) and outside its bounds [[-10.0, -10.0], "
                                              "[40.0, 20.0]]: not arming"), v.machine.ending.reason


def test_ardupilot_is_asked_for_its_streams_armed_in_guided_and_needs_no_mode_switch():
    v = Vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    v.connect()
    asked = {int(c.params[0]) for c in v.commands() if c.command == M.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert {M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE,
            M.MAVLINK_MSG_ID_HOME_POSITION} <= asked
    v.position()
    v.home()
    v.scan()
    assert v.phase is Phase.SELECT_MODE  # in STABILIZE: MAVSDK's arm() would pick BRAKE, not armable
    assert v.commands()[-1].params[:2] == (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.COPTER_MODE_GUIDED)
    v.mode = M.COPTER_MODE_GUIDED
    v.heartbeat()
    assert v.phase is Phase.ARMING
    v2 = Vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    v2.offboard()  # GUIDED all along: flying on the first position at altitude
    assert not [c for c in v2.commands() if c.command == M.MAV_CMD_DO_SET_MODE and c.params[1] == 6]


def test_px4_left_in_offboard_is_set_to_hold_before_arming():
    v = Vehicle()
    v.mode = PX4_OFFBOARD
    v.connect()
    v.position()
    v.home()
    v.scan()
    assert v.phase is Phase.SELECT_MODE and "selecting Hold" in v.said()
    v.mode = PX4_HOLD
    v.heartbeat()
    assert v.phase is Phase.ARMING


def test_on_finish_hold_ends_holding_in_the_autopilots_mode():
    v = Vehicle(options=MachineOptions(on_finish="hold"))
    v.offboard()
    v.fly_to_end()
    assert v.runs()[-1] is Action.HOLD
    v.done(Action.HOLD)  # accepted, but no heartbeat shows it yet: not finished (real PX4 answers first)
    assert v.phase is Phase.FINISHING and v.machine.streaming
    v.mode = PX4_HOLD
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.FINISHED and e.exit_code == ExitCode.OK and e.vehicle.startswith("holding in")


# -- refusals and missing inputs ------------------------------------------------------------------

def test_no_autopilot_is_bad_input_and_nothing_flies():
    v = Vehicle()
    v.done(Action.CONNECT, Outcome.TIMEOUT)
    e = v.machine.ending
    assert e.phase is Phase.FAILED and e.exit_code == ExitCode.BAD_INPUT and "no autopilot answered" in e.reason


def test_without_obstacle_readings_it_does_not_take_off_and_says_what_to_do():
    v = Vehicle()
    v.connect()
    v.position()
    v.home()
    for _ in range(30):
        v.event(Tick, 0.25)
        v.heartbeat(0.0)
        v.position(0.0)
    e = v.machine.ending
    assert e.phase is Phase.FAILED and e.exit_code == ExitCode.BAD_INPUT
    assert "--known-map" in e.reason and "--virtual-sensor" in e.reason and e.vehicle == "on the ground, disarmed"
    assert Action.ARM not in v.runs()


def test_arming_refused_is_asked_again_then_given_up_with_the_autopilots_reason():
    v = Vehicle()
    v.ready_to_arm()
    v.statustext("PreArm: EKF not ready", M.MAV_SEVERITY_WARNING)
    v.done(Action.ARM, Outcome.DENIED)
    v.event(Tick, 0.6)
    assert v.runs().count(Action.ARM) == 2  # ArduPilot refuses until its pre-arm checks pass
    answered = 1
    for _ in range(130):
        v.heartbeat(0.25)
        v.position(0.25)
        v.event(Tick)
        if v.machine.done:
            break
        while answered < v.runs().count(Action.ARM):  # MAVSDK answers every request, here each one refused
            v.done(Action.ARM, Outcome.DENIED)
            answered += 1
    assert v.runs().count(Action.ARM) > 3
    e = v.machine.ending
    assert e.phase is Phase.FAILED and "arming refused" in e.reason and e.vehicle == "on the ground, disarmed"


def test_take_off_refused_lands_the_armed_vehicle():
    v = Vehicle()
    v.ready_to_arm()
    v.done(Action.ARM)
    v.armed = True
    v.heartbeat()
    v.statustext("Takeoff denied: no GPS", M.MAV_SEVERITY_ERROR)
    v.done(Action.TAKEOFF, Outcome.DENIED)
    for _ in range(70):  # still on the ground 3 s on: the refusal stands (a resend's refusal would find it climbing)
        v.position()
    assert v.phase is Phase.LANDING and v.runs()[-1] is Action.LAND
    v.armed = False
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.FAILED and e.reason == "take-off refused: Takeoff denied: no GPS"


# -- in flight ------------------------------------------------------------------------------------

def test_stale_readings_hold_in_place_then_resume():
    v = Vehicle()
    v.offboard()
    for _ in range(3):
        v.fly_step()
    here = v.mission_xy()
    for _ in range(15):  # positions, no readings: stale after 0.5 s
        v.position()
    assert v.phase is Phase.HOLDING
    held = v.setpoints()[-1]
    assert (held.north_m, held.east_m) == pytest.approx(here, abs=0.01) and held.mode == "HOLD"
    v.scan()
    v.position()
    assert v.phase is Phase.FLYING and "fresh again" in v.said()
    v.fly_to_end()
    assert v.machine.record.holds and v.phase is Phase.FINISHING


def test_a_mode_change_it_did_not_ask_for_hands_the_vehicle_over_and_stops_the_stream():
    v = Vehicle()
    v.offboard()
    v.fly_step()
    v.mode = PX4_RTL  # a pilot or a ground station
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.HANDED_OVER and e.exit_code == ExitCode.FAILED and "RTL" in e.reason
    assert not v.machine.streaming
    n = len(v.out)
    v.fly_step()
    v.mode = PX4_OFFBOARD
    v.heartbeat()
    assert v.out[n:] == []  # nothing more: the companion never takes the vehicle back by itself


def test_disarmed_in_the_air_is_a_failure_not_a_landing():
    v = Vehicle()
    v.offboard()
    v.statustext("Collision with shed at x=5.0 y=9.0")
    assert "vehicle CRITICAL: Collision with shed" in v.said()  # printed when it happens
    v.armed = False
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.FAILED and "disarmed in flight" in e.reason and e.vehicle == "disarmed 9.0 m up"


def test_a_touch_seen_in_the_track_is_a_collision_in_any_phase_and_fails_the_flight():
    v = Vehicle(options=MachineOptions(on_finish="rtl"))
    v.offboard()
    v.fly_to_end()
    v.done(Action.RTL)
    assert v.phase is Phase.LANDING
    v.local[0], v.local[1] = 10.0, 9.0  # the autopilot's RTL flies straight through the shed
    v.position()
    assert "COLLISION: the vehicle touches shed" in v.said()
    v.local[0], v.local[1] = 0.0, 0.0
    v.land()
    e = v.machine.ending
    assert e.phase is Phase.FINISHED and e.exit_code == ExitCode.FAILED and "collided with shed" in e.reason
    assert v.machine.record.collisions[0].phase == "returning to launch"


def test_disarmed_high_while_returning_is_a_failure():
    v = Vehicle(options=MachineOptions(on_finish="rtl"))
    v.offboard()
    v.fly_to_end()
    v.done(Action.RTL)
    v.armed = False  # the sim disarms on a collision
    v.heartbeat()
    e = v.machine.ending
    assert e.phase is Phase.FAILED and e.exit_code == ExitCode.FAILED and "9.0 m above the ground" in e.reason


def test_a_planner_failure_holds_then_lands():
    v = Vehicle(m=mission(waypoints=[[20, 0]], world={
        "bounds": [[-10, -10], [40, 20]],
        "obstacles": [{"type": "box", "min": [10, -10], "max": [12, 20], "name": "wall"}]}))
    v.offboard()
    for _ in range(3000):
        if v.phase is Phase.LANDING:
            break
        v.fly_step()
    assert v.phase is Phase.LANDING and v.runs()[-1] is Action.LAND
    assert v.machine._landing_for.why.startswith(("the planner failed", "no progress"))
    v.land()
    e = v.machine.ending
    assert e.phase is Phase.FAILED and e.exit_code == ExitCode.FAILED and e.vehicle == "landed and disarmed"


def test_the_mission_timeout_counts_vehicle_time_and_lands():
    v = Vehicle(options=MachineOptions(timeout_s=2.0))
    v.offboard()
    for _ in range(50):
        if v.phase is Phase.LANDING:
            break
        v.position(0.1)
        v.scan()
    assert v.phase is Phase.LANDING and "did not finish within 2 s" in v.machine._landing_for.why


def test_no_progress_for_stall_s_ends_the_flight():
    v = Vehicle(options=MachineOptions(stall_s=5.0))
    v.offboard()
    for _ in range(100):  # the vehicle does not move
        if v.phase is Phase.LANDING:
            break
        v.position(0.1)
        v.scan()
    assert v.phase is Phase.LANDING and "no progress toward waypoint 1 for 5 s" in v.machine._landing_for.why


def test_a_flight_that_makes_progress_is_never_cut_short_by_default():
    long_leg = mission(waypoints=[[150, 0]], world={"bounds": [[-10, -10], [160, 20]], "obstacles": []})
    v = Vehicle(m=long_leg)
    v.offboard()
    for _ in range(20000):  # a slow vehicle: it covers half of what each setpoint asks, 0.5 m/s or less
        if v.phase is not Phase.FLYING:
            break
        sps = v.setpoints()
        x = v.local[0]
        v.local[0] = x + max(min(0.5 * (sps[-1].north_m - x), 0.025), 0.0)
        v.velocity = ((v.local[0] - x) / 0.05, 0.0)
        v.scan()
        v.position()
    assert v.t > 300.0  # far longer than the old default cap of 4 x 150 m / 5 m/s + 60 s (180 s)
    assert v.phase is Phase.FINISHING, v.machine.record.events[-3:]


@pytest.mark.parametrize("autopilot", [M.MAV_AUTOPILOT_PX4, M.MAV_AUTOPILOT_ARDUPILOTMEGA])
@pytest.mark.parametrize("feed_forward", [True, False])
def test_setpoints_carry_the_profiles_velocity_unless_position_only(autopilot, feed_forward):
    v = Vehicle(autopilot, options=MachineOptions(feed_forward=feed_forward))
    v.offboard()
    for _ in range(40):
        v.fly_step()
    flying = [sp for sp in v.setpoints() if sp.mode in ("APF", "A*")]
    assert flying
    masks = {sp.fields()["type_mask"] for sp in flying}
    if feed_forward:
        assert masks == {3520}  # position + velocity, accelerations and yaw ignored
        assert max(sp.vn_m_s for sp in flying) > 2.0  # along the path: north toward the waypoint
        assert all(math.hypot(sp.vn_m_s, sp.ve_m_s) <= v.m.vehicle.max_speed + 1e-9 for sp in flying)
    else:
        assert masks == {3576} and all(sp.vn_m_s == sp.ve_m_s == 0.0 for sp in flying)
    holds = [sp for sp in v.setpoints() if sp.mode in ("READY", "HOLD")]
    assert all(sp.vn_m_s == sp.ve_m_s == 0.0 for sp in holds)


def test_yaw_along_the_path_is_sent_when_asked():
    v = Vehicle(options=MachineOptions(yaw_along_path=True))
    v.offboard()
    for _ in range(40):
        v.fly_step()
    flying = [sp for sp in v.setpoints() if sp.mode == "APF" and sp.yaw_rad is not None]
    assert flying and {sp.fields()["type_mask"] for sp in flying} == {2496}
    assert abs(flying[-1].yaw_rad) < math.radians(60)  # the waypoint is to the north (yaw 0)


def test_on_finish_return_flies_back_to_the_start_then_lands():
    v = Vehicle(options=MachineOptions(on_finish="return"))
    v.offboard()
    v.fly_to_end(limit=4000)
    assert v.phase is Phase.FINISHING and v.runs()[-1] is Action.LAND
    assert "returning to the start" in v.said()
    assert math.dist(v.mission_xy(), v.m.start) <= 0.5 + 1e-9
    assert v.machine.record.waypoints_reached == 1
    far = max(x for _, x, _, _ in v.machine.record.track)
    assert far >= 19.5  # it got to the waypoint (20, 0) first


def test_on_finish_return_flies_to_the_nearest_rally_point_and_lands_there():
    v = Vehicle(options=MachineOptions(on_finish="return"),
                m=mission(rally_points=[{"at": [25.0, -5.0], "altitude": 10.0}]))
    v.offboard()
    v.fly_to_end(limit=4000)
    assert v.phase is Phase.FINISHING and v.runs()[-1] is Action.LAND
    said = v.said()
    assert "returning to rally point 1 (25.0, -5.0)" in said and "back at rally point 1: landing ..." in said
    assert math.dist(v.mission_xy(), (25.0, -5.0)) <= 0.5 + 1e-9


def test_rtl_warns_when_the_straight_line_home_crosses_a_known_obstacle():
    doc = {"bounds": [[-10, -10], [40, 20]],
           "obstacles": [{"type": "box", "min": [8, -1], "max": [10, 1], "name": "post", "known": True}]}
    v = Vehicle(options=MachineOptions(on_finish="rtl"), m=mission(world=doc))
    v.offboard()
    v.fly_to_end(limit=4000)
    assert "WARNING: the straight line home" in v.said() and v.runs()[-1] is Action.RTL


# -- the link -------------------------------------------------------------------------------------

def test_a_silent_vehicle_is_a_lost_link_within_the_timeout_and_streaming_never_resumes():
    v = Vehicle()
    v.offboard()
    v.fly_step()
    silent_from = v.t
    while not v.machine.done:
        v.event(Tick, 0.25)
    e = v.machine.ending
    assert e.phase is Phase.LINK_LOST and e.exit_code == ExitCode.FAILED
    assert 3.0 < v.t - silent_from <= 3.25 + 0.05  # said within the timeout (plus one tick)
    assert e.vehicle.startswith("unknown (silent); last seen airborne") and "failsafe" in e.vehicle
    assert not v.machine.streaming
    n = len(v.out)
    v.heartbeat()
    v.fly_step()
    assert v.out[n:] == []


@pytest.mark.parametrize("kind", ["nan", "inf", "absurd"])
def test_invalid_positions_are_dropped_and_counted(kind):
    v = Vehicle()
    v.offboard()
    v.fly_step()
    n = len(v.setpoints())
    bad = {"nan": math.nan, "inf": math.inf, "absurd": 1e9}[kind]
    v.feed(M.MAVLink_local_position_ned_message(int(v.t * 1000) + 50, bad, 0.0, -10.0, 0, 0, 0))
    assert len(v.setpoints()) == n and v.phase is Phase.FLYING
    assert v.machine.record.dropped["LOCAL_POSITION_NED"] == 1
    v.fly_to_end()
    assert v.phase is Phase.FINISHING


def test_invalid_readings_and_attitudes_are_dropped_and_counted():
    v = Vehicle()
    v.offboard()
    v.feed(M.MAVLink_obstacle_distance_message(0, 0, [100] * 72, 0, 20, 1500, math.nan, 0.0, M.MAV_FRAME_BODY_FRD))
    v.feed(M.MAVLink_obstacle_distance_message(0, 0, [100] * 72, 5, 1500, 20, 0.0, 0.0, M.MAV_FRAME_BODY_FRD))
    v.feed(M.MAVLink_attitude_message(0, 0.0, 0.0, math.nan, 0, 0, 0))
    assert v.machine.record.dropped == {"OBSTACLE_DISTANCE": 2, "ATTITUDE": 1}
    assert v.machine.yaw_rad == 0.0
    v.fly_to_end()
    assert v.phase is Phase.FINISHING


def test_obstacle_distance_follows_the_mavlink_rules_for_zero_and_unknown():
    from companion.flight.offboard import scan_from_obstacle_distance

    msg = wire(M.MAVLink_obstacle_distance_message(0, 0, [0, 65535, 1501, 500] + [65535] * 68, 5, 20, 1500, 0.0,
                                                   0.0, M.MAV_FRAME_BODY_FRD))
    scan = scan_from_obstacle_distance(msg)
    assert scan.ranges_m[0] == pytest.approx(0.2)  # 0: the obstacle touches the sensor
    assert math.isnan(scan.ranges_m[1])  # UINT16_MAX: unknown
    assert math.isinf(scan.ranges_m[2])  # max_distance + 1: nothing there
    assert scan.ranges_m[3] == pytest.approx(5.0)


def test_a_long_statustext_in_chunks_is_read_whole():
    v = Vehicle()
    v.offboard()
    text = "Collision with large box at x=78.5 y=28.5 alt=10.0 m: disarmed"
    for seq, k in enumerate(range(0, len(text), 50)):
        v.feed(M.MAVLink_statustext_message(M.MAV_SEVERITY_CRITICAL, text[k:k + 50].encode(), 7, seq))
    assert v.machine.record.statustexts[-1][2] == text and f"vehicle CRITICAL: {text}" in v.said()


def test_frames_from_another_system_are_ignored():
    v = Vehicle()
    v.offboard()
    other = M.MAVLink(None, srcSystem=7, srcComponent=1)
    msg = other.parse_buffer(M.MAVLink_heartbeat_message(2, 12, 129, PX4_RTL, 4, 3).pack(other))[0]
    v.machine.handle(Frame(v.t + 0.01, msg))
    assert v.phase is Phase.FLYING


# -- Ctrl-C, stdout -------------------------------------------------------------------------------

def test_ctrl_c_on_the_ground_ends_at_once():
    v = Vehicle()
    v.connect()
    v.event(Interrupt)
    e = v.machine.ending
    assert (e.phase, e.exit_code, e.vehicle) == (Phase.INTERRUPTED, ExitCode.INTERRUPTED, "on the ground, disarmed")


def test_ctrl_c_in_flight_holds_then_lands_and_a_second_leaves_the_landing_to_the_autopilot():
    v = Vehicle()
    v.offboard()
    v.fly_step()
    here = v.mission_xy()
    v.event(Interrupt)
    assert v.phase is Phase.LANDING and v.runs()[-1] is Action.LAND
    held = v.setpoints()[-1]
    assert (held.north_m, held.east_m) == pytest.approx(here, abs=0.01)
    v.event(Interrupt, 0.1)
    e = v.machine.ending
    assert (e.phase, e.exit_code) == (Phase.INTERRUPTED, ExitCode.INTERRUPTED)
    assert e.vehicle == "still landing under the autopilot's control"


def test_ctrl_c_in_flight_then_landed_is_interrupted_and_landed():
    v = Vehicle()
    v.offboard()
    v.event(Interrupt)
    v.done(Action.LAND)
    v.land()
    e = v.machine.ending
    assert (e.phase, e.exit_code, e.vehicle) == (Phase.INTERRUPTED, ExitCode.INTERRUPTED, "landed and disarmed")


def test_sigterm_in_flight_lands_as_ctrl_c_does_and_ends_143_naming_it():
    v = Vehicle()
    v.offboard()
    v.fly_step()
    v.event(Interrupt, 0.0, signal.SIGTERM)
    assert v.phase is Phase.LANDING and v.runs()[-1] is Action.LAND
    v.done(Action.LAND)
    v.land()
    e = v.machine.ending
    assert (e.phase, e.exit_code, e.vehicle) == (Phase.INTERRUPTED, ExitCode.TERMINATED, "landed and disarmed")
    assert e.reason == "interrupted (SIGTERM)"


def test_sigterm_on_the_ground_and_a_second_stop_while_landing_name_the_newest_signal():
    v = Vehicle()
    v.connect()
    v.event(Interrupt, 0.0, signal.SIGTERM)
    e = v.machine.ending
    assert (e.exit_code, e.reason) == (ExitCode.TERMINATED, "interrupted (SIGTERM) before take-off")
    v = Vehicle()
    v.offboard()
    v.event(Interrupt)  # Ctrl-C, then SIGTERM (a service manager's stop) while landing
    v.event(Interrupt, 0.1, signal.SIGTERM)
    e = v.machine.ending
    assert (e.exit_code, e.reason) == (ExitCode.TERMINATED, "interrupted (SIGTERM) again while landing")
    assert e.vehicle == "still landing under the autopilot's control"


def test_stdout_closed_changes_nothing_but_the_record():
    v = Vehicle()
    v.offboard()
    v.event(OutputClosed)
    v.fly_to_end()
    v.done(Action.LAND)
    v.land()
    assert v.machine.ending.exit_code == ExitCode.OK and v.machine.record.output_closed_t is not None


# -- the clock and the journal --------------------------------------------------------------------

def timed(ms):
    return wire(M.MAVLink_local_position_ned_message(ms, 0, 0, 0, 0, 0, 0))


def test_the_vehicle_clock_runs_at_the_vehicles_rate_and_on_when_it_is_silent():
    c = VehicleClock()
    c.observe(100.0, wire(M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)))
    assert c.now(100.5) == pytest.approx(0.5)  # before any timed frame: time since the first frame
    c.observe(101.0, timed(40_000))  # a sim at 5x, 40 s after its boot
    assert c.now(101.0) == pytest.approx(1.0)  # no jump: the time line goes on
    for k in range(1, 11):
        c.observe(101.0 + 0.2 * k, timed(40_000 + 1000 * k))
    assert c.speedup == pytest.approx(5.0)
    assert c.now(103.0) == pytest.approx(11.0)
    assert c.now(104.0) == pytest.approx(16.0)  # silent: it runs on at the vehicle's rate
    c.observe(103.1, timed(40_000 + 9_500))  # a frame overtaken by a newer one: the clock is past it
    assert c.now(103.0) == pytest.approx(11.0)


def test_setpoints_sent_to_a_silent_vehicle_do_not_count_in_the_rate():
    c = VehicleClock(1.0)
    c.observe(10.0, wire(M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)))  # the vehicle: its frames are timed
    c.observe(10.0, timed(5_000))
    assert c.send_time(10.2) == pytest.approx(0.0)  # heard 0.2 s ago: counts at the time last heard
    assert c.send_time(10.6) is None  # silent for 0.6 s: a dead autopilot must not make the stream look dense


def test_every_journal_item_round_trips_through_a_log_record():
    for item in (Tick(1.25), Interrupt(2.5), Interrupt(2.75, signal.SIGTERM), OutputClosed(3.0),
                 ActionDone(4.0, Action.LAND, Outcome.DENIED)):
        assert journal.decode(wire(journal.encode(item, item.t_s))) == item
    # the logs of before SIGTERM was handled wrote 0 for Ctrl-C; a signal the shell never journals is no record
    assert journal.decode(wire(M.MAVLink_named_value_int_message(2500, b"interrupt", 0))) == Interrupt(2.5)
    assert journal.decode(wire(M.MAVLink_named_value_int_message(2500, b"interrupt", 9))) is None
    assert journal.decode(wire(journal.encode(Run(Action.ARM), 5.0))) == Run(Action.ARM)
    assert journal.decode(timed(5)) is None


def test_a_landing_for_an_interrupt_that_ends_disarmed_in_the_air_says_both():
    """SIGTERM in flight: hold, then land; a moving obstacle runs into the landing vehicle (moving-crossing at 5x
    did). The reason said only "interrupted (SIGTERM)", hiding the disarm in the air; it now says both."""
    from companion.flight.vocabulary import Landing  # noqa: PLC0415

    m = FlightMachine(mission())
    m.phase = Phase.LANDING
    m._landing_for = Landing(Trigger.LANDED_AFTER_INTERRUPT, "interrupted (SIGTERM)")
    m.vehicle.altitude_m = 9.2
    m._go(Trigger.FELL, 20.0)
    assert m.ending.phase is Phase.FAILED and m.ending.exit_code == ExitCode.FAILED
    assert m.ending.reason.startswith("interrupted (SIGTERM); then the vehicle disarmed 9.2 m above the ground")
    assert m.ending.vehicle == "disarmed 9.2 m up"
