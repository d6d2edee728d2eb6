"""APF alone (`algorithm: apf`): the paper's baseline, which stays in the trap it meets (section 1.4).

Stalled or oscillating, it keeps stepping while the step is free; where the next step would enter an
obstacle it holds. The progress watch ends it: no nearer the waypoint for give_up_steps steps, it fails.
"""

from __future__ import annotations

from companion.planner.strategy import Strategy


class ApfAlone(Strategy):
    def on_reading(self, t_s: float) -> None:
        pass  # nothing planned that a reading could block: each step reads the memory afresh

    def advance(self, t_s: float) -> bool:
        if self.arrive_if_near():
            return True
        if not self.watch_progress(t_s):
            return False
        nxt, _, ahead_free = self.apf_step()
        if ahead_free:  # no way out of a trap: it steps on, stalled or oscillating, wherever the step is free
            self.planner.ref = nxt
            return True
        return False

