"""Latitude/longitude (WGS-84) to local north/east metres and back, about a reference point.

The projection is PX4's `MapProjection` (src/lib/geo/geo.cpp): the azimuthal equidistant projection on
a sphere of radius 6 371 000 m (PX4's CONSTANTS_RADIUS_OF_EARTH), computed in double precision. It is
the one PX4's EKF uses between GPS and LOCAL_POSITION_NED, so a point converted here about the vehicle's
global origin lands where the vehicle's own local frame puts it. Distances from the reference are exact
on that sphere; the sphere is not the WGS-84 ellipsoid (its radii of curvature differ from 6 371 km by up
to ~0.5 %), but matching the vehicle's frame is what places a mission right, and one mission is kept
within a few kilometres of its home, where the flat map the planner uses holds.

ArduPilot's EKF uses a flat-earth approximation of its own (Location::get_distance_NE: 1e-7 degree =
0.011131884502145034 m, a 6 378 100 m sphere, longitude scaled by cos(latitude)): 0.11 % longer than PX4's,
11 cm at 100 m from its origin. This module follows PX4 for both (a known gap for ArduPilot vehicles).

Pure: no I/O. Shared by the companion (mission loading, the flight's frame) and the sim (its telemetry).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

EARTH_RADIUS_M = 6371000.0  # PX4 CONSTANTS_RADIUS_OF_EARTH


@dataclass(frozen=True)
class Reference:
    """The origin of a local frame: latitude and longitude in degrees (altitude is kept by the caller)."""

    lat_deg: float
    lon_deg: float
    _lat: float = field(init=False, repr=False, compare=False)
    _lon: float = field(init=False, repr=False, compare=False)
    _sin: float = field(init=False, repr=False, compare=False)
    _cos: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lat, lon = math.radians(self.lat_deg), math.radians(self.lon_deg)
        for name, value in (("_lat", lat), ("_lon", lon), ("_sin", math.sin(lat)), ("_cos", math.cos(lat))):
            object.__setattr__(self, name, value)

    def project(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north, east) metres of a point from this reference (PX4 MapProjection::project)."""
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        sin_lat, cos_lat = math.sin(lat), math.cos(lat)
        cos_d_lon = math.cos(lon - self._lon)
        arg = min(max(self._sin * sin_lat + self._cos * cos_lat * cos_d_lon, -1.0), 1.0)
        c = math.acos(arg)
        k = c / math.sin(c) if c != 0.0 else 1.0
        north = k * (self._cos * sin_lat - self._sin * cos_lat * cos_d_lon) * EARTH_RADIUS_M
        east = k * cos_lat * math.sin(lon - self._lon) * EARTH_RADIUS_M
        return north, east

    def reproject(self, north_m: float, east_m: float) -> tuple[float, float]:
        """(lat, lon) degrees of a point north/east metres from this reference (PX4 MapProjection::reproject)."""
        x, y = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
        c = math.hypot(x, y)
        if c == 0.0:
            return self.lat_deg, self.lon_deg
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * self._sin + x * sin_c * self._cos / c)
        lon = self._lon + math.atan2(y * sin_c, c * self._cos * cos_c - x * self._sin * sin_c)
        return math.degrees(lat), _wrap_lon(math.degrees(lon))


def _wrap_lon(lon: float) -> float:
    return (lon + 180.0) % 360.0 - 180.0 if not -180.0 <= lon <= 180.0 else lon


@dataclass(frozen=True)
class Shift:
    """Points of one local frame (about `source`) in another (about `target`), through latitude/longitude.

    Between two references a few kilometres apart this is a translation to within millimetres, but not
    exactly one (the meridians converge), so it is computed point by point; identical references give
    the identity."""

    source: Reference
    target: Reference

    def __call__(self, north_m: float, east_m: float) -> tuple[float, float]:
        if self.source == self.target:
            return north_m, east_m
        return self.target.project(*self.source.reproject(north_m, east_m))


    def affine(self) -> Affine:
        """The same map as an affine one fitted at the source's origin (central differences over 100 m): 2
        multiplications a coordinate instead of ~14 us of trigonometry, for the sim's 400 Hz collision check.
        Measured against the exact map, points within 5 km: 0.4 mm off with references 1 km apart, 2 mm at 5 km."""
        h = 100.0
        (n0, e0), (nn, en), (ns, es) = self(0.0, 0.0), self(h, 0.0), self(-h, 0.0)
        (nE, eE), (nW, eW) = self(0.0, h), self(0.0, -h)
        return Affine(n0, e0, (nn - ns) / (2 * h), (nE - nW) / (2 * h), (en - es) / (2 * h), (eE - eW) / (2 * h))


@dataclass(frozen=True)
class Affine:
    """(north, east) -> (n0 + a north + b east, e0 + c north + d east)."""

    n0: float
    e0: float
    a: float
    b: float
    c: float
    d: float

    def __call__(self, north_m: float, east_m: float) -> tuple[float, float]:
        return self.n0 + self.a * north_m + self.b * east_m, self.e0 + self.c * north_m + self.d * east_m


def parse_lat_lon_alt(text: str, need_alt: bool = False) -> tuple[float, float, float | None]:
    """'LAT,LON[,ALT]' (degrees, degrees, metres AMSL) from a command line; ValueError saying what is wrong."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in ((3,) if need_alt else (2, 3)):
        raise ValueError(f"{text!r}: expected LAT,LON{',ALT' if need_alt else '[,ALT]'} (degrees, degrees, metres)")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{text!r}: LAT,LON{',ALT' if need_alt else '[,ALT]'} must be numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{text!r}: numbers must be finite")
    lat, lon = values[0], values[1]
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"{text!r}: latitude {lat:g} is not in [-90, 90]")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"{text!r}: longitude {lon:g} is not in [-180, 180]")
    return lat, lon, values[2] if len(values) == 3 else None
