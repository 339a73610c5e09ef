"""The simulated base: turns on the spot under velocity and acceleration limits
(hal.kinematics), reports odometry that drifts from the true pose, and tells the sim
camera where it truly is (hal.sim_pose), so a sweep renders what a real robot would see.

    sim://?world=demo&place=NAME&x=0.0&y=0.0&heading=37.0&seed=1&robot=sim&pose_file=PATH

Options (all optional): world (demo), place (""), x, y (metres from the place's reference
panorama, 0), heading (true start heading in degrees, 37: deliberately not a multiple of
10), seed (1), robot (name the sim camera looks up, "sim"), pose_file (also publish the
true pose there, for a camera in another process), speed (time scale, 1.0; 4 runs four
times faster than real time), rot_vel (deg/s, 100), rot_accel (deg/s^2, 300),
rot_sd_deg and rot_bias_deg (true-vs-odometry turn error per 10 degrees, 1.0 and 0.2).

Time advances lazily: each call integrates the motion since the previous one, so no
thread runs and the same calls at the same times give the same result.
"""

from __future__ import annotations

import threading
import time
from typing import TypedDict, cast
from urllib.parse import parse_qsl, urlsplit

from hal import sim_pose
from hal.base import Base, BaseInfo, BaseStatus, Pose
from hal.kinematics import DiffDriveModel, ErrorModel, MotionLimits, wrap_deg
from robotd.errors import HalError, HalTimeoutError, SafetyStopError, UrlError

_DEFAULTS: dict[str, str] = {
    "world": "demo", "place": "", "x": "0.0", "y": "0.0", "heading": "37.0", "seed": "1",
    "robot": "sim", "pose_file": "", "speed": "1.0", "rot_vel": "100", "rot_accel": "300",
    "rot_sd_deg": "1.0", "rot_bias_deg": "0.2",
}  # fmt: skip
_FLOATS = ("x", "y", "heading", "speed", "rot_vel", "rot_accel", "rot_sd_deg", "rot_bias_deg")
STEP_S = 0.005  # integration step (simulated seconds)
POSE_FILE_PERIOD_S = 0.05


class SimOptions(TypedDict):
    """The options of a sim:// URL, parsed (see the module docstring)."""

    world: str
    place: str
    robot: str
    pose_file: str
    x: float
    y: float
    heading: float
    speed: float
    rot_vel: float
    rot_accel: float
    rot_sd_deg: float
    rot_bias_deg: float
    seed: int


def parse_sim_url(url: str) -> SimOptions:
    """Options of a sim:// URL, typed. Raises UrlError listing the valid options."""
    parts = urlsplit(url)
    if parts.scheme != "sim":
        raise UrlError(f"not a sim URL: {url!r}; expected sim://?world=demo&place=NAME&heading=37")
    given = dict(parse_qsl(parts.query, keep_blank_values=True))
    unknown = sorted(set(given) - set(_DEFAULTS))
    if unknown:
        raise UrlError(
            f"unknown option(s) {unknown} in {url!r}; valid options: {', '.join(_DEFAULTS)}"
        )
    raw = {**_DEFAULTS, **given}
    try:
        floats = {k: float(raw[k]) for k in _FLOATS}
        seed = int(raw["seed"])
    except ValueError as err:
        raise UrlError(f"bad number in {url!r}: {err}") from None
    for k in ("speed", "rot_vel", "rot_accel"):
        if not floats[k] > 0:
            raise UrlError(f"option {k} in {url!r} must be > 0, got {floats[k]}")
    # the keys are _DEFAULTS', each converted as SimOptions says
    strings = {k: raw[k] for k in ("world", "place", "robot", "pose_file")}
    return cast(SimOptions, {**strings, **floats, "seed": seed})


class SimBase(Base):
    """A simulated P2-DX turning on the spot. Fault hooks: `inject_fault("estop" | "stall"
    | "bumper" | "clear")`."""

    def __init__(self, url: str) -> None:
        super().__init__(url)
        o = self.opts = parse_sim_url(url)
        self._lock = threading.RLock()
        self.model = DiffDriveModel(
            MotionLimits(
                rot_vel_max_deg_s=o["rot_vel"],
                rot_accel_deg_s2=o["rot_accel"],
                rot_decel_deg_s2=o["rot_accel"],
            ),
            ErrorModel(o["rot_sd_deg"], o["rot_bias_deg"], o["seed"]),
            true_heading_deg=o["heading"],
        )
        self._speed = float(o["speed"])
        self._t_last = time.monotonic()
        self._connected = False
        self.motors_enabled = False
        self.estop = False
        self.stall = False
        self.bumper = 0
        self._pose_written = 0.0

    # --- simulation -----------------------------------------------------------------------
    def _advance(self) -> None:
        with self._lock:
            now = time.monotonic()
            sim_dt = min((now - self._t_last) * self._speed, 30.0)
            self._t_last = now
            while sim_dt > 1e-9:
                dt = min(STEP_S, sim_dt)
                self.model.step(dt)
                sim_dt -= dt
            if self.opts["pose_file"] and (now - self._pose_written >= POSE_FILE_PERIOD_S):
                self._pose_written = now
                sim_pose.write_pose_file(str(self.opts["pose_file"]), self._true_pose())

    def true_pose(self) -> sim_pose.TruePose:
        """Where the robot truly is (what the sim camera renders)."""
        self._advance()
        with self._lock:
            return self._true_pose()

    def _true_pose(self) -> sim_pose.TruePose:
        m, o = self.model, self.opts
        return sim_pose.TruePose(
            str(o["world"]),
            str(o["place"]),
            float(o["x"]) + m.true_x_mm / 1000.0,
            float(o["y"]) + m.true_y_mm / 1000.0,
            wrap_deg(m.true_heading_deg),
            m.moving,
        )

    def inject_fault(self, kind: str) -> None:
        """Press the e-stop, stall a wheel, press a bumper, or clear all ("clear")."""
        with self._lock:
            self._advance()
            if kind == "estop":
                self.estop = True
                self.motors_enabled = False
                self.model.emergency_stop()
            elif kind == "stall":
                self.stall = True
                self.model.hold()
            elif kind == "bumper":
                self.bumper = 0b1
                self.model.hold()
            elif kind == "clear":
                self.estop = self.stall = False
                self.bumper = 0
            else:
                raise ValueError(f"unknown fault {kind!r}: expected estop, stall, bumper or clear")

    # --- the contract -----------------------------------------------------------------------
    def _require(self) -> None:
        if self._closed:
            raise HalError("sim base is closed")
        if not self._connected:
            raise HalError("sim base is not connected: connect() first")

    def _connect(self, timeout_s: float) -> BaseInfo:
        if self._closed:
            raise HalError("sim base is closed")
        with self._lock:
            self._advance()
            self.model.hold()  # zero velocity on (re)connect, as the real driver does
            self.motors_enabled = not self.estop
            self._connected = True
        sim_pose.register(str(self.opts["robot"]), self)
        if self.opts["pose_file"]:
            sim_pose.write_pose_file(str(self.opts["pose_file"]), self._true_pose())
        return BaseInfo(
            name=str(self.opts["robot"]), robot_class="Pioneer", subclass="p2dx", firmware="sim"
        )

    def _status(self) -> BaseStatus:
        self._require()
        self._advance()
        with self._lock:
            m = self.model
            return BaseStatus(
                pose=Pose(m.odo_x_mm, m.odo_y_mm, wrap_deg(m.odo_heading_deg)),
                trans_vel_mm_s=m.trans_vel_mm_s, rot_vel_deg_s=m.rot_vel_deg_s, battery_v=13.0,
                left_stall=self.stall, right_stall=self.stall, bumpers_front=self.bumper,
                bumpers_rear=0, motors_enabled=self.motors_enabled, estop=self.estop,
                stamp_s=time.monotonic(),
            )  # fmt: skip

    def _rotate_by(self, angle_deg: float, timeout_s: float, tolerance_deg: float) -> BaseStatus:
        deadline = time.monotonic() + timeout_s
        st = self._status()
        self._check_safe(st)
        if not st.motors_enabled:
            raise HalError("sim base motors are disabled")
        mark = self._interrupts
        with self._lock:
            target = self.model.odo_heading_deg + angle_deg
            self.model.turn_to(target)
        while True:
            st = self._status()
            try:
                self._check_safe(st)
                if self._interrupted_since(mark):
                    raise SafetyStopError("turn interrupted by stop() or emergency_stop()")
            except SafetyStopError:
                self._halt()
                raise
            with self._lock:
                err = target - self.model.odo_heading_deg
            if abs(err) <= tolerance_deg and not st.moving:
                return st
            if time.monotonic() >= deadline:
                self._halt()
                raise HalTimeoutError(
                    f"sim turn of {angle_deg:+.1f} deg not done within {timeout_s} s; stopped"
                )
            time.sleep(0.002)

    def _check_safe(self, st: BaseStatus) -> None:
        fault = st.safety_fault
        if fault is not None:
            raise SafetyStopError(f"{fault} on the sim base; motion stopped")

    def _halt(self) -> None:
        with self._lock:
            self.model.stop()

    def _stop(self, timeout_s: float) -> None:
        self._require()
        self._halt()
        deadline = time.monotonic() + timeout_s
        while self._status().moving:
            if time.monotonic() >= deadline:
                raise HalTimeoutError(f"sim base still moving {timeout_s} s after stop")
            time.sleep(0.002)

    def _emergency_stop(self) -> None:
        with self._lock:
            self.model.emergency_stop()

    def _close(self) -> None:
        with self._lock:
            if self._connected:
                self._advance()
                self.model.hold()
            self.motors_enabled = False
        if self.opts["pose_file"] and self._connected:
            sim_pose.write_pose_file(str(self.opts["pose_file"]), self._true_pose())
        sim_pose.unregister(str(self.opts["robot"]))
