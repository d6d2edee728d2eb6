"""VehicleState: what the companion knows of the vehicle, each frame decoded once.

As mavutil turns each HEARTBEAT into per-system state once, `take` reads a frame of the autopilot the flight
follows (the first one heard) and keeps its facts: armed, the mode and whether it flies offboard targets,
the position and home, the readings, the autopilot's texts; and answers the questions the flight machine
asks of them: is it positioned, did it reboot, did its position jump, was the link silent.

The mission frame is anchored to what does not move between flights: the origin of the autopilot's local
NED (its EKF origin, set where it booted; the built-in sim's is its spawn point), not where the vehicle arms
nor its home (PX4 and ArduPilot move their home to wherever they arm, so after a flight that landed elsewhere
the home is not the mission's start).
Mission point = local NED + mission start; heights are above where the vehicle armed. A mission with a
`home` (a place on the map) is instead placed where it is on the map: local NED is converted through
latitude/longitude about the vehicle's global origin (GPS_GLOBAL_ORIGIN, else derived from HOME_POSITION) to
the mission's frame about its home (companion/world/geodesy.py, PX4's projection), so it flies where it was
drawn. Either way a vehicle that stands elsewhere than the start flies from where it stands (as a mission from
QGroundControl does: the first leg begins where the vehicle is), and one outside the mission's bounds is
refused before arming (its setpoints are kept inside them, and the autopilot's geofence round them would fire).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.flight.offboard import (
    AUTOPILOT_COMPONENT,
    is_armed,
    is_autopilot_heartbeat,
    is_offboard_mode,
    mode_name,
    scan_from_distance_sensor,
    scan_from_obstacle_distance,
    scan_in_body_frame,
    valid_position,
    valid_yaw,
)
from companion.link.clock import REBOOT_S, TIMED
from companion.link.statustext import StatusTextReader
from companion.world import geodesy
from companion.world.geometry import RangeScan
from companion.world.mission import Mission

GROUND_M = 1.0  # a disarm below this height above the take-off point is a landing
SILENCE_S = 0.5  # vehicle seconds without a heartbeat or position that count as a silence of the link
RECENT_SILENCE_S = 3.0  # a mode change this soon after a silence is the vehicle's link-loss failsafe
REBOOT_GAP_S = 1.0  # silent this long, then disarmed: the autopilot rebooted
# the position may differ from where its last position and velocity put it by this much (m) plus what
# max_acceleration allows in the time between (a GPS glitch or an estimator reset jumps further)
JUMP_M = 2.0
START_M = 2.0  # a vehicle this near the mission's start arms at it: nothing to say (hover wander, GPS drift)
JUMP_CHECK_S = 1.0  # positions further apart than this (vehicle s) are not compared: nothing to predict from
BOOTING = (mavlink.MAV_STATE_BOOT,)  # (UNINIT is 0, what a careless sender leaves in the field)
# what each kind of frame of the autopilot's is read with (the others are not the flight's)
READERS = {"LOCAL_POSITION_NED": "_take_position", "ATTITUDE": "_take_attitude", "HOME_POSITION": "_take_home",
           "GPS_GLOBAL_ORIGIN": "_take_origin", "OBSTACLE_DISTANCE": "_take_reading",
           "DISTANCE_SENSOR": "_take_reading", "STATUSTEXT": "_take_statustext",
           "MISSION_CURRENT": "_take_mission_current", "MISSION_ITEM_REACHED": "_take_item_reached"}


class Silence(NamedTuple):
    """The last silence of the link: when it ended (our time line) and how long it was."""

    ended_t_s: float
    seconds: float


class VehicleState:
    """The facts of one vehicle, from its frames. Positions: local NED as the autopilot gives it (`position_local`),
    the mission frame (x north, y east) once armed (`position`)."""

    def __init__(self, mission: Mission, readings: bool = True):
        self.start, self.home_on_map, self.bounds = mission.start, mission.home, mission.world.bounds
        self.max_acceleration = mission.vehicle.max_acceleration
        self.readings = readings  # False: the vehicle's obstacle readings are not used (--virtual-sensor)
        self.sysid: int | None = None
        self.autopilot: int | None = None
        self.heartbeat = None
        self.armed = False
        self.mode = "?"
        self.position_local: tuple[float, float, float] | None = None
        self.velocity: tuple[float, float] = (0.0, 0.0)  # m/s, x north / y east
        self.climb_m_s = 0.0  # m/s, up positive
        self.yaw_rad = 0.0
        self.tag = 0  # time_boot_ms of the newest position
        # local NED of the mission's start (x, y, fixed before arming) and of the ground it armed on (z)
        self.anchor: tuple[float, float, float] | None = None
        self.start_local: tuple[float, float] | None = None  # local NED of the mission's start, once fixed
        self.position: tuple[float, float] | None = None  # mission frame
        self.altitude_m = 0.0  # above the take-off point
        self.flew = False  # ever above GROUND_M
        self.home = False
        self.home_geo: tuple[float, float, float, float] | None = None  # HOME_POSITION: lat, lon deg, x, y m
        self.home_z_local = 0.0  # HOME_POSITION's z, local NED (m)
        self.origin_geo: tuple[float, float] | None = None  # GPS_GLOBAL_ORIGIN: lat, lon deg
        self.epoch_s: float | None = None  # the autopilot's boot time less our time line, at its first position
        self.heard_t: float | None = None  # last HEARTBEAT or position from the autopilot
        self.silence: Silence | None = None
        self.reading: tuple[RangeScan, bool] | None = None  # the newest obstacle reading, in the body frame or not
        self.statustext: tuple[int, str] | None = None  # the newest whole text: severity, text
        self.rebooted: str | None = None  # how its clock showed a restart
        self.mission_current: int | None = None  # MISSION_CURRENT's seq
        self.items_reached: list[int] = []  # MISSION_ITEM_REACHED's seqs, in order (the guard's report)
        self._boot_ms: int | None = None  # the autopilot's newest time_boot_ms
        self._last_fix: tuple[int, tuple[float, float], tuple[float, float]] | None = None  # boot ms, local xy, v
        self._statustexts = StatusTextReader()
        self._geo: tuple[geodesy.Shift, geodesy.Shift] | None = None  # (local -> mission, mission -> local)

    # -- decoding -----------------------------------------------------------------------------------

    def take(self, msg, dropped: Counter) -> str | None:
        """Read one frame. Returns what it is news of for the flight: "HEARTBEAT" and "LOCAL_POSITION_NED" (read
        them with `take_heartbeat` and `take_position`), "REBOOTED" (`rebooted` says how), "HOME_POSITION",
        "READING" (`reading`), "STATUSTEXT" (`statustext`, whole); None: not the vehicle's, kept or dropped."""
        kind = msg.get_type()
        if self.sysid is None and is_autopilot_heartbeat(msg):
            self.sysid, self.autopilot = msg.get_srcSystem(), int(msg.autopilot)  # the first autopilot heard
        if msg.get_srcSystem() != self.sysid:
            return None
        if kind == "HEARTBEAT":
            return kind if is_autopilot_heartbeat(msg, self.sysid) else None
        if msg.get_srcComponent() != AUTOPILOT_COMPONENT and kind != "OBSTACLE_DISTANCE":
            return None  # a camera or gimbal of the same system: not the vehicle's state
        if kind in TIMED and self._clock_went_back(int(msg.time_boot_ms)):
            return "REBOOTED"
        read = READERS.get(kind)
        return None if read is None else getattr(self, read)(msg, dropped)

    def _take_position(self, msg, dropped: Counter) -> str | None:
        if valid_position(msg):
            return "LOCAL_POSITION_NED"
        dropped["LOCAL_POSITION_NED"] += 1
        return None

    def _take_attitude(self, msg, dropped: Counter) -> None:
        if valid_yaw(msg):
            self.yaw_rad = float(msg.yaw)
        else:
            dropped["ATTITUDE"] += 1

    def _take_home(self, msg, dropped: Counter) -> str:
        self.home = True
        self.home_z_local = float(msg.z)  # the ground the vehicle armed on (both autopilots move home there)
        if msg.latitude or msg.longitude:  # 0, 0: a home without GPS
            self.home_geo = (msg.latitude * 1e-7, msg.longitude * 1e-7, float(msg.x), float(msg.y))
        return "HOME_POSITION"

    def _take_origin(self, msg, dropped: Counter) -> None:
        if msg.latitude or msg.longitude:
            self.origin_geo = (msg.latitude * 1e-7, msg.longitude * 1e-7)

    def _take_reading(self, msg, dropped: Counter) -> str | None:
        kind = msg.get_type()
        if not self.readings:
            return None
        scan = scan_from_obstacle_distance(msg) if kind == "OBSTACLE_DISTANCE" else scan_from_distance_sensor(msg)
        if scan is None:
            if kind == "OBSTACLE_DISTANCE":  # a downward DISTANCE_SENSOR is no reading, not a bad one
                dropped[kind] += 1
            return None
        self.reading = (scan, scan_in_body_frame(msg))
        return "READING"

    def _take_mission_current(self, msg, dropped: Counter) -> None:
        self.mission_current = int(msg.seq)  # the item its own mission flies to (the guard's)

    def _take_item_reached(self, msg, dropped: Counter) -> None:
        seq = int(msg.seq)
        if not self.items_reached or self.items_reached[-1] != seq:  # PX4 repeats it (MissionBase's reached flag)
            self.items_reached.append(seq)

    def _take_statustext(self, msg, dropped: Counter) -> str | None:
        text = self._statustexts.read(msg)  # whole and printable: the vehicle's words reach the user's terminal
        if text is None:
            return None  # more chunks to come
        self.statustext = (int(msg.severity), text)
        return "STATUSTEXT"

    def take_heartbeat(self, hb) -> tuple[bool, bool]:
        """The autopilot's heartbeat: whether it was armed before, and whether its mode changed."""
        was_armed, old_mode = self.armed, self.mode
        self.armed, self.mode, self.heartbeat = is_armed(hb), mode_name(hb), hb
        return was_armed, self.mode != old_mode

    def take_position(self, msg, t: float) -> float | None:
        """A valid LOCAL_POSITION_NED that arrived at t; returns how far it jumped (`_jumped`)."""
        local = (float(msg.x), float(msg.y), float(msg.z))
        if self.epoch_s is None:
            self.epoch_s = msg.time_boot_ms * 1e-3 - t
        jump = self._jumped(int(msg.time_boot_ms), (local[0], local[1]), (float(msg.vx), float(msg.vy)))
        self.position_local = local
        self.velocity = (float(msg.vx), float(msg.vy))
        self.climb_m_s = -float(msg.vz)
        return jump

    def place(self, tag: int) -> None:
        """The newest position in the mission frame (once anchored)."""
        local = self.position_local
        self.position, self.altitude_m = self.to_mission(local[0], local[1]), self.anchor[2] - local[2]
        self.flew = self.flew or self.altitude_m >= GROUND_M
        self.tag = tag

    # -- facts --------------------------------------------------------------------------------------

    @property
    def flavour(self) -> str:
        return "ardupilot" if self.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"

    @property
    def offboard(self) -> bool:
        """In the mode that flies the companion's targets (PX4 OFFBOARD, ArduPilot GUIDED)."""
        return is_offboard_mode(self.heartbeat)

    @property
    def armable_mode(self) -> bool:
        """PX4 refuses to arm in OFFBOARD; MAVSDK's arm() would take ArduPilot from LAND to BRAKE, not armable."""
        return (self.flavour == "px4") != self.offboard

    def positioned(self) -> bool:
        """A position estimate and a home; a mission on the map needs the vehicle's latitude and longitude too."""
        placed = self.home_on_map is None or self.home_geo is not None
        return self.home and placed and self.position_local is not None

    @property
    def low(self) -> bool:
        """Near the ground it took off from (or never armed)."""
        return self.anchor is None or self.altitude_m < GROUND_M

    def heard(self, t: float, watch: bool, timeout_s: float) -> float | None:
        """A heartbeat or a position at t: the link is alive, unless it was silent longer than timeout_s. Returns
        how long it was silent before, when that is a silence (watch: the flight counts silences now)."""
        gap = None if self.heard_t is None else t - self.heard_t
        if gap is not None and gap > SILENCE_S and watch:
            self.silence = Silence(t, gap)
            if gap > timeout_s:
                return gap
        else:
            gap = None
        self.heard_t = t
        return gap

    def recently_silent(self, t: float) -> bool:
        return self.silence is not None and t - self.silence.ended_t_s <= RECENT_SILENCE_S

    def reboot_shown(self, hb, t: float) -> str | None:
        """How this heartbeat shows the autopilot restarted (None: it does not): it says it is booting, or it fell
        silent and came back disarmed."""
        if self.heartbeat is None:
            return None
        silent = self.silence is not None and self.silence.ended_t_s == t and self.silence.seconds >= REBOOT_GAP_S
        if hb.system_status in BOOTING:
            return "its heartbeat says it is booting"
        if self.armed and not is_armed(hb) and silent:
            return f"it fell silent for {self.silence.seconds:.1f} s and came back disarmed"
        return None

    def _clock_went_back(self, boot_ms: int) -> bool:
        """The autopilot's clock went back further than any reordering explains: it restarted."""
        last, self._boot_ms = self._boot_ms, max(boot_ms, self._boot_ms or 0)
        if last is None or boot_ms >= last - REBOOT_S * 1e3:
            return False
        self._boot_ms = boot_ms
        self.rebooted = f"its boot time went back from {last / 1e3:.1f} s to {boot_ms / 1e3:.1f} s"
        return True

    def _jumped(self, boot_ms: int, xy: tuple[float, float], v: tuple[float, float]) -> float | None:
        """How far this position lies from where the last one and its velocity put the vehicle, when that is more
        than the vehicle's acceleration allows (None: a plausible move, or nothing to compare with)."""
        last, self._last_fix = self._last_fix, (boot_ms, xy, v)
        if last is None:
            return None
        dt = (boot_ms - last[0]) * 1e-3
        if not 0.0 < dt <= JUMP_CHECK_S:
            return None
        (x0, y0), (vx, vy) = last[1], last[2]
        miss = math.hypot(xy[0] - x0 - vx * dt, xy[1] - y0 - vy * dt)
        return miss if miss > JUMP_M + self.max_acceleration * dt * dt else None

    # -- the mission frame --------------------------------------------------------------------------

    def fix_frame(self) -> str | None:
        """Before arming: fix the mission frame (the vehicle's local origin, placed on the map for a mission with a
        home) and say why the vehicle may not take off where it stands (None: it may)."""
        if self.home_on_map is not None:
            h = self.home_on_map
            if self.origin_geo is not None:
                origin = geodesy.Reference(*self.origin_geo)
            else:  # HOME_POSITION's x, y are home in the local frame: the origin is that far back from it
                lat, lon, x, y = self.home_geo
                origin = geodesy.Reference(*geodesy.Reference(lat, lon).reproject(-x, -y))
            home = geodesy.Reference(h.lat, h.lon)
            self._geo = (geodesy.Shift(origin, home), geodesy.Shift(home, origin))
            self.start_local = self.to_local(*self.start)
        else:
            self.start_local = (0.0, 0.0)
        x, y = self.to_mission(self.position_local[0], self.position_local[1])
        (sx, sy), ((x0, y0), (x1, y1)) = self.start, self.bounds
        if x0 <= x <= x1 and y0 <= y <= y1:
            return None
        return (f"the vehicle stands at ({x:.1f}, {y:.1f}) in the mission's frame, {math.dist((x, y), (sx, sy)):.1f} m "
                f"from its start ({sx:g}, {sy:g}) and outside its bounds {[[x0, y0], [x1, y1]]}: not arming "
                f"(bring it back inside, or {self._start_remedy()})")

    def _start_remedy(self) -> str:
        if self.home_on_map is not None:
            return "move the mission's home: the mission is placed on the map about it"
        return "restart the autopilot where the mission starts: its local origin is the mission's start"

    def anchor_here(self) -> list[str]:
        """Armed: heights count from here (the frame was fixed before arming); where the vehicle armed, in words,
        when that is not the start."""
        self.anchor = (*self.start_local, self.position_local[2])
        x, y = self.to_mission(self.position_local[0], self.position_local[1])
        (sx, sy) = self.start
        off_m = math.dist((x, y), (sx, sy))
        if self.home_on_map is not None:
            h = self.home_on_map
            return [f"the mission is placed on the map about its home ({h.lat:.7f}, {h.lon:.7f}); the vehicle armed "
                    f"at ({x:.1f}, {y:.1f}) in its frame, {off_m:.1f} m from the start"]
        if off_m <= START_M:
            return []
        return [f"the vehicle armed at ({x:.1f}, {y:.1f}) in the mission's frame (its start is the autopilot's local "
                f"origin), {off_m:.1f} m from the start: the first leg flies from there"]

    def anchor_at_home(self) -> None:
        """Found armed (`companion guard`: someone else armed it): heights count from its home, where it armed."""
        self.anchor = (*self.start_local, self.home_z_local)

    def to_mission(self, north_m: float, east_m: float) -> tuple[float, float]:
        """A point of the vehicle's local NED in the mission frame (once the frame is fixed)."""
        if self._geo is not None:
            return self._geo[0](north_m, east_m)
        (sx, sy), (ox, oy) = self.start, self.start_local
        return north_m - ox + sx, east_m - oy + sy

    def to_local(self, x: float, y: float) -> tuple[float, float]:
        """A point of the mission frame in the vehicle's local NED (once the frame is fixed)."""
        if self._geo is not None:
            return self._geo[1](x, y)
        (sx, sy), (ox, oy) = self.start, self.start_local
        return x - sx + ox, y - sy + oy
