"""The companion's Python API: the few names a script needs, each re-exported from the module that holds it.

Nothing here is implemented twice: `companion plan` is `run_offline`, a flight and a replay drive the same
`Planner.step`, and `companion replay` is `load_log`, `make_setup`, `rerun` and `summary`. The manual's page is
docs/api.md (a whole script: plan, step, read a log). Frame: local metres, x north, y east; time `t_s` in seconds.
The examples run from the repository's root (the shipped missions and tests/data):

**A mission**: `load_mission(path)` reads a file by its suffix (our .json, QGroundControl's .plan, Mission
Planner's .waypoints) into a validated `Mission`; `parse_mission(doc)` validates a document built in the
script. Both raise `MissionError` naming the file, the field and the value.

>>> mission = load_mission("missions/paper-fig6.json")
>>> mission.name, mission.start, mission.waypoints
('paper-fig6', (0.0, 99.0), [(99.0, 10.0)])

**Plan it offline**: `run_offline(mission)` flies an ideal point vehicle that senses the mission's true world
(what `companion plan` prints) and returns a `PlanResult`; its repr fits a screen, the lists are its fields.

>>> result = run_offline(mission)
>>> result.reached, round(result.path_length_m, 1), result.astar_runs, result.cells_expanded
(True, 144.5, 3, 2495)

**Step the planner yourself**: `Planner(mission)` takes the vehicle's position and a `RangeScan` (the
sensor's 360-degree sectors, in the body frame) at each call of `Planner.step(t_s, position, yaw_rad, scan)`
and returns a `PlannerOutput`: the next position target, the `PlannerMode` (APF, A*, DONE, FAILED), the waypoint
flown to and the committed path; `Planner.stats` (`PlannerStats`) counts A* runs, cells and mode switches.
`cast_scan(shapes, position, yaw_rad, sectors, max_range)` is the sim's sensor model, for scans of shapes.

>>> import math
>>> planner = Planner(mission)
>>> nothing = RangeScan(ranges_m=(math.inf,) * 72, increment_rad=math.radians(5), max_m=15.0)
>>> out = planner.step(0.0, mission.start, 0.0, nothing)
>>> out.mode, out.waypoint_index, planner.stats.astar_runs
(<PlannerMode.APF: 'APF'>, 0, 0)

**Read a flight log**: `load_log(path)` reads a .tlog (`LoadedLog`); `make_setup(log, None, None)` finds the
mission and the flight's options in its sidecar LOG.json (`Setup`; pass a `Mission` and where it came from
to override); `rerun(log, setup)` re-runs the flight machine on the logged inputs (`Rerun`, the check of
`companion replay --check` included); `summary(log, flight)` is the replay's summary as one JSON-able dict,
and `print_summary` prints it as `companion replay` does.

>>> log = load_log("tests/data/paper-fig6-px4.tlog")
>>> flight = rerun(log, make_setup(log, None, None))
>>> flight.ending.phase.value, flight.setpoints_differing, summary(log, flight)["flight"]["waypoints_reached"]
('finished', 0, 1)
"""

from companion.planner import Planner, PlannerMode, PlannerOutput, PlannerStats
from companion.planner.offline import PlanResult, run_offline
from companion.replay.load import LoadedLog, Setup, load_log, make_setup
from companion.replay.rerun import Rerun, rerun
from companion.replay.summary import print_summary, summary
from companion.world.geometry import RangeScan, cast_scan
from companion.world.load import load_mission
from companion.world.mission import Mission, MissionError, parse_mission

__all__ = [
    # a mission
    "Mission", "MissionError", "load_mission", "parse_mission",
    # planned offline
    "PlanResult", "run_offline",
    # the planner, stepped by the script
    "Planner", "PlannerMode", "PlannerOutput", "PlannerStats", "RangeScan", "cast_scan",
    # a flight log
    "LoadedLog", "Rerun", "Setup", "load_log", "make_setup", "print_summary", "rerun", "summary",
]
