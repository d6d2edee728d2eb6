"""Range scans: the 360-degree sector layout of MAVLink's OBSTACLE_DISTANCE, and the range sensor model."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.world.geometry.index import ShapeIndex
from companion.world.geometry.shapes import Shape

UINT16_UNKNOWN = 65535  # OBSTACLE_DISTANCE: "no reading" for a sector


@dataclass(frozen=True)
class RangeScan:
    """One 360-degree scan in the body frame (FRD: angles clockwise from the nose).

    ranges_m[i] is the range at angle_offset_rad + i * increment_rad; inf means nothing within
    max_m, nan means no reading for that sector.
    """

    ranges_m: tuple[float, ...]
    increment_rad: float
    max_m: float
    min_m: float = 0.0
    angle_offset_rad: float = 0.0

    def sector_angles(self) -> np.ndarray:
        return self.angle_offset_rad + self.increment_rad * np.arange(len(self.ranges_m))

    def hit_points(self, position: Sequence[float], yaw_rad: float, only: np.ndarray | None = None) -> np.ndarray:
        """World (x north, y east) points of the sectors that saw something, shape (n, 2); `only`, a bool per
        sector, leaves out the sectors it is False for."""
        r = np.asarray(self.ranges_m, dtype=float)
        ok = np.isfinite(r) & (r >= self.min_m) & (r <= self.max_m)
        if only is not None:
            ok &= only
        if not ok.any():  # the common scan in open space: nothing seen, nothing to build
            return np.zeros((0, 2))
        bearings = yaw_rad + self.sector_angles()[ok]
        return np.column_stack([position[0] + r[ok] * np.cos(bearings), position[1] + r[ok] * np.sin(bearings)])

    def to_obstacle_distance(self) -> dict[str, object]:
        """The fields of MAVLink OBSTACLE_DISTANCE (72 uint16 in cm; max+1 = nothing in range)."""
        max_cm = int(round(self.max_m * 100))
        out = []
        for r in self.ranges_m:
            if math.isnan(r):
                out.append(UINT16_UNKNOWN)
            elif math.isinf(r) or r > self.max_m:
                out.append(max_cm + 1)
            else:
                out.append(max(int(round(r * 100)), int(round(self.min_m * 100))))
        out += [UINT16_UNKNOWN] * (72 - len(out))
        inc_deg = math.degrees(self.increment_rad)
        return {
            "distances": out,
            "increment": int(round(inc_deg)),
            "increment_f": float(inc_deg),
            "angle_offset": float(math.degrees(self.angle_offset_rad)),
            "min_distance": int(round(self.min_m * 100)),
            "max_distance": max_cm,
        }

    @classmethod
    def from_obstacle_distance(cls, distances: Sequence[int], increment: int, min_distance: int,
                               max_distance: int, increment_f: float = 0.0,
                               angle_offset: float = 0.0) -> RangeScan:
        """Decode OBSTACLE_DISTANCE: increment_f wins over increment when set (as in PX4)."""
        inc_deg = increment_f if increment_f > 0 else float(increment)
        if inc_deg <= 0:
            raise ValueError("OBSTACLE_DISTANCE has no increment")
        n = min(len(distances), int(round(360.0 / inc_deg)))
        ranges = []
        for d in distances[:n]:
            if d == 0:  # MAVLink: 0 is valid, the obstacle practically touches the sensor
                ranges.append(min_distance / 100.0)
            elif d == UINT16_UNKNOWN or d < min_distance:
                ranges.append(math.nan)
            elif d > max_distance:
                ranges.append(math.inf)
            else:
                ranges.append(d / 100.0)
        return cls(tuple(ranges), math.radians(inc_deg), max_distance / 100.0, min_distance / 100.0,
                   math.radians(angle_offset))


@functools.lru_cache(maxsize=16)
def _scan_rays(yaw_rad: float, sectors: int, rays_per_sector: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The bearings of a scan's rays and their cosines and sines, read-only: the same for every scan at one
    yaw (offline, every scan), and for every shape a scan asks."""
    inc = 2.0 * math.pi / sectors
    offsets = [inc * ((k + 0.5) / rays_per_sector - 0.5) for k in range(rays_per_sector)]
    bearings = (yaw_rad + inc * np.arange(sectors)[:, None] + np.asarray(offsets)[None, :]).ravel()
    out = bearings, np.cos(bearings), np.sin(bearings)
    for a in out:
        a.flags.writeable = False
    return out[0], (out[1], out[2])


def cast_scan(shapes: Sequence[Shape] | ShapeIndex, position: Sequence[float], yaw_rad: float, sectors: int,
              max_range: float, min_range: float = 0.0, rays_per_sector: int = 3,
              angle_offset_rad: float = 0.0) -> RangeScan:
    """The range sensor model: each sector reports the nearest of a few rays across its width."""
    inc = 2.0 * math.pi / sectors
    # only the shapes within range cast: an index hands over the few near ones without asking the rest
    pool = shapes.near(position, max_range) if isinstance(shapes, ShapeIndex) else shapes
    near = [s for s in pool if s.distance(position) <= max_range]
    if not near:  # open space, most steps of a kilometre world: nothing to cast against
        return RangeScan((math.inf,) * sectors, inc, max_range, min_range, angle_offset_rad)
    # All sectors' rays at once (numpy): the same answer as Shape.ray per ray, ~100x faster.
    bearings, directions = _scan_rays(float(yaw_rad + angle_offset_rad), int(sectors), int(rays_per_sector))
    d = np.full(bearings.shape, np.inf)
    for s in near:
        d = np.minimum(d, s.rays(position, bearings, directions))
    d = d.reshape(sectors, rays_per_sector).min(axis=1)
    ranges = tuple(np.where(d <= max_range, d, math.inf).tolist())
    return RangeScan(ranges, inc, max_range, min_range, angle_offset_rad)
