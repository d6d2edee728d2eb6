"""Ground truth: what really happened in the sim (trajectory, collisions, mode changes).

Kept in-process for whoever started the sim (`SimShell.truth`) and written as JSON by
`companion sim --truth FILE`. Positions are given both in local NED (relative to the spawn
point) and in the mission frame (x north, y east), so a checker needs no conversion.

Bounded, so that a long flight or a flood of refused messages cannot grow the sim's memory without end:
at most MAX_SAMPLES trajectory samples (at 10 Hz the last ~14 minutes at full rate; when full, the older
half is thinned to every other sample, so the far past gets coarser and the recent stays exact), and at
most MAX_EVENTS mode changes and STATUSTEXTs each (the first ones kept, the rest counted in `omitted`).
`dropped` counts what the autopilot refused or the shell dropped, by reason.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

MAX_SAMPLES = 8192  # ~2.5 MB of samples at most
MAX_EVENTS = 4096


@dataclass(frozen=True, slots=True)
class Sample:
    t_s: float
    north_m: float
    east_m: float
    down_m: float
    x_m: float  # mission frame
    y_m: float
    yaw_rad: float
    speed_m_s: float
    phase: str
    mode: str


@dataclass(frozen=True)
class Impact:
    t_s: float
    obstacle: str
    x_m: float  # mission frame: the vehicle's centre at contact
    y_m: float
    north_m: float  # local NED
    east_m: float
    altitude_m: float
    speed_m_s: float


@dataclass(frozen=True)
class ModeChange:
    t_s: float
    from_phase: str
    to_phase: str
    mode: str  # the flavour's mode name after the change
    reason: str


@dataclass
class SetpointArrivals:
    """When setpoints reached the autopilot (after the link's faults), as the vehicle saw it: a bounded summary.
    A gap counts from an arrival in OFFBOARD (GUIDED) to the next arrival, in whatever mode (the gap that
    tripped the offboard-loss failsafe ends in its hold)."""

    count: int = 0
    in_offboard: int = 0
    max_gap_s: float = 0.0
    max_gap_at_s: float | None = None  # when the longest gap ended
    gaps_over_0_1_s: int = 0
    gaps_over_0_5_s: int = 0
    _last_offboard_s: float | None = None

    def arrived(self, t_s: float, offboard: bool) -> None:
        self.count += 1
        self.in_offboard += offboard
        if self._last_offboard_s is not None:  # a gap that began in OFFBOARD counts, wherever it ended (a failsafe)
            gap = t_s - self._last_offboard_s
            if gap > self.max_gap_s:
                self.max_gap_s, self.max_gap_at_s = round(gap, 4), round(t_s, 4)
            self.gaps_over_0_1_s += gap > 0.1
            self.gaps_over_0_5_s += gap > 0.5
        self._last_offboard_s = t_s if offboard else None

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if not k.startswith("_")}


@dataclass
class Truth:
    autopilot: str
    mission: str
    spawn: tuple[float, float]
    sample_hz: float = 10.0
    samples: list[Sample] = field(default_factory=list)
    collisions: list[Impact] = field(default_factory=list)
    mode_changes: list[ModeChange] = field(default_factory=list)
    statustexts: list[tuple[float, int, str]] = field(default_factory=list)  # (t_s, severity, text)
    min_clearance_m: float = math.inf  # vehicle disc to the nearest standing obstacle, airborne
    setpoints: SetpointArrivals = field(default_factory=SetpointArrivals)
    dropped: Counter = field(default_factory=Counter)  # reason -> messages refused or dropped
    omitted: Counter = field(default_factory=Counter)  # list name -> entries not kept (MAX_EVENTS)
    thinned: int = 0  # samples dropped by thinning the older half (MAX_SAMPLES)
    max_samples: int = MAX_SAMPLES

    def add_sample(self, sample: Sample) -> None:
        self.samples.append(sample)
        if len(self.samples) > self.max_samples:
            half = len(self.samples) // 2
            old = self.samples[:half]
            self.samples[:half] = old[::2]
            self.thinned += len(old) - len(old[::2])

    def add_event(self, name: str, entry: Any) -> None:
        """Append to `mode_changes` or `statustexts`, or count it in `omitted` once the list holds MAX_EVENTS."""
        entries = getattr(self, name)
        if len(entries) < MAX_EVENTS:
            entries.append(entry)
        else:
            self.omitted[name] += 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["min_clearance_m"] = None if math.isinf(self.min_clearance_m) else self.min_clearance_m
        d["setpoints"] = self.setpoints.to_dict()
        d["dropped"], d["omitted"] = dict(self.dropped), dict(self.omitted)
        del d["max_samples"]
        return d

    def write_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")
