"""The planner's own tunables: what the mission's `planner` section (`PlannerConfig`) leaves to the planner.

The mission sets the paper's parameters (step, gains, d_0, cells, algorithm); these are the planner's, the
same for every mission: how long it tries, how much it walks in one call, how far it checks a path, and the
one acceptance radius a waypoint counts within.
"""

from __future__ import annotations

from dataclasses import dataclass

ACCEPTANCE_FLOOR_M = 0.5  # a waypoint is reached within one step of it, and never within less than this


@dataclass(frozen=True)
class Tuning:
    # steps of the reference that brought it no nearer the waypoint before the planner gives up (the hybrid
    # plans A* to the waypoint itself after half of them)
    give_up_steps: int = 600
    max_advances: int = 8  # reference steps one call may walk (offline, one a call: 1)
    horizon_steps: int = 2  # in flight the committed path reaches this many steps past the braking distance
    replan_steps: int = 3  # an A* path is checked for new blocks this many steps past the committed horizon
    # in flight, where APF meets an obstacle ahead and the vehicle is still further back than this (plus a step), the
    # A* leg starts this far back along the committed path, and the vehicle turns onto it without a stop: the room
    # covers what an autopilot carries on through the turn (PX4's 1.0 s tracking lag at the 2-2.5 m/s of a corner).
    # Measured on every shipped mission, both flavours, lockstep (docs/bench-flights.md): 2, 3 and 5 m
    switch_room_m: float = 3.0
    # the trap detector (apf.TrapDetector): an oscillation is trap_window steps that moved less than
    # trap_progress_ratio of their length and got no nearer; a stall a resultant under trap_stall_ratio of
    # the attraction
    trap_window: int = 24
    trap_progress_ratio: float = 0.3
    trap_stall_ratio: float = 0.05

    def acceptance_m(self, step_m: float) -> float:
        """How near the vehicle itself must come for a waypoint to count."""
        return max(step_m, ACCEPTANCE_FLOOR_M)


TUNING = Tuning()
