"""Mission files: the shipped ones load, the schema is the model's, bad input exits 2 with a clear message."""

import json
import os
import random
import subprocess
import sys

import pytest

from companion.commands.cli import main
from companion.world.load import load_mission
from companion.world.mission import MissionError, json_schema, parse_mission
from tests.conftest import MISSIONS, ROOT

SHIPPED = sorted(MISSIONS.glob("*.json"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_missions_load(path):
    mission = load_mission(path)
    assert mission.name == path.stem
    assert mission.waypoints


def test_published_schema_is_generated_from_the_model():
    published = json.loads((MISSIONS / "schema" / "mission.schema.json").read_text())
    assert published == json_schema()


def test_defaults_are_the_papers_where_it_gives_them():
    m = load_mission(MISSIONS / "paper-fig6.json")
    assert m.planner.step == 0.5 and m.planner.attraction_gain == 2.0
    assert m.sensor.sectors == 72
    assert tuple(m.start) == (0, 99) and tuple(m.waypoints[0]) == (99, 10)


def test_low_obstacle_is_no_obstacle_at_altitude():
    m = load_mission(MISSIONS / "forest.json")
    names = [s.name for s in m.shapes()]
    assert "low shed" not in names and len(names) == len(m.world.obstacles) - 1


def test_known_map_marks_every_obstacle_known():
    m = load_mission(MISSIONS / "paper-fig6.json")
    assert m.shapes(known_only=True) == []
    assert len(m.with_known_map().shapes(known_only=True)) == 1


def fig6():
    return json.loads((MISSIONS / "paper-fig6.json").read_text())


def with_obstacle(obstacle):
    doc = fig6()
    doc["world"]["obstacles"].append(obstacle)
    return doc


def moving(center=(40, 40), known=False, **motion):
    """fig6 with a circle that moves: by default at a constant velocity of 1 m/s north."""
    motion = {"velocity": [1, 0], **motion}
    return with_obstacle({"type": "circle", "center": list(center), "radius": 2, "known": known,
                          "motion": {k: v for k, v in motion.items() if v is not None}})


def set_in(doc, path, value):
    target = doc
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return doc


BAD = {
    "wrong type": (set_in(fig6(), ["altitude"], "high"), "$.altitude", '"high"'),
    "missing field": ({k: v for k, v in fig6().items() if k != "world"}, "$.world", "required"),
    "point with 3 coordinates": (set_in(fig6(), ["start"], [0, 99, 5]), "$.start", "[0, 99, 5]"),
    "unknown obstacle type": (with_obstacle({"type": "cone", "center": [5, 5]}), "$.world.obstacles[1]",
                              "unknown obstacle type"),
    "negative radius": (with_obstacle({"type": "circle", "center": [40, 40], "radius": -2}),
                        "$.world.obstacles[1].radius", "-2"),
    "box min above max": (with_obstacle({"type": "box", "min": [10, 10], "max": [5, 20]}),
                          "$.world.obstacles[1]", "must be below max"),
    "polygon of 2 points": (with_obstacle({"type": "polygon", "points": [[1, 1], [2, 2]]}),
                            "$.world.obstacles[1].points", "at least 3"),
    "inverted bounds": (set_in(fig6(), ["world", "bounds"], [[105, 105], [-5, -5]]), "$.world.bounds",
                        "inverted"),
    "zero step": (set_in(fig6(), ["planner", "step"], 0), "$.planner.step", "greater than or equal to 0.01"),
    "step below the floor": (set_in(fig6(), ["planner", "step"], 1e-300), "$.planner.step", "1e-300"),
    "cell below the floor": (set_in(fig6(), ["planner", "cell_size"], 1e-300), "$.planner.cell_size",
                             "greater than or equal to 0.01"),
    "bounds of 1e308": (set_in(fig6(), ["world", "bounds"], [[-5, -5], [1e308, 105]]), "$.world.bounds[1][0]",
                        "less than or equal to 1000000"),
    "a world too large for the grid": (set_in(fig6(), ["world", "bounds"], [[-1e6, -1e6], [1e6, 1e6]]),
                                       "$.world.bounds", "1.6e+13 grid cells"),
    "gain of 1e308": (set_in(fig6(), ["planner", "attraction_gain"], 1e308), "$.planner.attraction_gain",
                      "less than or equal to 1000"),
    "repulsion of 1e308": (set_in(fig6(), ["planner", "repulsion_gain"], 1e308), "$.planner.repulsion_gain",
                           "1e+308"),
    "a waypoint at 1e7 m": (set_in(fig6(), ["waypoints"], [[1e7, 10]]), "$.waypoints[0][0]", "10000000"),
    "a circle of radius 1e9": (with_obstacle({"type": "circle", "center": [40, 40], "radius": 1e9}),
                               "$.world.obstacles[1].radius", "1000000000"),
    "a polygon with a repeated point": (with_obstacle({"type": "polygon", "points": [[1, 1], [1, 1], [5, 1], [5, 5]]}),
                                        "$.world.obstacles[1].points", "points 0 and 1 are the same"),
    "negative step": (set_in(fig6(), ["planner", "step"], -0.5), "$.planner.step", "-0.5"),
    "unknown algorithm": (set_in(fig6(), ["planner", "algorithm"], "rrt"), "$.planner.algorithm", '"rrt"'),
    "start outside bounds": (set_in(fig6(), ["start"], [0, 200]), "$.start", "outside the world bounds"),
    "waypoint inside obstacle": (set_in(fig6(), ["waypoints"], [[50, 50], [74, 30]]), "$.waypoints[1]",
                                 "inside its inflated area"),
    "waypoint in inflated margin": (set_in(fig6(), ["waypoints"], [[69.5, 30]]), "$.waypoints[0]",
                                    "large box"),
    "unknown field": (set_in(fig6(), ["planer"], {}), "$.planer", "unknown field"),
    "no waypoints": (set_in(fig6(), ["waypoints"], []), "$.waypoints", "at least 1"),
    # moving obstacles
    "a moving obstacle known before take-off": (moving(known=True), "$.world.obstacles[1].known", "cannot be known"),
    "both a velocity and a path": (moving(path=[[40, 40], [40, 50]], speed=1.0), "$.world.obstacles[1].motion",
                                   "not both"),
    "a motion with neither": (moving(velocity=None), "$.world.obstacles[1].motion", "either"),
    "a zero velocity": (moving(velocity=[0, 0]), "$.world.obstacles[1].motion.velocity", "velocity is zero"),
    "a velocity faster than allowed": (moving(velocity=[40, 0]), "$.world.obstacles[1].motion.velocity",
                                       "40 m/s, faster than the 30 m/s allowed"),
    "a velocity of 1e308": (moving(velocity=[1e308, 0]), "$.world.obstacles[1].motion.velocity", "faster"),
    "a velocity of 3 numbers": (moving(velocity=[1, 0, 0]), "$.world.obstacles[1].motion.velocity", "[1, 0, 0]"),
    "a speed with a velocity": (moving(speed=1.0), "$.world.obstacles[1].motion", "speed goes with a path"),
    "a path without a speed": (moving(velocity=None, path=[[40, 40], [40, 50]]), "$.world.obstacles[1].motion",
                               "speed: required"),
    "a path speed of 0": (moving(velocity=None, path=[[40, 40], [40, 50]], speed=0),
                          "$.world.obstacles[1].motion.speed", "greater than 0"),
    "a path speed above 30 m/s": (moving(velocity=None, path=[[40, 40], [40, 50]], speed=31),
                                  "$.world.obstacles[1].motion.speed", "less than or equal to 30"),
    "a path of one point": (moving(velocity=None, path=[[40, 40]], speed=1), "$.world.obstacles[1].motion.path",
                            "at least 2"),
    "a path with a repeated point": (moving(velocity=None, path=[[40, 40], [40, 40], [40, 50]], speed=1),
                                     "$.world.obstacles[1].motion.path", "points 0 and 1 are the same"),
    "a path off the circle's centre": (moving(velocity=None, path=[[41, 40], [40, 50]], speed=1),
                                       "$.world.obstacles[1].motion.path[0]", "its centre [40, 40]"),
    "a path off the box's centre": (with_obstacle({"type": "box", "min": [38, 38], "max": [42, 44], "motion": {
        "path": [[40, 40], [40, 50]], "speed": 1}}), "$.world.obstacles[1].motion.path[0]", "its centre [40, 41]"),
    "a path with a coordinate of 1e7": (moving(velocity=None, path=[[40, 40], [1e7, 50]], speed=1),
                                        "$.world.obstacles[1].motion.path[1][0]", "less than or equal to 1000000"),
    "an unknown motion field": (moving(accel=1.0), "$.world.obstacles[1].motion.accel", "unknown field"),
    "a moving obstacle on the start at t = 0": (moving(center=[2, 99]), "$.start", "where it is at t = 0"),
}


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_mission_exits_2_naming_file_field_and_value(case, mission_file, capsys):
    doc, field, fragment = BAD[case]
    path = mission_file(doc)
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and field in err and fragment in err, err
    assert "Traceback" not in err


@pytest.mark.parametrize("text, fragment", [
    ("{not json", "not valid JSON"),
    ('{"name": "x", "altitude": NaN}', "NaN"),
    ('{"name": "x", "altitude": Infinity}', "Infinity"),
    ("", "not valid JSON"),
])
def test_unparseable_files_exit_2(text, fragment, tmp_path, capsys):
    path = tmp_path / "broken.json"
    path.write_text(text)
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and fragment in err


def test_nan_inside_a_field_is_refused():
    with pytest.raises(MissionError) as err:
        from companion.world.mission import parse_mission
        parse_mission(set_in(fig6(), ["planner", "attraction_gain"], float("nan")), "m.json")
    assert "$.planner.attraction_gain" in str(err.value) and "finite" in str(err.value)


def test_missing_file_exits_2(tmp_path, capsys):
    assert main(["plan", str(tmp_path / "nope.json")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_bad_input_from_the_installed_command_has_no_traceback(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(set_in(fig6(), ["planner", "step"], 0)))
    proc = subprocess.run([sys.executable, "-m", "companion.commands.cli", "plan", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "$.planner.step" in proc.stderr
    assert proc.stdout == ""


def test_the_manual_documents_every_tunable_from_the_model():
    from companion.world.mission import tunables_table

    assert tunables_table() in (ROOT / "docs" / "missions.md").read_text()


# -- hostile files: refused in one line, before they can block, exhaust memory or overflow the stack ----------

def bad_file(path, capsys) -> str:
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"companion: error: {path}: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_a_device_a_directory_and_an_oversized_file_are_refused(tmp_path, capsys):
    assert "is a device" in bad_file("/dev/zero", capsys)
    assert "is a directory" in bad_file(tmp_path, capsys)
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(16 * 2**20 + 1)  # sparse: costs no disk
    assert "larger than 16 MiB" in bad_file(big, capsys)


@pytest.mark.parametrize("name", ["mission.json", "mission.plan", "mission.waypoints"])
def test_a_fifo_is_refused_without_blocking(tmp_path, name):
    fifo = tmp_path / name
    os.mkfifo(fifo)  # nobody ever writes to it: opening it to read would block forever
    proc = subprocess.run([sys.executable, "-m", "companion.commands.cli", "plan", str(fifo)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "is a FIFO" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("depth", [100, 100_000])
def test_json_nested_too_deep_is_refused(depth, tmp_path, capsys):
    path = tmp_path / "deep.json"
    path.write_text('{"name": "x", "description": ' + "[" * depth + "]" * depth + "}")
    assert "nested" in bad_file(path, capsys)


def _first_problem_brute_force(m):
    """The placement check as it was (every point against every obstacle), for comparison."""
    (x0, y0), (x1, y1) = m.world.bounds
    for i, p in enumerate([m.start, *m.waypoints]):
        path = "$.start" if i == 0 else f"$.waypoints[{i - 1}]"
        if not (x0 <= p[0] <= x1 and y0 <= p[1] <= y1):
            return path, "outside"
        for shape in m.shapes():
            if shape.distance(p) < m.inflation_m:
                return path, shape.name
    return None


@pytest.mark.parametrize("seed", range(12))
def test_the_fast_placement_check_finds_the_same_first_problem_as_every_point_against_every_obstacle(seed):
    rng = random.Random(seed)
    obstacles = []
    for k in range(60):
        x, y = rng.uniform(0, 200), rng.uniform(0, 200)
        kind = k % 3
        if kind == 0:
            obstacles.append({"type": "circle", "center": [x, y], "radius": rng.uniform(0.5, 6), "name": f"o{k}"})
        elif kind == 1:
            obstacles.append({"type": "box", "min": [x, y], "max": [x + rng.uniform(1, 9), y + rng.uniform(1, 9)],
                              "name": f"o{k}", **({"height": 5} if rng.random() < 0.2 else {})})
        else:
            obstacles.append({"type": "polygon", "points": [[x, y], [x + 5, y + 1], [x + 2, y + 6]], "name": f"o{k}"})
    waypoints = [[rng.uniform(-10, 210), rng.uniform(-10, 210)] for _ in range(rng.choice([3, 30, 300]))]
    doc = {"name": "r", "start": [100, 100], "waypoints": waypoints,
           "world": {"bounds": [[0, 0], [200, 200]], "obstacles": obstacles}}
    from companion.world.mission import Mission, _check_placement
    m = Mission.model_validate(doc)
    expected = _first_problem_brute_force(m)
    if expected is None:
        _check_placement("r.json", m)
        return
    with pytest.raises(MissionError) as err:
        _check_placement("r.json", m)
    path, what = expected
    assert err.value.path == path and (what in err.value.message if what != "outside" else
                                       "outside the world bounds" in err.value.message), (expected, str(err.value))


# -- fences and rally points --------------------------------------------------------------------------------


def fenced(**extra):
    """A diamond fence round [0, 100] x [0, 100], an exclusion pond, rally points where the test puts them."""
    return parse_mission({"name": "f", "start": [50, 50], "waypoints": [[90, 50]], **extra, "world": {
        "fence": {"type": "polygon", "points": [[50, 0], [100, 50], [50, 100], [0, 50]]},
        "exclusions": [{"type": "circle", "center": [50, 80], "radius": 10}]}})


def test_a_copy_with_another_world_is_tested_against_its_own_fence_and_equals_a_fresh_mission():
    """The fence's shapes are kept with the world they were built from (Mission._geofence): a copy with other
    exclusions is tested against them, not the first mission's, and keeping them changes no comparison."""
    m = fenced()
    assert m.geofence_breach((50, 75)) is not None  # the shapes are built and kept now
    dry = m.model_copy(update={"world": m.world.model_copy(update={"exclusions": []})})
    assert dry.geofence_breach((50, 75)) is None and m.geofence_breach((50, 75)) is not None
    assert m == fenced() and m.geofence_slack_m((50, 50)) == pytest.approx(20.0)  # 30 m to the pond's edge


def test_the_geofence_is_the_inclusion_polygon_and_the_exclusion_zones_as_the_autopilots_test_them():
    m = fenced()
    assert m.world.bounds == ((0, 0), (100, 100))
    assert m.geofence_breach((10, 10)) == "x=10 y=10 is 21.21 m outside the geofence (the fence polygon)"  # in the box
    assert m.geofence_breach((50, 75)) == "x=50 y=75 is 5.00 m inside exclusion zone 0 (circle)"
    assert m.geofence_breach((50, 60)) is None and m.geofence_breach((10, 10), margin_m=25.0) is None
    # the planner keeps out of the pond as out of a known obstacle as tall as the sky, the fence's outside last
    names = [s.name for s in m.shapes(known_only=True)]
    assert names == ["exclusion zone 0 (circle)", "outside the fence"]
    assert [s.name for s in m.scene(any_height=True, fences=False).near((50, 80), 20.0, 0.0)] == []


def test_a_waypoint_in_an_exclusion_zone_is_refused_naming_it():
    with pytest.raises(MissionError, match=r"\$.waypoints\[0\]: point is 0.00 m from exclusion zone 0"):
        parse_mission({"name": "f", "start": [50, 50], "waypoints": [[50, 80]], "world": {
            "bounds": [[0, 0], [100, 100]], "exclusions": [{"type": "circle", "center": [50, 80], "radius": 10}]}})


def test_nearest_rally_is_the_one_arducopters_rtl_returns_to():
    far, near, outside = {"at": [90, 50], "altitude": 20}, {"at": [60, 40], "altitude": 15}, \
        {"at": [90, 90], "altitude": 30}
    with pytest.raises(MissionError, match=r"\$.rally_points\[0\].at: point is .* from outside the fence"):
        fenced(rally_points=[outside])
    m = fenced(rally_points=[far, near])
    assert m.rally_points[1].at == (60, 40) and m.rally_points[1].altitude == 15
    assert m.nearest_rally((65, 45)).at == (60, 40)  # the nearest of them
    assert m.nearest_rally((85, 50)).at == (90, 50)
    assert m.nearest_rally((52, 52)) is None  # home is nearer (RALLY_INCL_HOME 1)
    assert m.nearest_rally((52, 52), home_too=False).at == (60, 40)
    assert m.nearest_rally((85, 50), limit_m=3.0) is None  # RALLY_LIMIT_KM: too far, home
    assert fenced().nearest_rally((85, 50)) is None  # no rally point: home
