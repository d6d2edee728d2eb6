"""The sim side of the calibration: re-fly the recorded real setpoints through the sim, score, plot.

    python tools/calibration_report.py docs/calibration/          # (what calibrate_sitl.py --sim-only runs)
    python tools/calibration_report.py docs/calibration/ --fit    # also search the fitted constants

Reads `real-<flavour>.json` (written by calibrate_sitl.py), flies every manoeuvre's recorded setpoints
through the sim's own `Autopilot` (in-process, no sockets: SET_POSITION_TARGET_LOCAL_NED messages handed
in at their recorded times), each manoeuvre started from the real vehicle's recorded state, and writes
`calibration.json` (real and sim tracks and metrics) and `<flavour>-<manoeuvre>.png` (real vs sim).
The sim's parameters are set to the real autopilot's (the values recorded with the flight), so only the
fitted constants in sim/position_control.py are the sim's own.

Track rows: [t_s, north_m, east_m, down_m, vn, ve, vd, yaw_rad], local NED, t from the manoeuvre's start.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

import companion.sim.position_control as pc  # noqa: E402
from companion.link.ids import MAVSDK_COMPONENT  # noqa: E402
from companion.sim.autopilot import Autopilot  # noqa: E402
from companion.world.mission import parse_mission  # noqa: E402

NAN = math.nan
ME = (1, MAVSDK_COMPONENT)  # a companion's identity (MAVSDK shares the autopilot's sysid)
SIM_PARAMS = {  # real parameter -> the sim's (same name, same unit) where the sim has it
    "px4": ["MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC", "MPC_XY_VEL_MAX",
            "MPC_TILTMAX_AIR", "MPC_ACC_HOR_MAX", "MPC_Z_VEL_MAX_UP"],
    "ardupilot": ["WPNAV_SPEED", "WPNAV_ACCEL", "PSC_POSXY_P", "PSC_VELXY_P", "PSC_VELXY_I", "PSC_VELXY_D",
                  "PSC_JERK_XY", "ANGLE_MAX", "WP_YAW_BEHAVIOR", "WPNAV_SPEED_UP", "ATC_ACCEL_Y_MAX", "ATC_SLEW_YAW"],
}
SAMPLE_HZ = 20.0


def _mission():
    return parse_mission({"name": "calibration", "start": [0, 0], "waypoints": [[10, 0]], "altitude": 5.0,
                          "world": {"bounds": [[-500, -500], [500, 500]], "obstacles": []}})


def _msg(msg):
    msg._header = M.MAVLink_header(msg.id, srcSystem=ME[0], srcComponent=ME[1])
    return msg


def _setpoint_msg(t_s: float, mask: int, pos, vel):
    return _msg(M.MAVLink_set_position_target_local_ned_message(int(t_s * 1000), 1, 1, M.MAV_FRAME_LOCAL_NED, mask,
                                                                *pos, *vel, 0, 0, 0, 0.0, 0.0))


def _cmd(ap: Autopilot, command: int, *p: float) -> None:
    p = list(p) + [0.0] * (7 - len(p))
    ap.handle(_msg(M.MAVLink_command_long_message(1, 1, command, 0, *p)))


def _flying(flavour: str, params: dict[str, float]) -> Autopilot:
    """An autopilot of this flavour, armed, at 5 m, in OFFBOARD/GUIDED."""
    ap = Autopilot(_mission(), flavour, arm_delay_s=0.0, params=params)
    ap.step(0.1)
    if flavour == "ardupilot":
        _cmd(ap, M.MAV_CMD_DO_SET_MODE, 1, 4)
    _cmd(ap, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    if flavour == "px4":
        ap.params.set("MIS_TAKEOFF_ALT", 5.0)
        _cmd(ap, M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7)
    else:
        _cmd(ap, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)
    ap.step(ap.t_s + 8.0)
    ap.handle(_setpoint_msg(ap.t_s, 3576, (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)))
    if flavour == "px4":
        _cmd(ap, M.MAV_CMD_DO_SET_MODE, 129, 6)
    assert ap.phase == "offboard", ap.phase
    return ap


def sim_params(flavour: str, real: dict[str, float]) -> dict[str, float]:
    return {k: real[k] for k in SIM_PARAMS[flavour] if k in real}


def fly_sim(flavour: str, real: dict) -> list[dict]:
    """Each recorded manoeuvre through the sim: start from the real state, the same setpoints at the same times."""
    ap = _flying(flavour, sim_params(flavour, real["params"]))
    out = []
    for man in real["manoeuvres"]:
        v = ap.vehicle
        v.north_m, v.east_m, v.down_m, v.vn, v.ve, v.vd, v.yaw_rad = man["state0"]
        v.controller = ap.flavour.controller(ap.params)  # the real one had settled too: no stale shaping state
        t0 = ap.t_s
        sps = man["setpoints"]
        end = man["track"][-1][0] if man["track"] else sps[-1][0]
        track, k, n = [], 0, 0
        while True:
            t = n / SAMPLE_HZ
            if t > end + 1e-9:
                break
            while k < len(sps) and sps[k][0] <= t + 1e-9:
                tau, mask, *rest = sps[k]
                ap.handle(_setpoint_msg(t0 + tau, int(mask), rest[0:3], rest[3:6]), t_s=t0 + tau)
                k += 1
            ap.step(t0 + t)
            v = ap.vehicle
            track.append([round(t, 3), *(round(x, 3) for x in (v.north_m, v.east_m, v.down_m, v.vn, v.ve, v.vd,
                                                               v.yaw_rad))])
            n += 1
        out.append({"name": man["name"], "track": track})
    return out


# ---- metrics ----------------------------------------------------------------------------------------

def _rel(man: dict, track: list[list[float]]) -> list[tuple[float, float, float, float, float, float]]:
    """(t, north, east offsets from the manoeuvre's start point, vn, ve, yaw)."""
    n0, e0 = man["start_ned"][0], man["start_ned"][1]
    return [(r[0], r[1] - n0, r[2] - e0, r[4], r[5], r[7]) for r in track]


def _first(rows, cond) -> float | None:
    for r in rows:
        if cond(r):
            return r[0]
    return None


def _turn_times(rows) -> tuple[float | None, float | None]:
    """Seconds after the target's corner (t = 4 s) at which the course (velocity direction) and the nose
    pass 45 degrees, half of the L's turn from north to east."""
    after = [r for r in rows if r[0] >= 4.0]
    t_course = _first([r for r in after if math.hypot(r[3], r[4]) > 1.0],
                      lambda r: math.atan2(r[4], r[3]) > math.radians(45))
    t_nose = _first(after, lambda r: math.remainder(r[5], math.tau) > math.radians(45))
    return (None if t_course is None else round(t_course - 4.0, 2), None if t_nose is None else round(t_nose - 4.0, 2))


def _along_path(rows) -> float | None:
    """Mean |nose - course| in degrees while faster than 2 m/s: 0 = nose along the path."""
    errs = [abs(math.degrees(math.remainder(r[5] - math.atan2(r[4], r[3]), math.tau)))
            for r in rows if math.hypot(r[3], r[4]) > 2.0]
    return round(sum(errs) / len(errs), 1) if errs else None


def metrics(man: dict, track: list[list[float]]) -> dict[str, float | None]:
    rows = _rel(man, track)
    if not rows:
        return {}
    speed = max(math.hypot(r[3], r[4]) for r in rows)
    m: dict[str, float | None] = {"peak_speed_m_s": round(speed, 2)}
    name = man["name"]
    if name == "step":
        m["t90_s"] = _first(rows, lambda r: r[1] >= 18.0)
        m["overshoot_m"] = round(max(r[1] for r in rows) - 20.0, 2)
    elif name in ("turn_pos", "turn_vel"):
        m["turn_overshoot_m"] = round(max(r[1] for r in rows) - 20.0, 2)  # past the corner's line
        m["end_overshoot_m"] = round(max(r[2] for r in rows) - 20.0, 2)
        # lag behind the moving target on the first leg (t 2-4 s): target at 5 t m north
        leg = [r for r in rows if 2.0 <= r[0] <= 4.0]
        m["leg_lag_m"] = round(sum(5.0 * r[0] - r[1] for r in leg) / len(leg), 2) if leg else None
        m["course_45deg_s"], m["nose_45deg_s"] = _turn_times(rows)
        m["yaw_lag_s"] = (None if m["nose_45deg_s"] is None or m["course_45deg_s"] is None
                          else round(m["nose_45deg_s"] - m["course_45deg_s"], 2))
        m["nose_off_path_deg"] = _along_path(rows)
    elif name == "hold":
        errs = [math.hypot(r[1], r[2]) for r in rows]
        m["hold_rms_m"] = round(math.sqrt(sum(e * e for e in errs) / len(errs)), 3)
        m["hold_max_m"] = round(max(errs), 3)
    elif name == "brake":
        at_stop = [r for r in rows if r[0] >= 5.0]
        if at_stop:
            m["overshoot_m"] = round(max(r[1] for r in rows) - 25.0, 2)
            m["braking_distance_m"] = round(max(r[1] for r in rows) - at_stop[0][1], 2)
            m["stop_time_s"] = _first(at_stop, lambda r: math.hypot(r[3], r[4]) < 0.3 and r[0] > 5.5)
            if m["stop_time_s"] is not None:
                m["stop_time_s"] = round(m["stop_time_s"] - 5.0, 2)
    return m


def _interp(track, t: float) -> tuple[float, float] | None:
    """(north, east) of a track at time t, linear between its rows (None outside it)."""
    lo, hi = 0, len(track) - 1
    if not track or t < track[0][0] or t > track[-1][0]:
        return None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if track[mid][0] <= t else (lo, mid)
    a, b = track[lo], track[hi]
    k = 0.0 if b[0] == a[0] else (t - a[0]) / (b[0] - a[0])
    return a[1] + k * (b[1] - a[1]), a[2] + k * (b[2] - a[2])


def track_rms(man: dict, real_track, sim_track) -> float:
    """RMS horizontal distance between the real and sim tracks at the real samples' times (m)."""
    d = []
    for r in real_track:
        s = _interp(sim_track, r[0])
        if s is not None:
            d.append((r[1] - s[0]) ** 2 + (r[2] - s[1]) ** 2)
    return math.sqrt(sum(d) / len(d)) if d else math.nan


def decimate(track, hz: float = SAMPLE_HZ):
    """The real tracks come at 20-50 Hz: keep the first row at or after each 1/hz tick."""
    out, tick = [], -math.inf
    for r in track:
        if r[0] >= tick - 1e-6:
            out.append(r)
            tick = max(tick + 1.0 / hz, r[0] + 0.5 / hz) if math.isfinite(tick) else r[0] + 1.0 / hz
    return out


# ---- figures ----------------------------------------------------------------------------------------

def plot(flavour: str, man: dict, real_track, sim_track, path: Path) -> None:
    import matplotlib  # noqa: PLC0415 (only the figures need it)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    real, sim = _rel(man, real_track), _rel(man, sim_track)
    n0, e0 = man["start_ned"][0], man["start_ned"][1]
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(13, 4))
    ax1.plot([sp[3] - e0 for sp in man["setpoints"]], [sp[2] - n0 for sp in man["setpoints"]], "k:", lw=1,
             label="target")
    ax1.plot([r[2] for r in real], [r[1] for r in real], "C0", label=f"real {flavour} SITL")
    ax1.plot([r[2] for r in sim], [r[1] for r in sim], "C1--", label="sim")
    ax1.set_xlabel("east (m)")
    ax1.set_ylabel("north (m)")
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.legend(fontsize=8)
    ax1.set_title(f"{flavour}: {man['name']}")
    for rows, style, label in ((real, "C0", "real"), (sim, "C1--", "sim")):
        ax2.plot([r[0] for r in rows], [math.hypot(r[3], r[4]) for r in rows], style, label=label)
        ax3.plot([r[0] for r in rows], np.degrees(np.unwrap([r[5] for r in rows])), style, label=label)
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("horizontal speed (m/s)")
    ax2.legend(fontsize=8)
    ax3.set_xlabel("t (s)")
    ax3.set_ylabel("yaw (deg)")
    ax3.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


# ---- fit ----------------------------------------------------------------------------------------

def fit(flavour: str, real: dict) -> dict[str, float]:
    """Grid search of the fitted constants: the least summed track RMS over the manoeuvres."""
    if flavour == "px4":
        grid = [{"PX4_TAU_S": tau, "PX4_DRAG_PER_S": k} for tau in (0.2, 0.25, 0.3, 0.35, 0.4)
                for k in (0.8, 1.0, 1.2)]
    else:
        grid = [{"AP_TAU_S": tau, "AP_DRAG_PER_S": k} for tau in (0.1, 0.15, 0.2)
                for k in (0.4, 0.5, 0.6, 0.7, 0.8)]
    best, best_cost = {}, math.inf
    for cand in grid:
        for k, val in cand.items():
            setattr(pc, k, val)
        sim = fly_sim(flavour, real)
        cost = sum(track_rms(m, decimate(m["track"]), s["track"]) for m, s in zip(real["manoeuvres"], sim,
                                                                                     strict=True))
        print(f"  {flavour} {cand}: summed track RMS {cost:.2f} m")
        if cost < best_cost:
            best, best_cost = cand, cost
    for k, val in best.items():
        setattr(pc, k, val)
    return best


# ---- the report ----------------------------------------------------------------------------------

def run(out: Path, do_fit: bool = False, plots: bool = True) -> int:
    result: dict = {"units": "local NED, m, m/s, rad; t in s from the manoeuvre's start",
                    "track_columns": ["t_s", "north_m", "east_m", "down_m", "vn", "ve", "vd", "yaw_rad"],
                    "flavours": {}}
    found = False
    for flavour in ("px4", "ardupilot"):
        src = out / f"real-{flavour}.json"
        if not src.is_file():
            continue
        found = True
        real = json.loads(src.read_text())
        for man in real["manoeuvres"]:
            man["track"] = decimate(man["track"])
        fitted = fit(flavour, real) if do_fit else {}
        sim = fly_sim(flavour, real)
        entry = {"params": real["params"], "sim_params": sim_params(flavour, real["params"]), "fitted": fitted,
                 "manoeuvres": []}
        for man, s in zip(real["manoeuvres"], sim, strict=True):
            rm, sm = metrics(man, man["track"]), metrics(man, s["track"])
            entry["manoeuvres"].append({"name": man["name"], "description": man["description"],
                                        "real": rm, "sim": sm,
                                        "track_rms_m": round(track_rms(man, man["track"], s["track"]), 2),
                                        "real_track": man["track"], "sim_track": s["track"]})
            if plots:
                plot(flavour, man, man["track"], s["track"], out / f"{flavour}-{man['name']}.png")
            print(f"{flavour:9s} {man['name']:8s} track RMS {entry['manoeuvres'][-1]['track_rms_m']:5.2f} m")
            for k in rm:
                print(f"    {k:20s} real {rm[k]!s:>7s}  sim {sm.get(k)!s:>7s}")
        result["flavours"][flavour] = entry
    if not found:
        print(f"no real-*.json in {out}: record them first (calibrate_sitl.py --px4-bin/--ardupilot-bin)")
        return 1
    (out / "calibration.json").write_text(json.dumps(result, separators=(",", ":")))
    (out / "metrics.md").write_text(table(result))
    return 0


def table(result: dict) -> str:
    """The metric table real vs sim (markdown), one row per flavour, manoeuvre and metric."""
    lines = ["| flavour | manoeuvre | metric | real SITL | sim |", "|---|---|---|---|---|"]
    for flavour, entry in result["flavours"].items():
        for man in entry["manoeuvres"]:
            for k, real in man["real"].items():
                lines.append(f"| {flavour} | {man['name']} | {k} | {real} | {man['sim'].get(k)} |")
            lines.append(f"| {flavour} | {man['name']} | track_rms_m (real vs sim) | | {man['track_rms_m']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path, nargs="?", default=ROOT / "docs/calibration")
    ap.add_argument("--fit", action="store_true", help="grid-search the fitted constants first")
    ap.add_argument("--no-plots", action="store_true", help="the JSON and the table only")
    args = ap.parse_args(argv)
    return run(args.out, args.fit, not args.no_plots)


if __name__ == "__main__":
    raise SystemExit(main())
