"""Faults the sim injects, sans-I/O and seeded: a lossy, late link, a failing sensor, a GPS glitch, a reboot.

    plan = FaultPlan(mission.faults)              # or FaultPlan(Faults(...)); FaultPlan(None): no faults
    delay = plan.downlink.decide(t_s)             # a datagram to the companion at vehicle time t_s:
                                                  #   None lost, else its delay in vehicle seconds (0: now)
    delay = plan.uplink.decide(t_s)               # a frame from the companion
    scan = plan.sensor.scan(t_s, scan)            # None in a dropout, else the scan with noise / false returns
    plan.position_offset(t_s)                     # (n, e, d) the position estimate is off by (GPS jumps)
    plan.reboot_due(t_s)                          # a FaultWindow once, when a reboot is due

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

    def scan(self, t_s: float, scan: RangeScan) -> RangeScan | None:
        self.stats.scans += 1
        if _inside(self.dropouts, t_s):
            self.stats.dropped += 1
            return None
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


class FaultPlan:
    """Every fault of one sim run (see the module docstring). FaultPlan(None) injects nothing."""

    def __init__(self, faults: Faults | None = None) -> None:
        f = faults or Faults()
        self.faults = f
        self.uplink = LinkChannel(f.uplink, f.blackouts, _rng(f.seed, "uplink"))
        self.downlink = LinkChannel(f.downlink, f.blackouts, _rng(f.seed, "downlink"))
        self.sensor = SensorFaults(f, _rng(f.seed, "sensor"))
        self._reboots = sorted(f.reboots, key=lambda w: w.at)
        self.reboots_done: list[float] = []

    @property
    def link_active(self) -> bool:
        return self.uplink.active or self.downlink.active

    def position_offset(self, t_s: float) -> tuple[float, float, float]:
        """How far the position estimate is off the truth at t_s: the sum of the jumps so far (NED, m)."""
        n = e = d = 0.0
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
