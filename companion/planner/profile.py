"""SpeedProfile: the planned path ahead as a speed at every point, and the setpoint that flies it.

The planner commits a path a few metres ahead of the vehicle (the APF steps, the A* path) and
looks no further; the vehicle must be able to stop where that path ends. Along the path, at arc
length s, the speed is the least of:

- the cruise limit:       v <= v_max
- the corner limit:       v <= sqrt(a * r) at each vertex, r the radius of the arc that rounds
                          it: the smaller of w / theta (theta the heading change over a window
                          w either side: a curve) and c / (sec(theta / 2) - 1) (an arc that cuts a
                          sharp corner by at most c: the inside of a turn round an obstacle is
                          where the obstacle is)
- the braking limit:      v(s) <= sqrt(v(s + ds)^2 + 2 a ds), from v = 0 where the path ends
- the acceleration limit: v(s + ds) <= sqrt(v(s)^2 + 2 a ds), from the vehicle's own speed

So an obstacle beside the path does not slow the vehicle; one ahead does, because the path ends
before it (the planner never commits a step into the inflated obstacle memory) or turns. The
command is the least of the profile over the next `TRACKING_LAG_S` of flight (per autopilot): the
autopilot follows a new velocity that much later, so what lies within it is reached at about the
present speed.

The setpoint is a position on the path with the profile's velocity as feed-forward. With the
feed-forward the position sits just ahead of the vehicle (the autopilot's position loop only
corrects the cross-track error); without it (position-only targets) the position leads by
v / k_p, so that a position controller with gain k_p flies at about v.

Vertically (`vertical_reference`, a mission with altitude steps): toward the leg's altitude at the least of
the autopilot's climb or descent limit and sqrt(2 a d) (a its share of the acceleration that stops the climb),
the altitude target leading the vehicle as the horizontal one does; and the 3D braking: the horizontal speed
is at most the distance left to the waypoint over the time the climb still needs (a trapezoid from the
vehicle's climb rate) plus VERTICAL_LAG_S, so the waypoint comes no sooner than its altitude.

`SpeedProfile` (the path-only part: corners and braking) is built once per planner output; the
`reference` for each position report is a projection and a few square roots. Pure Python: the
paths are a few dozen points, where numpy's per-call cost would dominate.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

from companion.world.geometry import Vec
from companion.world.mission import VerticalLimits

CORNER_WINDOW_M = 1.5  # w: the heading change at a vertex is measured this far either side
CORNER_CUT_M = 0.25  # c: how far an arc may cut a sharp corner (a quarter of the default safety margin)
# tau: how long the autopilot takes to follow a change of the commanded velocity: the command is the least of the
# profile over it. Per autopilot, from flights against the sim calibrated on their SITL builds (docs/calibration.md):
# PX4 took 1.4 s to slow from 4.8 to 3.4 m/s when asked for 1.5, and from 2.6 to 1.1 m/s in 1.2 s when asked for
# 0 (its velocity integrator still holds the cruise tilt against SIH's drag); with 0.8 s it came within 0.7 m of a
# wall it approached head-on (u-trap), with 1.0 s within 1.0 m. ArduPilot's GUIDED shaper follows a feed-forward
# that slows gradually within about 0.6 s
TRACKING_LAG_S = {"px4": 1.0, "ardupilot": 0.6}
REACTION_S = max(TRACKING_LAG_S.values())  # when the autopilot is not known (the planner's horizon)
POSITION_GAIN = 1.0  # k_p of a position-only autopilot loop (PX4 MPC_XY_P 0.95, ArduPilot ~1)
SETPOINT_LEAD_S = 0.05  # with feed-forward: the position target is where the vehicle should be this soon
# stopped (short of a sharp corner or the end): a plain position target this far on, so that the vehicle closes
# the last centimetres under the autopilot's own position loop instead of ever slower feed-forward
CREEP_M_S, CREEP_LEAD_M = 0.3, 0.5
# the command accelerates from the last speed it asked for, but never more than this above the vehicle's own:
# a vehicle held back (late setpoints pull it back, wind) is not asked for ever less, nor a blocked one for ever more
COMMAND_AHEAD_M_S = 2.0
# the profile plans with this share of max_acceleration, leaving the rest to the autopilot for its own tracking
# errors (PX4 and ArduPilot lag a commanded deceleration by ~0.3 s and overshoot a sharp turn by 1-2 m at 5 m/s)
ACCEL_SHARE = 0.7
# the feed-forward points at the path this far ahead (at least PURSUIT_MIN_M): off the path it steers back to
# it rather than flying parallel to it; and it slows by up to 75 % as the vehicle strays up to OFF_PATH_M
PURSUIT_S, PURSUIT_MIN_M, OFF_PATH_M = 0.5, 1.0, 2.0


# within this of a leg's altitude the vertical target is that altitude, with no climb feed-forward
ALTITUDE_SETTLED_M = 0.1
# 3D braking allows the autopilot this long to follow a vertical command (its climb lags the feed-forward)
VERTICAL_LAG_S = 1.0


@dataclass(frozen=True)
class Limits:
    max_speed_m_s: float
    max_accel_m_s2: float


@dataclass(frozen=True)
class Guidance:
    """What to fly now: a position on the path (x north, y east, m) and a velocity (m/s)."""

    position: Vec
    velocity: Vec
    speed_m_s: float  # the commanded speed
    heading_rad: float | None  # the path's direction there (None at the end of the path)


def project(path: Sequence[Vec], p: Sequence[float]) -> tuple[int, Vec]:
    """The nearest point of the polyline to p: (index of its segment, the point). Ties go to the last: where a
    path turns back on itself the vehicle at the turn is on the way back, not still on the way out."""
    px, py = float(p[0]), float(p[1])
    best, best_i, best_foot = math.inf, 0, (float(path[0][0]), float(path[0][1]))
    for i in range(len(path) - 1):
        (ax, ay), (bx, by) = path[i], path[i + 1]
        dx, dy = bx - ax, by - ay
        len2 = dx * dx + dy * dy
        u = 0.0 if len2 <= 0.0 else min(max(((px - ax) * dx + (py - ay) * dy) / len2, 0.0), 1.0)
        fx, fy = ax + dx * u, ay + dy * u
        d2 = (fx - px) ** 2 + (fy - py) ** 2
        if d2 <= best + 1e-12:
            best, best_i, best_foot = min(d2, best), i, (fx, fy)
    return best_i, best_foot


class SpeedProfile:
    """The corner and braking limits along one committed path (path[-1] is where it must be able to stop)."""

    def __init__(self, path: Iterable[Vec], limits: Limits, corner_cut_m: float | None = CORNER_CUT_M,
                 accel_share: float = ACCEL_SHARE, stops: Sequence[Vec] = ()):
        self.path = [(float(x), float(y)) for x, y in path] or [(0.0, 0.0)]
        self.limits = Limits(limits.max_speed_m_s, limits.max_accel_m_s2 * accel_share)
        self.corner_cut_m = corner_cut_m  # None: the curvature limit alone (the physics, no safety choice)
        self.s = [0.0]
        for a, b in zip(self.path, self.path[1:], strict=False):
            self.s.append(self.s[-1] + math.dist(a, b))
        n, a = len(self.path), self.limits.max_accel_m_s2
        v = [limits.max_speed_m_s] * n
        for k in range(1, n - 1):
            v[k] = min(v[k], self._corner_speed(k))
        v[-1] = 0.0  # beyond the end nothing is planned: be able to stop there
        for k, p in enumerate(self.path):
            if p in stops:  # the planner asks for a stop here (see Hybrid.switch_to_astar)
                v[k] = 0.0
        for k in range(n - 2, -1, -1):  # braking, backwards from the end
            v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2.0 * a * (self.s[k + 1] - self.s[k])))
        self.v = v

    @property
    def length_m(self) -> float:
        return self.s[-1]

    def point_at(self, s_m: float) -> tuple[Vec, float | None]:
        """The point s_m along the path (clamped to its ends) and the path's heading there."""
        s = min(max(s_m, 0.0), self.s[-1])
        k = self._segment(s)
        (x0, y0), (x1, y1) = self.path[k], self.path[k + 1]
        seg = self.s[k + 1] - self.s[k]
        u = (s - self.s[k]) / seg if seg > 0 else 0.0
        return (x0 + (x1 - x0) * u, y0 + (y1 - y0) * u), self._heading(k)

    def speed_at(self, s_m: float) -> float:
        """The limit between vertices: accelerating out of the one behind, braking for the one ahead."""
        s = min(max(s_m, 0.0), self.s[-1])
        k = self._segment(s)
        a = self.limits.max_accel_m_s2
        return min(self.limits.max_speed_m_s, math.sqrt(self.v[k] ** 2 + 2.0 * a * (s - self.s[k])),
                   math.sqrt(self.v[k + 1] ** 2 + 2.0 * a * (self.s[k + 1] - s)))

    def _segment(self, s: float) -> int:
        if len(self.path) < 2:
            return 0
        return min(max(bisect.bisect_right(self.s, s) - 1, 0), len(self.path) - 2)

    def _heading(self, k: int) -> float | None:
        """The direction of segment k, or of the next one with a length (None if none has)."""
        for j in range(k, len(self.path) - 1):
            (x0, y0), (x1, y1) = self.path[j], self.path[j + 1]
            if self.s[j + 1] - self.s[j] > 1e-9:
                return math.atan2(y1 - y0, x1 - x0)
        return None

    def _corner_speed(self, k: int) -> float:
        """sqrt(a r) at vertex k, r from the heading change over CORNER_WINDOW_M either side."""
        w, (px, py) = CORNER_WINDOW_M, self.path[k]
        (bx, by), _ = self.point_at(self.s[k] - w)
        (fx, fy), _ = self.point_at(self.s[k] + w)
        if (px, py) in ((bx, by), (fx, fy)):
            return math.inf
        turn = math.atan2(fy - py, fx - px) - math.atan2(py - by, px - bx)
        theta = abs(math.remainder(turn, math.tau))
        if theta < 1e-9:
            return math.inf
        r_curve = w / theta
        sec_1 = 1.0 / max(math.cos(theta / 2.0), 1e-9) - 1.0
        r_cut = self.corner_cut_m / sec_1 if sec_1 > 1e-12 and self.corner_cut_m is not None else math.inf
        return math.sqrt(self.limits.max_accel_m_s2 * min(r_curve, r_cut))

    def reference(self, position: Sequence[float], velocity: Sequence[float], feed_forward: bool = True,
                  last_speed_m_s: float | None = None, reaction_s: float = REACTION_S,
                  speed_cap_m_s: float = math.inf) -> Guidance:
        """The setpoint for a vehicle at `position` with `velocity` (m/s, x north / y east); `last_speed_m_s` is
        the speed the previous setpoint asked for, if it asked for one on this path; `speed_cap_m_s` a limit
        from elsewhere (3D braking: VerticalGuidance.speed_cap_m_s)."""
        i, foot = project(self.path, position)
        s0 = self.s[i] + math.dist(self.path[i], foot)
        heading = self._heading(i) if len(self.path) > 1 else None
        if heading is None or self.s[-1] - s0 < 1e-9:  # at the end of the path: stop there
            return Guidance(foot, (0.0, 0.0), 0.0, None)
        a = self.limits.max_accel_m_s2
        v0 = max(float(velocity[0]) * math.cos(heading) + float(velocity[1]) * math.sin(heading), 0.0)
        if last_speed_m_s is not None:
            v0 = min(max(v0, last_speed_m_s), v0 + COMMAND_AHEAD_M_S)
        v_here = min(v0, self.speed_at(s0))
        at = s0 + max(v_here, 1.0) * reaction_s
        speed = min(self.speed_at(at), math.sqrt(v_here ** 2 + 2.0 * a * (at - s0)))
        for k in range(i + 1, len(self.path)):  # the vehicle reaches what lies within the lag at this speed:
            if self.s[k] >= at:                 # no corner in that stretch may be taken faster than its limit
                break
            speed = min(speed, self.v[k])
        speed = min(speed, speed_cap_m_s)
        if speed < CREEP_M_S and v0 < 2.0 * CREEP_M_S:
            # stopped (or nearly) short of a stop or a sharp turn: a position target a little on, which the
            # autopilot closes at its own pace. Not while the vehicle still moves: to a position target d away
            # PX4 flies at 0.95 d, which brakes a coasting vehicle far less than a low velocity feed-forward does
            target, heading = self.point_at(s0 + CREEP_LEAD_M)
            return Guidance(target, (0.0, 0.0), speed, heading)
        lead = speed * (SETPOINT_LEAD_S if feed_forward else 1.0 / POSITION_GAIN)
        target, heading = self.point_at(s0 + lead)
        if heading is None or not feed_forward:
            return Guidance(target, (0.0, 0.0), speed, heading)
        off = math.dist(foot, (float(position[0]), float(position[1])))
        speed *= max(0.25, 1.0 - off / OFF_PATH_M)
        (qx, qy), _ = self.point_at(s0 + max(PURSUIT_MIN_M, speed * PURSUIT_S))
        dx, dy = qx - float(position[0]), qy - float(position[1])
        d = math.hypot(dx, dy)
        if d < 1e-9:
            return Guidance(target, (speed * math.cos(heading), speed * math.sin(heading)), speed, heading)
        return Guidance(target, (speed * dx / d, speed * dy / d), speed, heading)


@dataclass(frozen=True)
class VerticalGuidance:
    """What to fly vertically now: an altitude target (m above take-off), a climb rate feed-forward (m/s, up
    positive), and the least time the vehicle needs to reach the leg's altitude (s, 0 once there)."""

    altitude_m: float
    climb_m_s: float
    time_to_go_s: float

    def speed_cap_m_s(self, remaining_m: float) -> float:
        """3D braking: the horizontal speed that reaches the waypoint, remaining_m away, no sooner than the
        altitude (inf once the altitude is reached)."""
        if self.time_to_go_s <= 0.0:
            return math.inf
        return remaining_m / (self.time_to_go_s + VERTICAL_LAG_S)


def vertical_reference(altitude_m: float, climb_m_s: float, target_m: float, limits: VerticalLimits,
                       feed_forward: bool = True, accel_share: float = ACCEL_SHARE) -> VerticalGuidance:
    """The vertical setpoint toward a leg's altitude for a vehicle at altitude_m climbing at climb_m_s: the
    climb rate is the least of the autopilot's limit that way and the braking limit sqrt(2 a d) (a the
    acceleration that stops the climb, its share as the horizontal profile plans with); the altitude target
    leads the vehicle as the horizontal one does (SETPOINT_LEAD_S with the feed-forward, v / k_p without)."""
    error = target_m - altitude_m
    if abs(error) <= ALTITUDE_SETTLED_M:
        return VerticalGuidance(target_m, 0.0, 0.0)
    up, d = error > 0.0, abs(error)
    v_max = limits.up_m_s if up else limits.down_m_s
    a_go = (limits.accel_up_m_s2 if up else limits.accel_down_m_s2) * accel_share
    a_stop = (limits.accel_down_m_s2 if up else limits.accel_up_m_s2) * accel_share  # a climb stops pointing down
    v = min(v_max, math.sqrt(2.0 * a_stop * d))
    lead = min(d, v * (SETPOINT_LEAD_S if feed_forward else 1.0 / POSITION_GAIN))
    sign = 1.0 if up else -1.0
    t = _time_to_go_s(d, max(sign * climb_m_s, 0.0), v_max, a_go, a_stop)
    return VerticalGuidance(altitude_m + sign * lead, sign * v if feed_forward else 0.0, t)


def _time_to_go_s(d: float, v0: float, v_max: float, a_go: float, a_stop: float) -> float:
    """The least time to cover d and stop, from v0 toward the end, at most v_max, accelerating at a_go and
    braking at a_stop (a trapezoid, or a triangle when d is too short to reach v_max)."""
    v0 = min(v0, v_max)
    d_go, d_stop = (v_max ** 2 - v0 ** 2) / (2.0 * a_go), v_max ** 2 / (2.0 * a_stop)
    if d_go + d_stop <= d:
        return (v_max - v0) / a_go + (d - d_go - d_stop) / v_max + v_max / a_stop
    peak = math.sqrt(max((2.0 * d + v0 ** 2 / a_go) / (1.0 / a_go + 1.0 / a_stop), 0.0))
    if peak < v0:  # too fast to stop in d: braking at once is the best there is
        return v0 / a_stop
    return (peak - v0) / a_go + peak / a_stop


def reference(path: Sequence[Vec], position: Sequence[float], velocity: Sequence[float], limits: Limits,
              feed_forward: bool = True, last_speed_m_s: float | None = None) -> Guidance:
    """One-off: the setpoint for a vehicle at `position` on `path` (see SpeedProfile.reference)."""
    return SpeedProfile(path, limits).reference(position, velocity, feed_forward, last_speed_m_s)


def min_time_s(path: Sequence[Vec], limits: Limits, spacing_m: float = 0.5,
               legs: Sequence[tuple[int, float]] | None = None) -> float:
    """The least time a point vehicle needs for `path` from rest to rest at `limits`: the profile's
    curvature and braking limits with the acceleration limit from the start (the bench's yardstick).

    legs: where a mission's legs end on `path` (an index of it) and the least time each needs for its climb or
    descent at the vertical speed limit; a leg then takes at least that long, whatever its horizontal time
    (a vehicle can spread its climb over the whole leg, corners included: the larger of the two is the bound)."""
    src: list[int] = []  # each resampled point's place on `path`: the index of the last point at or before it

    def resampled() -> Iterator[Vec]:  # points about spacing_m apart: fewer where the track is dense, more on long legs
        last = tuple(path[0])
        src.append(0)
        yield last
        for i, p in enumerate(path[1:], start=1):
            d = math.dist(p, last)
            if d >= spacing_m:
                n = int(d // spacing_m)
                x0, y0 = last
                for k in range(1, n + 1):
                    last = (x0 + (p[0] - x0) * k / n, y0 + (p[1] - y0) * k / n)
                    src.append(i if k == n else i - 1)
                    yield last
        if math.dist(last, path[-1]) > 1e-9:
            src.append(len(path) - 1)
            yield tuple(path[-1])

    # the points go straight into the profile's own list (an hour's flight is ~30,000 of them: one list, not two)
    prof = SpeedProfile(resampled(), limits, corner_cut_m=None, accel_share=1.0)
    v, a = prof.v, limits.max_accel_m_s2  # (the profile is this function's own: its speeds are changed)
    v[0] = 0.0
    ends = iter(legs or ())
    end, vertical_s = next(ends, (None, 0.0))
    leg_t = total = 0.0  # the horizontal time of the leg so far; the legs' times before it
    for k in range(len(prof.path) - 1):
        ds = prof.s[k + 1] - prof.s[k]
        v[k + 1] = min(v[k + 1], math.sqrt(v[k] ** 2 + 2.0 * a * ds))
        if ds > 0:
            leg_t += 2.0 * ds / max(v[k] + v[k + 1], 1e-9)
        while end is not None and src[k + 1] >= end:  # the leg ends at this point
            total, leg_t = total + max(leg_t, vertical_s), 0.0
            end, vertical_s = next(ends, (None, 0.0))
    return total + max(leg_t, vertical_s)
