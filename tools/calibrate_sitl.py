"""Calibrate the sim's position control on the real PX4 and ArduPilot SITL builds.

    python tools/calibrate_sitl.py --px4-bin .../px4 --ardupilot-bin .../arducopter --out docs/calibration/
    python tools/calibrate_sitl.py --sim-only --out docs/calibration/      # re-fly the sim on the recorded data

Each real autopilot is started in a fresh folder, armed, taken off to 5 m and switched to OFFBOARD (PX4) or
GUIDED (ArduPilot); then the same fixed list of manoeuvres (MANOEUVRES) is flown with setpoints streamed at
20 Hz, and LOCAL_POSITION_NED and ATTITUDE are recorded in vehicle time. The setpoints actually sent are
recorded too, with their times, so the sim can be flown through EXACTLY the same sequence: in-process, with
the sim's own `Autopilot` (SET_POSITION_TARGET_LOCAL_NED messages handed in at their recorded times, no
sockets), each manoeuvre started from the real vehicle's state at its start. Written to --out:
`real-<flavour>.json` (the recorded real flight: params, setpoints, tracks; decimated to 20 Hz),
`calibration.json` (real and sim tracks and metrics), `metrics.md` (the table) and one PNG per flavour and
manoeuvre (real vs sim); the sim side is tools/calibration_report.py. `--fit` grid-searches the sim's
fitted constants (sim/position_control.py) first and prints the best; copy them there by hand.

Frames and units: local NED in metres and m/s (PX4: from its EKF origin; ArduPilot: from its EKF origin,
the boot point), yaw in radians, times in seconds from the manoeuvre's start (vehicle time: time_boot_ms).
Only 127.0.0.1 is used; the processes started are ended by their pid.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import struct
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from companion.bench.sitl_process import start, stop  # noqa: E402
from tools.calibration_report import decimate  # noqa: E402

RATE_HZ = 20.0  # setpoint stream and recording rate
ALT_M = 5.0
POS_ONLY = 3576  # 0xDF8: position; ignore velocity, acceleration, yaw, yaw rate
POS_VEL = 3520  # 0xDC0: position + velocity feed-forward; ignore acceleration, yaw, yaw rate
SPEED = 5.0  # m/s of the moving targets
SETTLE_S = 6.0  # position hold at each manoeuvre's start before it begins (not scored)

# Parameters read from the real autopilots and recorded with the data (what the sim's are set from).
PX4_PARAMS = ["SIH_KDV", "SIH_MASS", "MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC",
              "MPC_XY_VEL_MAX", "MPC_XY_CRUISE", "MPC_ACC_HOR", "MPC_ACC_HOR_MAX", "MPC_JERK_MAX", "MPC_JERK_AUTO",
              "MPC_TILTMAX_AIR",
              "MPC_Z_VEL_MAX_UP", "MPC_YAW_MODE", "MPC_YAWRAUTO_MAX", "MPC_POS_MODE"]
AP_PARAMS = ["WPNAV_SPEED", "WPNAV_ACCEL", "WPNAV_JERK", "PSC_POSXY_P", "PSC_VELXY_P", "PSC_VELXY_I", "PSC_VELXY_D",
             "PSC_JERK_XY", "ANGLE_MAX", "ATC_RATE_Y_MAX", "ATC_ACCEL_Y_MAX", "ATC_SLEW_YAW", "WP_YAW_BEHAVIOR",
             "GUID_OPTIONS", "WPNAV_SPEED_UP", "PILOT_Y_RATE"]


# ---- the manoeuvres: setpoint(tau) -> (type_mask, position NED offset from the start, velocity NED) --------

Setpoint = tuple[int, tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class Manoeuvre:
    name: str
    duration_s: float
    setpoint: Callable[[float], Setpoint]
    description: str


def _l_path(tau: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """A target moving at SPEED along an L: 20 m north, then 20 m east, then still (offset, velocity)."""
    leg = 20.0
    s = min(SPEED * max(tau, 0.0), 2 * leg)
    if s < leg:
        return (s, 0.0, 0.0), (SPEED, 0.0, 0.0)
    if s < 2 * leg:
        return (leg, s - leg, 0.0), (0.0, SPEED, 0.0)
    return (leg, leg, 0.0), (0.0, 0.0, 0.0)


def _brake_path(tau: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """A target moving north at SPEED for 25 m that then stops dead."""
    s = min(SPEED * max(tau, 0.0), 25.0)
    return (s, 0.0, 0.0), ((SPEED if s < 25.0 else 0.0), 0.0, 0.0)


def _pos_only(path):
    return lambda tau: (POS_ONLY, path(tau)[0], (0.0, 0.0, 0.0))


def _pos_vel(path):
    return lambda tau: (POS_VEL, *path(tau))


MANOEUVRES = [
    Manoeuvre("step", 15.0, lambda tau: (POS_ONLY, (20.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
              "a 20 m position step north (position only)"),
    Manoeuvre("turn_pos", 18.0, _pos_only(_l_path),
              "a target moving at 5 m/s along an L (20 m north, 20 m east), position only"),
    Manoeuvre("turn_vel", 18.0, _pos_vel(_l_path),
              "the same L, position + velocity feed-forward"),
    Manoeuvre("hold", 10.0, lambda tau: (POS_ONLY, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
              "hold a position target for 10 s"),
    Manoeuvre("brake", 12.0, _pos_vel(_brake_path),
              "a position + velocity target moving north at 5 m/s for 25 m that stops dead"),
]


# ---- flying the real SITL ---------------------------------------------------------------------------------

class Link:
    """pymavlink on 127.0.0.1, with the latest position, attitude, mode and a record of both in vehicle time."""

    def __init__(self, url: str) -> None:
        self.mav = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="ardupilotmega")
        self.pos: M.MAVLink_local_position_ned_message | None = None
        self.att: M.MAVLink_attitude_message | None = None
        self.hb: M.MAVLink_heartbeat_message | None = None
        self.health = 0
        self.texts: list[str] = []
        self.acks: dict[int, int] = {}
        self.params: dict[str, tuple[float, int]] = {}
        self.track: list[list[float]] | None = None  # [t_ms, n, e, d, vn, ve, vd, yaw] while recording
        self._last_hb = 0.0

    def poll(self, timeout_s: float = 0.0) -> None:
        end = time.monotonic() + timeout_s
        while True:
            m = self.mav.recv_match(blocking=False)
            if m is None:
                if time.monotonic() >= end:
                    break
                time.sleep(0.002)
                continue
            t = m.get_type()
            if t == "LOCAL_POSITION_NED":
                self.pos = m
                if self.track is not None and self.att is not None:
                    self.track.append([m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz, self.att.yaw])
            elif t == "ATTITUDE":
                self.att = m
            elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.hb = m
            elif t == "SYS_STATUS":
                self.health = m.onboard_control_sensors_health
            elif t == "STATUSTEXT":
                self.texts.append(m.text)
                print("  autopilot:", m.text, flush=True)
            elif t == "COMMAND_ACK":
                self.acks[m.command] = m.result
            elif t == "PARAM_VALUE":
                self.params[m.param_id] = (m.param_value, m.param_type)
        if time.monotonic() - self._last_hb > 1.0:
            self._last_hb = time.monotonic()
            self.mav.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def wait(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > end:
                raise TimeoutError(f"timed out waiting for {what}")
            self.poll(0.05)

    def command(self, cmd: int, *p: float, timeout_s: float = 3.0) -> int | None:
        self.acks.pop(cmd, None)
        p = list(p) + [0.0] * (7 - len(p))
        self.mav.mav.command_long_send(1, 1, cmd, 0, *p)
        end = time.monotonic() + timeout_s
        while cmd not in self.acks and time.monotonic() < end:
            self.poll(0.05)
        return self.acks.get(cmd)

    def read_params(self, names: list[str], bytewise: bool) -> dict[str, float]:
        for name in names:
            for _ in range(3):
                if name in self.params:
                    break
                self.mav.mav.param_request_read_send(1, 1, name.encode(), -1)
                self.poll(0.3)
        out = {}
        for name in names:
            if name in self.params:
                value, kind = self.params[name]
                if bytewise and kind in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_INT16, M.MAV_PARAM_TYPE_INT8):
                    value = float(struct.unpack("<i", struct.pack("<f", value))[0])  # PX4: the int's bytes
                out[name] = value
        return out

    def setpoint(self, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float]) -> None:
        t_ms = int(self.pos.time_boot_ms) if self.pos else 0
        self.mav.mav.set_position_target_local_ned_send(t_ms, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, *pos, *vel,
                                                         0.0, 0.0, 0.0, 0.0, 0.0)

    def here(self) -> tuple[float, float, float]:
        return (self.pos.x, self.pos.y, self.pos.z)


def fly_manoeuvres(link: Link, origin: tuple[float, float, float]) -> list[dict]:
    """Fly MANOEUVRES from `origin` (local NED); each preceded by a settle at its start point."""
    out = []
    period = 1.0 / RATE_HZ
    for man in MANOEUVRES:
        start = origin
        print(f"  {man.name}: settling at {tuple(round(x, 1) for x in start)}", flush=True)
        def hold(tau: float, s=start) -> Setpoint:
            return POS_ONLY, s, (0.0, 0.0, 0.0)

        _stream(link, hold, SETTLE_S, period)
        for _ in range(15):  # back from the previous manoeuvre's end: settle until still, at most 15 s more
            if math.dist(link.here()[:2], start[:2]) < 0.5 and math.hypot(link.pos.vx, link.pos.vy) < 0.2:
                break
            _stream(link, hold, 1.0, period)
        link.track = []
        setpoints: list[list[float]] = []
        t0_ms = link.pos.time_boot_ms
        state0 = [link.pos.x, link.pos.y, link.pos.z, link.pos.vx, link.pos.vy, link.pos.vz, link.att.yaw]

        def absolute(tau: float, man=man, start=start) -> Setpoint:
            mask, off, vel = man.setpoint(tau)
            return mask, (start[0] + off[0], start[1] + off[1], start[2] + off[2]), vel

        def record(tau: float, sp: Setpoint, setpoints=setpoints) -> None:
            setpoints.append([round(tau, 3), sp[0], *(round(x, 3) for x in sp[1]), *sp[2]])

        print(f"  {man.name}: {man.description}", flush=True)
        _stream(link, absolute, man.duration_s, period, record)
        track = link.track
        link.track = None
        out.append({"name": man.name, "description": man.description, "start_ned": list(start),
                    "state0": state0, "setpoints": setpoints,
                    "track": decimate([[round((r[0] - t0_ms) / 1000, 3), *(round(x, 3) for x in r[1:])]
                                       for r in track])})
    return out


def _stream(link: Link, sp_at: Callable[[float], Setpoint], duration_s: float, period: float,
            record: Callable[[float, Setpoint], None] | None = None) -> None:
    t0 = time.monotonic()
    k = 0
    while True:
        tau = k * period
        if tau > duration_s:
            break
        while time.monotonic() < t0 + tau:
            link.poll(min(0.005, max(0.0, t0 + tau - time.monotonic())))
        sp = sp_at(tau)
        link.setpoint(*sp)
        if record:
            record(tau, sp)
        k += 1
    link.poll(0.0)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _set_params(link: Link, params: dict[str, float]) -> None:
    """PARAM_SET each (REAL32: the parameters this script sets are floats) and wait for the echo."""
    for name, value in params.items():
        link.params.pop(name, None)
        for _ in range(3):
            link.mav.mav.param_set_send(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
            link.poll(0.5)
            if name in link.params:
                break


def record_px4(binary: Path, etc: Path | None, params: dict[str, float] | None = None) -> dict:
    etc = etc or binary.parent.parent / "etc"
    run = Path(tempfile.mkdtemp(prefix="calib-px4-"))
    proc = start([str(binary), "-d", str(etc)], run, {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"})
    print(f"PX4 SIH pid {proc.pid} in {run}", flush=True)
    link = Link("udpin:127.0.0.1:14540")
    try:
        link.wait(lambda: link.hb is not None and link.pos is not None and link.att is not None, 60, "PX4 heartbeat")
        link.wait(lambda: link.health & M.MAV_SYS_STATUS_PREARM_CHECK, 60, "PX4 pre-arm checks")
        _set_params(link, params or {})
        params = link.read_params(PX4_PARAMS, bytewise=True)
        link.mav.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", ALT_M, M.MAV_PARAM_TYPE_REAL32)
        link.poll(0.5)
        for _ in range(10):
            if link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED:
                break
            link.poll(1.0)
        nan = math.nan
        link.command(M.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan)
        t_takeoff = time.monotonic()

        def up() -> bool:  # at altitude, or holding by itself after the take-off (its z origin may be off)
            holding = (link.hb.custom_mode >> 16) & 0xFF == 4 and (link.hb.custom_mode >> 24) & 0xFF == 3
            return -link.pos.z > ALT_M - 0.3 or (holding and time.monotonic() - t_takeoff > 8.0
                                                 and abs(link.pos.vz) < 0.2 and -link.pos.z > 2.0)
        link.wait(up, 60, "take-off altitude")
        link.poll(3.0)
        print(f"  at altitude: z {link.pos.z:.2f} m", flush=True)
        origin = (round(link.pos.x, 1), round(link.pos.y, 1), -ALT_M)

        def hold(tau: float) -> Setpoint:
            return POS_ONLY, origin, (0.0, 0.0, 0.0)

        _stream(link, hold, 1.0, 1.0 / RATE_HZ)  # setpoints first: PX4 refuses OFFBOARD without them
        for _ in range(10):
            link.mav.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0)
            _stream(link, hold, 1.0, 1.0 / RATE_HZ)
            if (link.hb.custom_mode >> 16) & 0xFF == 6:
                break
        else:
            raise RuntimeError(f"PX4 did not enter OFFBOARD (ack {link.acks.get(M.MAV_CMD_DO_SET_MODE)})")
        print("  mode", hex(link.hb.custom_mode), flush=True)
        manoeuvres = fly_manoeuvres(link, origin)
        link.command(M.MAV_CMD_NAV_LAND)
        return {"flavour": "px4", "binary": str(binary), "params": params, "manoeuvres": manoeuvres,
                "texts": link.texts}
    finally:
        stop(proc)
        link.mav.close()


def record_ardupilot(binary: Path, defaults: Path | None, params: dict[str, float] | None = None) -> dict:
    defaults = defaults or binary.parents[3] / "Tools/autotest/default_params/copter.parm"
    port = _free_port()
    run = Path(tempfile.mkdtemp(prefix="calib-ap-"))
    proc = start([str(binary), "--model", "+", "--speedup", "1", "--defaults", str(defaults), "-I0",
                   "--serial0", f"udpclient:127.0.0.1:{port}", "--serial1", "none", "--serial2", "none"], run)
    print(f"ArduCopter pid {proc.pid} in {run}, port {port}", flush=True)
    link = Link(f"udpin:127.0.0.1:{port}")
    try:
        link.wait(lambda: link.hb is not None, 60, "ArduPilot heartbeat")
        for mid in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE):
            link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / RATE_HZ)
        link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SYS_STATUS, 1e6)
        _set_params(link, params or {})
        params = link.read_params(AP_PARAMS, bytewise=False)
        link.command(M.MAV_CMD_DO_SET_MODE, 1, 4)  # GUIDED
        end = time.monotonic() + 120
        while link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != M.MAV_RESULT_ACCEPTED:
            if time.monotonic() > end:
                raise TimeoutError("ArduPilot never armed")
            link.poll(2.0)
        link.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT_M)
        for mid in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE):  # again: the EKF is up now
            link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / RATE_HZ)
        link.wait(lambda: link.pos is not None and -link.pos.z > ALT_M - 0.3, 40, "take-off altitude")
        link.poll(3.0)
        origin = (round(link.pos.x, 1), round(link.pos.y, 1), -ALT_M)
        manoeuvres = fly_manoeuvres(link, origin)
        link.command(M.MAV_CMD_DO_SET_MODE, 1, 9)  # LAND
        return {"flavour": "ardupilot", "binary": str(binary), "params": params, "manoeuvres": manoeuvres,
                "texts": link.texts}
    finally:
        stop(proc)
        link.mav.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--px4-bin", type=Path)
    ap.add_argument("--px4-etc", type=Path)
    ap.add_argument("--ardupilot-bin", type=Path)
    ap.add_argument("--ardupilot-defaults", type=Path)
    ap.add_argument("--out", type=Path, default=ROOT / "docs/calibration")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="set a (float) parameter on the real autopilot before flying, e.g. MPC_XY_VEL_MAX=5")
    ap.add_argument("--sim-only", action="store_true", help="re-fly the sim on the recorded real-*.json only")
    ap.add_argument("--fit", action="store_true", help="grid-search the sim's fitted constants first (about a minute)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    params = {k: float(v) for k, v in (p.split("=", 1) for p in args.param)}
    if not args.sim_only:
        if args.px4_bin:
            data = record_px4(args.px4_bin, args.px4_etc, {k: v for k, v in params.items() if k[:3] in ("MPC", "SIH")})
            (args.out / "real-px4.json").write_text(json.dumps(data, separators=(",", ":")))
        if args.ardupilot_bin:
            data = record_ardupilot(args.ardupilot_bin, args.ardupilot_defaults,
                                    {k: v for k, v in params.items() if k[:3] not in ("MPC", "SIH")})
            (args.out / "real-ardupilot.json").write_text(json.dumps(data, separators=(",", ":")))
    from tools import calibration_report  # noqa: PLC0415 (the sim side: only needs the recorded data)
    return calibration_report.run(args.out, args.fit)


if __name__ == "__main__":
    raise SystemExit(main())
