"""Faults the sim injects, sans-I/O and seeded: a lossy, late link, a failing sensor, a GPS glitch, a reboot.

    plan = FaultPlan(mission.faults)              # or FaultPlan(Faults(...)); FaultPlan(None): no faults
    delay = plan.downlink.decide(t_s)             # a datagram to the companion at vehicle time t_s:
                                                  #   None lost, else its delay in vehicle seconds (0: now)
    delay = plan.uplink.decide(t_s)               # a frame from the companion
    scan = plan.sensor.scan(t_s, scan)            # None in a dropout, else the scan with noise / false returns
    plan.position_offset(t_s, ned, lat)           # (n, e, d) the position estimate is off by (GPS jumps, faults)
    plan.reboot_due(t_s)                          # a FaultWindow once, when a reboot is due
    plan.injected.inject(unit, kind, t_s)         # MAV_CMD_INJECT_FAILURE: the MAV_RESULT PX4 answers

Everything is driven by the time it is handed (the sim's vehicle clock, never the wall), and every random
draw comes from a generator seeded with (seed, stream name), so the same seed and the same traffic give the
same losses. Loss follows Gilbert-Elliott: a good state that loses `loss` of the datagrams, a bad one that
loses `burst_loss`, and per datagram the chance `burst_enter` of going bad and `burst_exit` of recovering
(mean burst 1/burst_exit datagrams). Blackouts drop everything both ways. Times are simulated seconds since
the sim started (they run on through a reboot; the autopilot's boot time does not).
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.world.geodesy import EARTH_RADIUS_M
from companion.world.geometry import RangeScan
from companion.world.mission import Faults, FaultWindow, LinkFaults


def _inside(windows: Sequence[FaultWindow], t_s: float) -> bool:
    return any(w.at <= t_s < w.at + w.duration for w in windows)


def _rng(seed: int, stream: str) -> random.Random:
    return random.Random(f"{seed}:{stream}")  # a str seed is hashed with SHA-512: the same on every run


@dataclass
class LinkStats:
    datagrams: int = 0
    lost: int = 0  # by the random or burst loss
    blacked_out: int = 0
    delayed: int = 0


class LinkChannel:
    """One direction of the link: blackouts, Gilbert-Elliott loss, latency and jitter."""

    def __init__(self, spec: LinkFaults, blackouts: Sequence[FaultWindow], rng: random.Random) -> None:
        self.spec, self.blackouts, self.rng = spec, list(blackouts), rng
        self.bad = False
        self.stats = LinkStats()
        self.active = bool(self.blackouts) or any(
            (spec.loss, spec.burst_enter, spec.latency, spec.jitter))

    def decide(self, t_s: float) -> float | None:
        """The fate of one datagram sent at vehicle time t_s: None lost, else its delay (vehicle s)."""
        s = self.spec
        self.stats.datagrams += 1
        if _inside(self.blackouts, t_s):
            self.stats.blacked_out += 1
            return None
        if s.burst_enter > 0:
            self.bad = (self.rng.random() >= s.burst_exit) if self.bad else (self.rng.random() < s.burst_enter)
        p = s.burst_loss if self.bad else s.loss
        if p > 0 and self.rng.random() < p:
            self.stats.lost += 1
            return None
        delay = s.latency + (s.jitter * self.rng.random() if s.jitter > 0 else 0.0)
        if delay > 0:
            self.stats.delayed += 1
        return delay


WRONG_DISTANCE_M = 0.5  # PX4's FAILURE_TYPE_WRONG for the distance sensor: a reading blocked at 0.5 m
GPS_DRIFT_M_S = 0.5  # PX4's GPS drift of a vehicle at rest: 0.5 m/s north (see Injected)
# EKF2 (src/modules/ekf2/EKF/common.h): valid_timeout_max, EKF2_NOAID_TOUT's default, is how long it dead-reckons with
# no horizontal aiding before it reports the estimate invalid; reset_timeout_max is how long a rejected source may go
# unfused before the filter resets its states to it. The sim's dead-reckoning has no drift (its IMU is perfect).
DEAD_RECKON_S = 5.0
GPS_RESET_S = 7.0
# FAILURE_TYPE_DRIFT is PX4's, not yet MAVLink's: PX4-Autopilot msg/versioned/VehicleCommand.msg declares
# `uint8 FAILURE_TYPE_DRIFT = 8` (its GPS simulation drifts the fix on it), while MAVLink's common.xml, as pymavlink
# 2.4.50 builds it, ends FAILURE_TYPE at INTERMITTENT (7; FAILURE_TYPE_ENUM_END = 8). Every other type and unit is
# pymavlink's name; this one too, once a pymavlink has it.
FAILURE_TYPE_DRIFT: int = getattr(mavlink, "FAILURE_TYPE_DRIFT", 8)
DEGREE_M = math.radians(1.0) * EARTH_RADIUS_M  # one degree of latitude on PX4's sphere, m


@dataclass
class SensorStats:
    scans: int = 0
    dropped: int = 0
    false_returns: int = 0


class SensorFaults:
    """The range sensor's faults: dropouts (no reading at all), Gaussian noise, returns from nothing."""

    def __init__(self, faults: Faults, rng: random.Random) -> None:
        self.dropouts, self.noise_m, self.false_p = list(faults.sensor_dropouts), faults.sensor_noise, \
            faults.false_returns
        self.rng = rng
        self.stats = SensorStats()
        self.injected: int = mavlink.FAILURE_TYPE_OK  # MAV_CMD_INJECT_FAILURE's OFF, STUCK or WRONG (see Injected)
        self._last: RangeScan | None = None

    def scan(self, t_s: float, scan: RangeScan) -> RangeScan | None:
        self.stats.scans += 1
        if self.injected == mavlink.FAILURE_TYPE_STUCK and self._last is not None:
            return self._last  # the last reading before the fault, again and again
        if _inside(self.dropouts, t_s) or self.injected == mavlink.FAILURE_TYPE_OFF:
            self.stats.dropped += 1
            return None
        if self.injected == mavlink.FAILURE_TYPE_WRONG:  # PX4: "distance sensor wrong (blocked at 0.5m)"
            blocked_m = min(max(WRONG_DISTANCE_M, scan.min_m), scan.max_m)
            return RangeScan((blocked_m,) * len(scan.ranges_m), scan.increment_rad, scan.max_m, scan.min_m,
                             scan.angle_offset_rad)
        self._last = self._faulted(scan)
        return self._last

    def _faulted(self, scan: RangeScan) -> RangeScan:
        if not (self.noise_m > 0 or self.false_p > 0):
            return scan
        lo, hi = scan.min_m, scan.max_m
        out = []
        for r in scan.ranges_m:
            if self.false_p > 0 and self.rng.random() < self.false_p:
                self.stats.false_returns += 1
                r = self.rng.uniform(lo, hi)
            elif self.noise_m > 0 and math.isfinite(r):
                r = min(max(r + self.rng.gauss(0.0, self.noise_m), lo), hi)
            out.append(r)
        return RangeScan(tuple(out), scan.increment_rad, scan.max_m, scan.min_m, scan.angle_offset_rad)


class Injected:
    """MAV_CMD_INJECT_FAILURE as PX4's simulation answers it, for the three units the sim models.

    PX4 reads param1 as FAILURE_UNIT, param2 as FAILURE_TYPE, param3 as the instance (0: all; the sim has
    one of each), each rounded (`int(p + 0.5)`), in src/modules/simulation/failure_injection/failureInjection.cpp
    (`FailureInjection::check_failure_injections`). A type the unit does not implement is answered
    MAV_RESULT_UNSUPPORTED and changes nothing; FAILURE_TYPE_OK ends every fault of the unit. What PX4 supports,
    and what the sim does with it:

    - FAILURE_UNIT_SENSOR_GPS: OFF (PX4 publishes no GPS sample; EKF2 dead-reckons on, its estimate still valid,
      for EKF2_NOAID_TOUT = DEAD_RECKON_S, then reports it invalid: LOCAL_POSITION_NED and GLOBAL_POSITION_INT stop,
      as PX4's streams send only a valid one, and the commander's failsafe takes the vehicle, see `estimate_valid`),
      STUCK (the estimate stays where it was, the vehicle flies on), WRONG (PX4 adds 1 degree to latitude and
      longitude and skews the GPS velocity; EKF2 rejects every sample at its innovation gate, so it dead-reckons as
      for OFF, invalid after DEAD_RECKON_S, and resets to the GPS after reset_timeout_max = GPS_RESET_S: from then
      the estimate is 1 degree north and east at home and valid again), DRIFT (PX4 integrates a drifting GPS velocity,
      0.5 m/s north for a vehicle at rest and the velocity scaled plus a sideways part in motion; the sim drifts
      the estimate north at GPS_DRIFT_M_S whatever the vehicle does). GARBAGE, SLOW, DELAYED, INTERMITTENT:
      unsupported.
    - FAILURE_UNIT_SENSOR_DISTANCE_SENSOR: OFF (no readings: OBSTACLE_DISTANCE stops), STUCK (the last reading,
      repeated), WRONG (every sector reads WRONG_DISTANCE_M). The others: unsupported.
    - FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL: OFF (the autopilot sends nothing; it still listens, so an OK ends it),
      OK. The others: unsupported. PX4's failureInjection.cpp does not handle this unit and the stored sources
      of its mavlink module read for this (mavlink_receiver.cpp, mavlink_main.cpp) show no handler either, so a
      real PX4 may answer nothing: the sim follows MAVLink's definition of the unit and acknowledges it.

    Any other unit: unsupported. SYS_FAILURE_EN = 0 (PX4's default) refuses every one of them with
    MAV_RESULT_DENIED before it gets here (src/modules/mavlink/mavlink_receiver.cpp, MAV_CMD_INJECT_FAILURE);
    the autopilot checks that, and ArduPilot, which has no such command (libraries/GCS_MAVLink/GCS_Common.cpp
    falls through to MAV_RESULT_UNSUPPORTED), never calls this.
    """

    GPS_TYPES = frozenset({mavlink.FAILURE_TYPE_OK, mavlink.FAILURE_TYPE_OFF, mavlink.FAILURE_TYPE_STUCK,
                           mavlink.FAILURE_TYPE_WRONG, FAILURE_TYPE_DRIFT})
    DISTANCE_TYPES = frozenset({mavlink.FAILURE_TYPE_OK, mavlink.FAILURE_TYPE_OFF, mavlink.FAILURE_TYPE_STUCK,
                                mavlink.FAILURE_TYPE_WRONG})
    SIGNAL_TYPES = frozenset({mavlink.FAILURE_TYPE_OK, mavlink.FAILURE_TYPE_OFF})

    def __init__(self, sensor: SensorFaults) -> None:
        self.sensor = sensor
        self.gps_off = False
        self.gps_off_t_s: float | None = None  # since when no GPS sample reaches the estimator
        self.gps_stuck_t_s: float | None = None  # since when the estimate has stood still
        self.gps_wrong = False
        self.gps_wrong_t_s: float | None = None  # since when every GPS sample is a degree off
        self.gps_drift_t_s: float | None = None  # since when it drifts
        self.mavlink_signal_off = False
        self._stuck_ned: tuple[float, float, float] | None = None
        self.log: list[tuple[float, int, int, int]] = []  # (t_s, unit, type, MAV_RESULT) of each command

    def inject(self, unit: int, kind: int, t_s: float) -> int:
        """Apply one MAV_CMD_INJECT_FAILURE at vehicle time t_s; the MAV_RESULT to answer."""
        result = self._apply(unit, kind, t_s)
        self.log.append((t_s, unit, kind, result))
        return result

    def _apply(self, unit: int, kind: int, t_s: float) -> int:
        ok, unsupported = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_UNSUPPORTED
        if unit == mavlink.FAILURE_UNIT_SENSOR_GPS and kind in self.GPS_TYPES:
            if kind == mavlink.FAILURE_TYPE_OK:
                self.gps_off, self.gps_stuck_t_s, self.gps_wrong, self.gps_drift_t_s = False, None, False, None
                self.gps_off_t_s = self.gps_wrong_t_s = None
            elif kind == mavlink.FAILURE_TYPE_OFF:
                self.gps_off = True
                self.gps_off_t_s = t_s if self.gps_off_t_s is None else self.gps_off_t_s
            elif kind == mavlink.FAILURE_TYPE_STUCK:
                self.gps_stuck_t_s = t_s if self.gps_stuck_t_s is None else self.gps_stuck_t_s
            elif kind == mavlink.FAILURE_TYPE_WRONG:
                self.gps_wrong = True
                self.gps_wrong_t_s = t_s if self.gps_wrong_t_s is None else self.gps_wrong_t_s
            else:
                self.gps_drift_t_s = t_s if self.gps_drift_t_s is None else self.gps_drift_t_s
            return ok
        if unit == mavlink.FAILURE_UNIT_SENSOR_DISTANCE_SENSOR and kind in self.DISTANCE_TYPES:
            self.sensor.injected = kind
            return ok
        if unit == mavlink.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL and kind in self.SIGNAL_TYPES:
            self.mavlink_signal_off = kind == mavlink.FAILURE_TYPE_OFF
            return ok
        return unsupported

    def estimate_valid(self, t_s: float) -> bool:
        """Whether EKF2 reports its horizontal estimate valid at t_s: not once it has dead-reckoned DEAD_RECKON_S with
        no GPS fused (OFF; WRONG until it resets to the wrong GPS at GPS_RESET_S)."""
        if self.gps_off_t_s is not None and t_s - self.gps_off_t_s >= DEAD_RECKON_S:
            return False
        return not (self.gps_wrong_t_s is not None and DEAD_RECKON_S <= t_s - self.gps_wrong_t_s < GPS_RESET_S
                    and self.gps_off_t_s is None)

    def _wrong_fused(self, t_s: float) -> bool:
        """The estimate has been reset to the wrong GPS (GPS_RESET_S after WRONG, while the GPS is on)."""
        return (self.gps_wrong_t_s is not None and t_s - self.gps_wrong_t_s >= GPS_RESET_S
                and self.gps_off_t_s is None)

    def gps_offset(self, t_s: float, true_ned: tuple[float, float, float],
                   home_lat_deg: float) -> tuple[float, float, float]:
        """(n, e, d) m the injected GPS faults put the estimate off the truth at t_s (the vehicle at true_ned)."""
        n = e = d = 0.0
        if self.gps_stuck_t_s is not None:
            if self._stuck_ned is None:
                self._stuck_ned = true_ned  # the first position asked for after the fault: where it sticks
            n, e, d = (s - t for s, t in zip(self._stuck_ned, true_ned, strict=True))
        else:
            self._stuck_ned = None
        if self._wrong_fused(t_s):
            n, e = n + DEGREE_M, e + DEGREE_M * math.cos(math.radians(home_lat_deg))
        if self.gps_drift_t_s is not None:
            n += GPS_DRIFT_M_S * max(0.0, t_s - self.gps_drift_t_s)
        return n, e, d


class FaultPlan:
    """Every fault of one sim run (see the module docstring). FaultPlan(None) injects nothing."""

    def __init__(self, faults: Faults | None = None) -> None:
        f = faults or Faults()
        self.faults = f
        self.uplink = LinkChannel(f.uplink, f.blackouts, _rng(f.seed, "uplink"))
        self.downlink = LinkChannel(f.downlink, f.blackouts, _rng(f.seed, "downlink"))
        self.sensor = SensorFaults(f, _rng(f.seed, "sensor"))
        self.injected = Injected(self.sensor)  # MAV_CMD_INJECT_FAILURE's, from the link at run time
        self._reboots = sorted(f.reboots, key=lambda w: w.at)
        self.reboots_done: list[float] = []

    @property
    def link_active(self) -> bool:
        return self.uplink.active or self.downlink.active

    def position_offset(self, t_s: float, true_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
                        home_lat_deg: float = 0.0) -> tuple[float, float, float]:
        """How far the position estimate is off the truth at t_s (NED, m): the sum of the jumps so far and
        the GPS faults injected over MAVLink (Injected), for a vehicle at true_ned."""
        n, e, d = self.injected.gps_offset(t_s, true_ned, home_lat_deg)
        for j in self.faults.position_jumps:
            if t_s >= j.at:
                n, e, d = n + j.offset[0], e + j.offset[1], d + j.offset[2]
        return n, e, d

    def reboot_due(self, t_s: float) -> FaultWindow | None:
        """The next reboot once its time has come (each is handed out once)."""
        if self._reboots and t_s >= self._reboots[0].at:
            self.reboots_done.append(t_s)
            return self._reboots.pop(0)
        return None

    def stats(self) -> dict[str, Any]:
        return {"uplink": vars(self.uplink.stats).copy(), "downlink": vars(self.downlink.stats).copy(),
                "sensor": vars(self.sensor.stats).copy(), "reboots": list(self.reboots_done)}


@dataclass(order=True)
class _Item:
    due_s: float
    order: int
    payload: Any = field(compare=False)


class DelayLine:
    """Items held until a vehicle time (a late datagram): push(due, item), then pop_due(t) in due order."""

    def __init__(self) -> None:
        self._heap: list[_Item] = []
        self._order = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, due_s: float, payload: Any) -> None:
        heapq.heappush(self._heap, _Item(due_s, next(self._order), payload))

    def next_due_s(self) -> float | None:
        return self._heap[0].due_s if self._heap else None

    def pop_due(self, t_s: float) -> list[Any]:
        out = []
        while self._heap and self._heap[0].due_s <= t_s:
            out.append(heapq.heappop(self._heap).payload)
        return out


def merged(base: Faults | None, **overrides: Any) -> Faults | None:
    """A mission's faults with the command line's on top (keys of Faults; uplink/downlink as dicts, merged)."""
    given = {k: v for k, v in overrides.items() if v not in (None, [], {})}
    if not given:
        return base
    doc = (base or Faults()).model_dump()
    for key, value in given.items():
        if key in ("uplink", "downlink"):
            doc[key] = {**doc[key], **value}
        elif isinstance(value, list):
            doc[key] = doc[key] + value
        else:
            doc[key] = value
    return Faults.model_validate(doc)
