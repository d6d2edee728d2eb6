"""The flight report and the sidecar JSON beside each log: one model, one definition of each figure.

`companion fly` builds the report from its flight machine and the setpoints its shell sent;
`companion replay` builds it again from the log (the same machine re-run on the logged inputs, the
sent setpoints read back), and `companion bench --flights` reads it. Times are vehicle seconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from companion.exitcode import ExitCode
from companion.flight.guard import MissionStep
from companion.flight.machine import FlightMachine
from companion.flight.vocabulary import MachineOptions, Phase
from companion.planner.profile import Limits, min_time_s
from companion.world import geometry

# The latency histogram's bins: one below LATENCY_MIN_S, then log-spaced, each LATENCY_BIN_RATIO wide, up to
# LATENCY_MAX_S (1,853 bins, 15 KiB, whatever the flight's length). A quantile read from it lies within 0.5 %
# (sqrt(1.01) - 1) of numpy's linear percentile of the same samples, or within LATENCY_MIN_S of it (the bottom bin).
LATENCY_BIN_RATIO = 1.01
LATENCY_MIN_S = 1e-6
LATENCY_MAX_S = 100.0
_LOG_RATIO = math.log(LATENCY_BIN_RATIO)
LATENCY_BINS = 1 + math.ceil(math.log(LATENCY_MAX_S / LATENCY_MIN_S) / _LOG_RATIO)


class LatencyHistogram:
    """Latencies (seconds) in fixed log-spaced bins, with the exact count, smallest and largest: what the report's
    p50 and p99 are read from. A list of samples grew ~7 MiB per vehicle hour (issue 23.8); this does not grow."""

    def __init__(self) -> None:
        self.counts = [0] * LATENCY_BINS
        self.n = 0
        self.min_s, self.max_s = math.inf, -math.inf

    def add(self, seconds: float) -> None:
        self.n += 1
        self.min_s, self.max_s = min(self.min_s, seconds), max(self.max_s, seconds)
        self.counts[self._bin(seconds)] += 1

    @staticmethod
    def _bin(seconds: float) -> int:
        if not seconds >= LATENCY_MIN_S:
            return 0
        return min(1 + int(math.log(seconds / LATENCY_MIN_S) / _LOG_RATIO), LATENCY_BINS - 1)

    def _order_statistic(self, k: int) -> float:
        """The k-th smallest sample (0-based): the smallest and the largest exactly, any other as its bin's
        geometric centre (the bottom bin's middle), clamped to the samples' range."""
        if k <= 0 or k >= self.n - 1:
            return self.min_s if k <= 0 else self.max_s
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen > k:
                centre = LATENCY_MIN_S * (LATENCY_BIN_RATIO ** (i - 0.5) if i else 0.5)
                return min(max(centre, self.min_s), self.max_s)
        return self.max_s

    def quantile(self, q: float) -> float | None:
        """numpy's linear percentile (q in 0..100) of the samples, within the bins' 0.5 %; None without samples."""
        if self.n == 0:
            return None
        rank = q / 100.0 * (self.n - 1)
        lo = math.floor(rank)
        low = self._order_statistic(lo)
        return low if rank == lo else low + (rank - lo) * (self._order_statistic(lo + 1) - low)


@dataclass
class SendStats:
    """The setpoints sent while the companion had the vehicle (in offboard; guarding, in each takeover), as the
    report's rate, gap and latency need them, in constant memory: their count, first and last vehicle time, the
    longest gap and the time streaming (within each stream: a guarded flight streams only in its takeovers, and
    the time the autopilot flew its mission between two is no gap), and the latency histogram."""

    count: int = 0
    first_s: float | None = None
    last_s: float | None = None
    max_gap_s: float = 0.0  # vehicle seconds between two sends of one stream, at most
    streams: int = 0  # offboard: one; guarded: one per takeover that sent any
    streaming_s: float = 0.0  # vehicle seconds from the first send to the last of each stream, summed
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)  # wall: position arrived -> first send

    def sent(self, t_s: float, new_stream: bool = False) -> None:
        if self.last_s is not None and not new_stream:
            self.max_gap_s = max(self.max_gap_s, t_s - self.last_s)
            self.streaming_s += t_s - self.last_s
        else:
            self.streams += 1
            if self.first_s is None:
                self.first_s = t_s
        self.count += 1
        self.last_s = t_s

    @property
    def rate_hz(self) -> float:
        """Sends per vehicle second while streaming (0 without two sends in a stream): over their span in
        offboard, over the takeovers' spans when guarding."""
        if self.count - self.streams < 1 or self.streaming_s <= 0.0:
            return 0.0
        return (self.count - self.streams) / self.streaming_s

    @classmethod
    def of(cls, times_s: Sequence[float]) -> SendStats:
        stats = cls()
        for t in times_s:
            stats.sent(t)
        return stats


def rate_hz(times_s: Sequence[float]) -> float:
    """Events per second over the span of their times (0 for fewer than two)."""
    return SendStats.of(times_s).rate_hz


def max_gap_s(times_s: Sequence[float]) -> float:
    return SendStats.of(times_s).max_gap_s


def percentile(values: Sequence[float], q: float) -> float | None:
    """numpy's (linear) percentile, q in 0..100; None without values. The one replay's log scan and bench use (a
    flight's latency is a `LatencyHistogram`)."""
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else None


def _round(value: float | None, digits: int) -> float | None:
    return None if value is None or not math.isfinite(value) else round(value, digits)


class LinkReport(BaseModel):
    """Link health: what came over the link from the vehicle, and what the vehicle saw of our stream."""

    model_config = ConfigDict(extra="forbid")

    signed: bool = False
    frames_received: int = 0  # accepted frames from the vehicle
    frames_sent: int = 0  # the companion's own (setpoints, commands)
    sequence_gaps: dict[str, int] = {}  # "sysid/compid" -> frames missing by MAVLink sequence number
    frames_lost: int = 0  # their sum: frames the vehicle sent that never arrived
    invalid_frames: int = 0  # garbage, bad CRCs, unknown messages
    rejected_unsigned: int = 0  # signing on: unsigned, wrongly signed or replayed frames, ignored
    dropped_telemetry: int = 0  # frames that arrived but failed the telemetry checks (the report's `dropped`)
    foreign_datagrams: int = 0
    foreign_senders: int = 0  # other addresses that sent to a udpin link
    positions_over_rate: int = 0  # positions beyond the setpoint stream's bound (drive.py), logged, not answered
    # as the vehicle saw it (the built-in sim's own record of setpoint arrivals in OFFBOARD; None elsewhere)
    vehicle_setpoints: int | None = None
    vehicle_max_setpoint_gap_s: float | None = None
    vehicle_setpoint_gaps_over_0_5_s: int | None = None
    sim: dict[str, Any] | None = None  # the built-in sim's counters: frames refused, faults injected


class DeviceCommandReport(BaseModel):
    """One device command of the mission (a gripper, servo, camera, ...) and the autopilot's answer to it."""

    model_config = ConfigDict(extra="forbid")

    command: str  # pymavlink's name and the number: MAV_CMD_DO_GRIPPER (211)
    params: list[float]
    where: str  # its item in the mission file, and the waypoints reached before it
    reached_t_s: float  # vehicle time the mission reached it (it went out then)
    tries: int
    result: str  # ACCEPTED, DENIED, UNSUPPORTED, FAILED, ...; unanswered; pending: the flight ended first


class Takeover(BaseModel):
    """One takeover of a guarded flight: when and where it began, why, how long the companion had the vehicle
    (until it was back in its mission's mode; None: it never was), the A* cells it expanded, where it handed back
    and to which item."""

    model_config = ConfigDict(extra="forbid")

    t_s: float
    began_at: tuple[float, float]  # where the vehicle was when the guard took over (mission frame, m)
    at: tuple[float, float]  # where the path was blocked (mission frame, m)
    blocked_by: str
    blocked_ahead_m: float  # along the predicted path, from the vehicle
    rejoin: tuple[float, float]
    duration_s: float | None
    cells_expanded: int | None
    handed_back_to: int | None  # the mission item set current at the hand-back (its seq on the vehicle)
    handed_back_at: tuple[float, float] | None  # where the vehicle was then (mission frame, m)


class GuardReport(BaseModel):
    """`fly --guard`: the takeovers, the items in the order the vehicle reported reaching them, and how the time
    airborne split between the autopilot's mission and the companion."""

    model_config = ConfigDict(extra="forbid")

    takeovers: list[Takeover]
    items_reached: list[int]
    in_mission_s: float
    under_companion_s: float


class FlightReport(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mission: str
    mission_file: str | None = None
    autopilot: str
    connect: str
    speedup: float  # vehicle seconds per wall second, as measured from the vehicle's clock
    exit_code: int
    ending: str  # finished, failed, handed-over, link-lost, interrupted
    reason: str | None = None
    vehicle_state: str
    reached: bool
    waypoints_reached: int
    waypoints: int
    # at each waypoint reached, in order: the vehicle's altitude then less the waypoint's, m (None: not known)
    altitude_errors_m: list[float | None] = []
    device_commands: list[DeviceCommandReport] = []  # in the order the mission reached them
    collided: bool
    collisions: list[str]
    min_clearance_m: float | None
    path_length_m: float
    flight_time_s: float
    mean_speed_m_s: float = 0.0  # path length / flight time
    max_speed_m_s: float = 0.0  # over 0.5 s of the track
    min_time_s: float | None = None  # the flown path from rest to rest at max_speed and max_acceleration
    time_ratio: float | None = None  # flight time / min_time_s: 1 is as fast as the vehicle's limits allow
    setpoint_rate_hz: float
    max_setpoint_gap_s: float
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    astar_runs: int
    cells_expanded: int
    planning_time_s: float | None = None
    mode_switches: int
    holds: int
    dropped: dict[str, int]
    foreign_datagrams: int = 0
    link: LinkReport | None = None
    output_closed: bool = False
    on_finish: str
    known_map: bool
    virtual_sensor: bool
    log: str | None = None
    log_error: str | None = None  # the log stops before the flight's end: where and why (a full disk)
    guard: GuardReport | None = None


def build_report(machine: FlightMachine, sends: SendStats, *, connect: str, speedup: float,
                 mission_file: str | None = None, planning_time_s: float | None = None, foreign_datagrams: int = 0,
                 log: str | None = None, log_error: str | None = None,
                 link: LinkReport | None = None) -> FlightReport:
    """The report of one flight: `sends` are the setpoints sent while in offboard (the drive loop's count)."""
    rec, m, e = machine.record, machine.mission, machine.ending
    track = [(x, y) for _, x, y, _ in rec.track]
    clearance = machine.obstacles.min_clearance_m  # 3D, over every position the vehicle reported armed
    stats = machine.planner.stats
    end_t = rec.fly_end_t if rec.fly_end_t is not None else (rec.track[-1][0] if rec.track else None)
    ok = e is not None and e.exit_code == ExitCode.OK
    flight_s = round(end_t - rec.fly_start_t, 3) if rec.fly_start_t is not None and end_t else 0.0
    # the same (x, y) tuples as `track`, not new ones (after an hour both lists are TRACK_KEPT long)
    flown = [xy for xy, sample in zip(track, rec.track, strict=True) if end_t is None or sample[0] <= end_t]
    length = geometry.path_length(flown)
    fastest = min_time_s(flown, Limits(m.vehicle.max_speed, m.vehicle.max_acceleration),
                         legs=_climbs(machine, rec.track)) if len(flown) > 1 else None
    return FlightReport(
        mission=m.name, mission_file=mission_file, autopilot=machine.flavour if machine.autopilot else "unknown",
        connect=connect, speedup=round(speedup, 3),
        exit_code=e.exit_code if e else 1, ending=e.phase.value if e else machine.phase.value,
        reason=e.reason if e else "the flight did not end", vehicle_state=e.vehicle if e else "unknown",
        reached=ok and e.phase is Phase.FINISHED, waypoints_reached=rec.waypoints_reached,
        waypoints=len(m.waypoints), altitude_errors_m=[_round(e, 3) for e in machine.nav.altitude_errors_m],
        device_commands=[DeviceCommandReport(command=r.name, params=list(r.command.params), where=r.where,
                                             reached_t_s=round(r.reached_t_s, 3), tries=r.tries,
                                             result=r.result or "pending") for r in rec.device_commands],
        collided=bool(rec.collisions),
        collisions=[f"{c.obstacle} at ({c.x_m:.2f}, {c.y_m:.2f}) while {c.phase}" for c in rec.collisions],
        min_clearance_m=_round(clearance, 3), path_length_m=round(geometry.path_length(track), 3),
        flight_time_s=flight_s, mean_speed_m_s=round(length / flight_s, 3) if flight_s > 0 else 0.0,
        max_speed_m_s=round(_max_speed(rec.track), 3), min_time_s=_round(fastest, 3),
        time_ratio=_round(flight_s / fastest, 3) if fastest and flight_s > 0 else None,
        setpoint_rate_hz=round(sends.rate_hz, 2), max_setpoint_gap_s=round(sends.max_gap_s, 4),
        latency_p50_ms=_round(_ms(sends.latency.quantile(50)), 3),
        latency_p99_ms=_round(_ms(sends.latency.quantile(99)), 3),
        astar_runs=stats.astar_runs, cells_expanded=stats.cells_expanded,
        planning_time_s=_round(planning_time_s, 4), mode_switches=stats.mode_switches, holds=len(rec.holds),
        dropped=dict(rec.dropped), foreign_datagrams=foreign_datagrams,
        link=None if link is None else link.model_copy(update={"dropped_telemetry": sum(rec.dropped.values())}),
        output_closed=rec.output_closed_t is not None, on_finish=machine.options.on_finish,
        known_map=machine.options.known_map, virtual_sensor=machine.options.virtual_sensor, log=log,
        log_error=log_error, guard=_guard_report(machine, end_t))


def _guard_report(machine: FlightMachine, end_t: float | None) -> GuardReport | None:
    """The guard's part of the report: its decisions (guard.py) beside the spans the machine recorded."""
    guard, rec = machine.guard, machine.record
    if guard is None:
        return None
    takeovers = []
    for k, decision in enumerate(guard.takeovers):
        began, back, cells = rec.takeovers[k] if k < len(rec.takeovers) else (decision.t_s, None, None)
        b = decision.blocked
        takeovers.append(Takeover(
            t_s=round(decision.t_s, 3), began_at=_xy(decision.vehicle_at), at=_xy(b.at), blocked_by=b.by,
            blocked_ahead_m=round(b.distance_m, 2), rejoin=(round(decision.rejoin[0], 2), round(decision.rejoin[1], 2)),
            duration_s=None if back is None else round(back - began, 3), cells_expanded=None if back is None else cells,
            handed_back_to=guard.handbacks[k].seq if k < len(guard.handbacks) else None,
            handed_back_at=_xy(guard.handbacks[k].at) if k < len(guard.handbacks) else None))
    under = sum((back if back is not None else (end_t or began)) - began for began, back, _ in rec.takeovers)
    airborne = (end_t - rec.fly_start_t) if rec.fly_start_t is not None and end_t is not None else 0.0
    return GuardReport(takeovers=takeovers, items_reached=list(machine.vehicle.items_reached),
                       in_mission_s=round(max(0.0, airborne - under), 3), under_companion_s=round(under, 3))


def _xy(p: Sequence[float]) -> tuple[float, float]:
    return round(float(p[0]), 2), round(float(p[1]), 2)


def takeover_lines(guard: GuardReport) -> list[str]:
    """The summary's line for each takeover: when, what blocked where, from where the companion flew, for how long
    and how many cells A* expanded, where and to which item it handed back."""
    out = []
    for k in guard.takeovers:
        back = ("never handed back" if k.handed_back_to is None else
                f"handed back at ({k.handed_back_at[0]:.1f}, {k.handed_back_at[1]:.1f}) to item {k.handed_back_to}")
        took = "" if k.duration_s is None else f" for {k.duration_s:.1f} s ({k.cells_expanded} cells expanded)"
        out.append(f"at {k.t_s:.1f} s: {k.blocked_by} {k.blocked_ahead_m:.1f} m ahead at ({k.at[0]:.1f}, "
                   f"{k.at[1]:.1f}), taken over at ({k.began_at[0]:.1f}, {k.began_at[1]:.1f}){took}, {back}")
    return out


def setpoints_text(r: FlightReport) -> str:
    """The summary's words for the setpoint stream: its rate and longest gap, and for a guarded flight over what
    time (its takeovers: the autopilot flew the rest itself, and the companion streamed nothing then)."""
    if r.guard is None:
        return f"setpoints {r.setpoint_rate_hz:.1f} Hz (max gap {r.max_setpoint_gap_s:.3f} s)"
    if not r.guard.takeovers:
        return "setpoints: none (the autopilot flew the whole mission itself)"
    return (f"setpoints {r.setpoint_rate_hz:.1f} Hz over the {r.guard.under_companion_s:.1f} s under the companion "
            f"(its takeovers; max gap {r.max_setpoint_gap_s:.3f} s)")


def _climbs(machine: FlightMachine, track: Sequence[tuple[float, float, float, str]]) -> list[tuple[int, float]] | None:
    """Each leg flown to a waypoint at another altitude: where on the track it ends and the least time its climb
    or descent takes at the autopilot's vertical speed limit (`min_time_s`'s legs); None: one altitude."""
    m, ends = machine.mission, machine.record.leg_ends_t
    if machine.nav.one_altitude or not ends or not track:
        return None
    z = m.vertical_limits(machine.flavour or "px4")
    legs, j = [], 0
    for k, t in enumerate(ends):
        while j < len(track) - 1 and track[j][0] < t:
            j += 1
        low, high = m.leg_band(k)
        climbs = m.altitude_of(k) >= high
        legs.append((j, (high - low) / (z.up_m_s if climbs else z.down_m_s)))
    return legs


def _max_speed(track: Sequence[tuple[float, float, float, str]], window_s: float = 0.5) -> float:
    """The highest speed over any window_s of the track (single position steps are too noisy)."""
    best, j = 0.0, 0
    for i in range(len(track)):
        while j < i and track[i][0] - track[j][0] > window_s:
            j += 1
        if j < i and track[i][0] - track[j][0] >= 0.8 * window_s:
            d = math.dist(track[i][1:3], track[j][1:3])
            best = max(best, d / (track[i][0] - track[j][0]))
    return best


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e3


class FlightSetup(BaseModel):
    """What replay needs to rebuild the flight machine exactly."""

    model_config = ConfigDict(extra="ignore")

    mission: dict[str, Any]
    mission_file: str | None = None
    rate: float | None = None  # the vehicle clock's rate when it was given (the built-in sim's speedup)
    lockstep: bool = False  # the vehicle waited for our answer to each position (rate is then 1, its guard's pace)
    options: dict[str, Any]
    # --guard: the vehicle's mission as the guard read it, each item (seq, command, point or None)
    guarded: list[tuple[int, int, tuple[float, float] | None]] | None = None

    def guarded_steps(self) -> list[MissionStep] | None:
        return None if self.guarded is None else [MissionStep(seq, c, p) for seq, c, p in self.guarded]

    def machine_options(self) -> MachineOptions:
        known = set(MachineOptions.__dataclass_fields__)
        return MachineOptions(**{k: v for k, v in self.options.items() if k in known})


class Sidecar(BaseModel):
    """`<log>.json`: the setup, and the report once the flight ended."""

    model_config = ConfigDict(extra="ignore")

    flight: FlightSetup
    report: FlightReport | None = None
