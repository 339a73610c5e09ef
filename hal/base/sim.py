"""The simulated base: turns on the spot under velocity and acceleration limits
(hal.kinematics), reports odometry that drifts from the true pose, and tells the sim
camera where it truly is (hal.sim_pose), so a sweep renders what a real robot would see.

    sim://?world=demo&place=NAME&x=0.0&y=0.0&heading=37.0&seed=1&robot=sim&pose_file=PATH

Options (all optional): world (demo), place (""), x, y (metres from the place's reference
panorama, 0), heading (true start heading in degrees, 37: deliberately not a multiple of
10), seed (1), robot (name the sim camera looks up, "sim"), pose_file (also publish the
true pose there, for a camera in another process), state (keep the robot's true pose and
odometry in this file, so a base made again with the same placing options, robotd
restarted or crashed, finds the robot where it was, as a real one stays put), speed
(time scale, 1.0; 4 runs four times faster than real time), rot_vel (deg/s, 100),
rot_accel (deg/s^2, 300), rot_sd_deg and rot_bias_deg (true-vs-odometry turn error per 10
degrees, 1.0 and 0.2).

Time advances lazily: each call integrates the motion since the previous one, so no
thread runs and the same calls at the same times give the same result.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from pathlib import Path
from typing import TypedDict, cast
from urllib.parse import urlsplit

from hal import sim_pose
from hal.base import Base, BaseInfo, BaseStatus, Pose
from hal.device import check_no_location, url_options
from hal.kinematics import DiffDriveModel, ErrorModel, MotionLimits, wrap_deg
from robotd.errors import DatasetError, HalError, HalTimeoutError, SafetyStopError, UrlError

_DEFAULTS: dict[str, str] = {
    "world": "demo", "place": "", "x": "0.0", "y": "0.0", "heading": "37.0", "seed": "1",
    "robot": "sim", "pose_file": "", "state": "", "speed": "1.0", "rot_vel": "100",
    "rot_accel": "300", "rot_sd_deg": "1.0", "rot_bias_deg": "0.2",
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
    state: str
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
    """Options of a sim:// URL, typed. Raises UrlError naming the option that is wrong
    (unknown, given twice, not a finite number, out of range), listing the valid ones."""
    parts = urlsplit(url)
    if parts.scheme != "sim":
        raise UrlError(f"not a sim URL: {url!r}; expected sim://?world=demo&place=NAME&heading=37")
    check_no_location(url, "sim://?world=demo&place=NAME&heading=37")
    given = url_options(url)
    unknown = sorted(set(given) - set(_DEFAULTS))
    if unknown:
        raise UrlError(
            f"unknown option(s) {unknown} in {url!r}; valid options: {', '.join(_DEFAULTS)}"
        )
    raw = {**_DEFAULTS, **given}
    floats: dict[str, float] = {}
    for k in _FLOATS:
        try:
            floats[k] = float(raw[k])
        except ValueError:
            raise UrlError(f"option {k} in {url!r} must be a number, got {raw[k]!r}") from None
        # NaN or inf would pass every range check below and poison the pose
        if not math.isfinite(floats[k]):
            raise UrlError(f"option {k} in {url!r} must be a finite number, got {raw[k]!r}")
    try:
        seed = int(raw["seed"])
    except ValueError:
        raise UrlError(f"option seed in {url!r} must be an integer, got {raw['seed']!r}") from None
    if seed < 0:
        # random.Random takes |seed|: seed=-3 would silently repeat seed=3's run
        raise UrlError(f"option seed in {url!r} must be >= 0, got {seed}")
    for k in ("speed", "rot_vel", "rot_accel"):
        if not floats[k] > 0:
            raise UrlError(f"option {k} in {url!r} must be > 0, got {floats[k]}")
    if floats["rot_sd_deg"] < 0:
        raise UrlError(f"option rot_sd_deg in {url!r} must be >= 0, got {floats['rot_sd_deg']}")
    if not raw["robot"]:
        raise UrlError(f"option robot in {url!r} must name the base (the sim camera's robot=)")
    _check_place(url, raw["world"], raw["place"])
    # the keys are _DEFAULTS', each converted as SimOptions says
    strings = {k: raw[k] for k in ("world", "place", "robot", "pose_file", "state")}
    return cast(SimOptions, {**strings, **floats, "seed": seed})


def _check_place(url: str, world_ref: str, place: str) -> None:
    """The URL's world loads and holds its place (its manifest only, a millisecond): a
    typo fails where the URL is parsed (robotd's start, --print-config), not at the first
    sweep's first frame, when the sim camera renders there."""
    from hal.world.manifest import load_world

    try:
        world = load_world(world_ref, check_files=False)
        if place:
            world.place(place)
    except DatasetError as err:
        raise UrlError(f"option world or place in {url!r}: {err}") from None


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
        self._pose_published: sim_pose.TruePose | None = None
        self._kept = SimState(o) if o["state"] else None
        if self._kept is not None:
            self._kept.restore(self.model)
        # the pose goes out to a file: the camera's pose file, the state file, or both
        self._publishes = bool(o["pose_file"]) or self._kept is not None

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
            if self._publishes:
                pose = self._true_pose()
                # A pose at rest goes out at once: the camera in the other process renders
                # it right after a turn returns, when no further call may come to write it.
                # Mid-turn poses at most every POSE_FILE_PERIOD_S.
                due = now - self._pose_written >= POSE_FILE_PERIOD_S
                if pose != self._pose_published and (due or not pose.moving):
                    self._publish(pose, now)

    def _publish(self, pose: sim_pose.TruePose, now: float) -> None:
        """Write `pose` to the pose file, and the state to its file. HalError naming the
        file where it cannot be."""
        path = str(self.opts["pose_file"])
        try:
            if path:
                sim_pose.write_pose_file(path, pose)
            if self._kept is not None:
                path = str(self._kept.path)
                self._kept.save(self.model)
        except OSError as err:
            raise HalError(f"sim base: cannot write {path}: {err.strerror or err}") from err
        self._pose_written = now
        self._pose_published = pose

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
            if self._publishes:
                self._publish(self._true_pose(), time.monotonic())
            self.motors_enabled = not self.estop
            self._connected = True
        sim_pose.register(str(self.opts["robot"]), self)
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
        mark = self._interrupts
        st = self._status()
        self._check_safe(st)
        if not st.motors_enabled:
            # as the ARCOS driver sends ENABLE 1 (an e-stop released leaves them off); a
            # pressed e-stop was refused just above
            with self._lock:
                self.motors_enabled = True
        try:
            # Checked and commanded under the lock stop() counts itself under: a stop()
            # that has returned is never overtaken by this turn's start.
            with self._motion_lock, self._lock:
                if self._interrupted_since(mark):
                    raise SafetyStopError("turn interrupted by stop() or emergency_stop()")
                target = self.model.odo_heading_deg + angle_deg
                self.model.turn_to(target)
            while True:
                st = self._status()
                self._check_safe(st)
                if self._interrupted_since(mark):
                    raise SafetyStopError("turn interrupted by stop() or emergency_stop()")
                with self._lock:
                    err = target - self.model.odo_heading_deg
                    # at rest by the model's own (finer) threshold, so the pose published
                    # on return is the final one, not a last creep of the wheels
                    settled = not self.model.moving
                if abs(err) <= tolerance_deg and settled:
                    return st
                if time.monotonic() >= deadline:
                    raise HalTimeoutError(
                        f"sim turn of {angle_deg:+.1f} deg not done within {timeout_s} s; stopped"
                    )
                time.sleep(0.002)
        except BaseException:
            # whatever ends a turn early (a fault, stop(), a timeout, Ctrl-C, close() from
            # another thread) leaves the base stopped, as the ARCOS driver does
            self._halt()
            raise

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
                # close() never raises for a pose file it cannot write
                with contextlib.suppress(HalError):
                    self._advance()
                self.model.hold()
                if self._publishes:
                    with contextlib.suppress(HalError):
                        self._publish(self._true_pose(), time.monotonic())
            self.motors_enabled = False
        # only this base's own entry: another base of the name may have connected since
        sim_pose.unregister(str(self.opts["robot"]), self)


# what puts the robot down: a base made with other values of these starts afresh (the
# robot carried elsewhere), one with the same finds it where the last left it
_PLACING = ("world", "place", "x", "y", "heading", "seed")
# the model's motion state kept in the file (unwrapped headings, millimetres)
_KEPT = ("true_heading_deg", "odo_heading_deg", "true_x_mm", "true_y_mm", "odo_x_mm", "odo_y_mm")


class SimState:
    """The sim robot's true pose and odometry in the `state` file, across the bases made
    of one URL: a robotd restarted mid-sweep (its crash, SIGTERM, systemd) resumes on a
    robot that stayed where it was with its odometry counting on, as ARCOS firmware's does
    across a reconnect. Without it the robot started again at its URL's heading with its
    odometry at zero, and a resumed sweep's frames were placed wrongly without a word."""

    def __init__(self, opts: SimOptions) -> None:
        self.path = Path(opts["state"])
        self.placing = {k: opts[k] for k in _PLACING}  # type: ignore[literal-required]

    def restore(self, model: DiffDriveModel) -> None:
        """The model where the file says, if it was written for this placing. HalError
        naming the file where it is not one this base writes."""
        try:
            raw = json.loads(self.path.read_text())
        except FileNotFoundError:
            return
        except (OSError, ValueError) as err:
            raise HalError(f"sim base: cannot read its state file {self.path}: {err}") from err
        values = raw.get("kept") if isinstance(raw, dict) else None
        if not isinstance(values, dict) or not all(
            isinstance(values.get(k), (int, float)) and math.isfinite(values[k]) for k in _KEPT
        ):
            raise HalError(
                f"sim base: {self.path} is not a sim robot's state file (remove it, and the "
                "robot starts at its URL's place)"
            )
        if raw.get("placing") == self.placing:
            for k in _KEPT:
                setattr(model, k, float(values[k]))

    def save(self, model: DiffDriveModel) -> None:
        kept = {k: float(getattr(model, k)) for k in _KEPT}
        sim_pose.write_json(self.path, {"placing": self.placing, "kept": kept})
