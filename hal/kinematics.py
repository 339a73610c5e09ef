"""The motion model shared by the sim base and the ARCOS emulator.

A differential-drive base that turns on the spot (and drives straight, for completeness):
velocity commands (like RVEL/VEL) and heading targets (like DHEAD/HEAD) are followed
under velocity and acceleration limits; a heading target is approached on the braking
curve v = sqrt(2 a d), so it lands without overshoot, as the firmware's servo does.

Two headings are kept: the *odometric* one (what the wheel encoders say; the firmware's
servo works on it) and the *true* one (where the robot really points). Each rotation
segment (from rest to rest) gets a scale error drawn from a seeded generator, so the true
turn differs from the odometric by about `rot_sd_deg` (plus `rot_bias_deg`) per 10 degrees,
and runs repeat.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

#: Below these the wheels count as stopped.
ROT_EPS_DEG_S = 0.05
TRANS_EPS_MM_S = 0.5


@dataclass
class MotionLimits:
    """Velocity and acceleration limits (positive numbers), as SETRV/SETRA/SETV/SETA set."""

    rot_vel_max_deg_s: float = 100.0
    rot_accel_deg_s2: float = 100.0
    rot_decel_deg_s2: float = 100.0
    trans_vel_max_mm_s: float = 400.0
    trans_accel_mm_s2: float = 300.0
    trans_decel_mm_s2: float = 300.0
    #: An e-stop brakes this hard (it overrides the configured deceleration).
    estop_decel_deg_s2: float = 2000.0
    estop_decel_mm_s2: float = 3000.0


@dataclass(frozen=True)
class ErrorModel:
    """True-vs-odometry rotation error, per 10 degrees of turn, drawn per rotation segment."""

    rot_sd_deg: float = 1.0
    rot_bias_deg: float = 0.2
    seed: int | None = 0

    def draw_scale(self, rng: random.Random) -> float:
        return (
            1.0 + (self.rot_bias_deg + rng.gauss(0.0, self.rot_sd_deg)) / 10.0
            if (self.rot_sd_deg or self.rot_bias_deg)
            else 1.0
        )


def _approach(v: float, target: float, up: float, down: float, dt: float) -> float:
    """Move velocity v toward target, accelerating by at most `up`*dt away from zero
    and braking by at most `down`*dt toward it."""
    if v == target:
        return v
    # Speeding up in the current direction uses accel; slowing or reversing uses decel.
    rate = up if (abs(target) > abs(v) and v * target >= 0) else down
    step = rate * dt
    if abs(target - v) <= step:
        return target
    return v + math.copysign(step, target - v)


class DiffDriveModel:
    """State and integration of a turning base. Call `step(dt)` with seconds; not thread-safe."""

    def __init__(
        self,
        limits: MotionLimits | None = None,
        errors: ErrorModel | None = None,
        true_heading_deg: float = 0.0,
        odo_heading_deg: float = 0.0,
    ) -> None:
        self.limits = limits or MotionLimits()
        self.errors = errors or ErrorModel(rot_sd_deg=0.0, rot_bias_deg=0.0)
        self._rng = random.Random(self.errors.seed)
        self.odo_heading_deg = odo_heading_deg  # unwrapped
        self.true_heading_deg = true_heading_deg  # unwrapped
        self.odo_x_mm = self.odo_y_mm = 0.0
        self.true_x_mm = self.true_y_mm = 0.0
        self.rot_vel_deg_s = 0.0
        self.trans_vel_mm_s = 0.0
        self.rot_target_vel = 0.0
        self.trans_target_vel = 0.0
        self.heading_target_deg: float | None = None  # odometric, unwrapped
        self.estopped = False
        self._scale = 1.0
        self._segment_open = False

    # --- commands -----------------------------------------------------------------
    def set_rot_vel(self, deg_s: float) -> None:
        """Velocity-mode turning (RVEL); cancels a heading target."""
        self.estopped = False
        self.heading_target_deg = None
        lim = self.limits.rot_vel_max_deg_s
        self.rot_target_vel = max(-lim, min(lim, deg_s))

    def turn_by(self, delta_deg: float) -> None:
        """Turn by `delta_deg` from the current odometric heading (DHEAD)."""
        self.turn_to(self.odo_heading_deg + delta_deg)

    def turn_to(self, odo_heading_deg: float) -> None:
        """Turn to an odometric heading (unwrapped degrees)."""
        self.estopped = False
        self.heading_target_deg = odo_heading_deg

    def head_to(self, heading_deg: float) -> None:
        """Turn to an absolute heading the short way round (HEAD, wrapped degrees)."""
        diff = (heading_deg - self.odo_heading_deg + 180.0) % 360.0 - 180.0
        self.turn_to(self.odo_heading_deg + diff)

    def set_trans_vel(self, mm_s: float) -> None:
        self.estopped = False
        lim = self.limits.trans_vel_max_mm_s
        self.trans_target_vel = max(-lim, min(lim, mm_s))

    def stop(self) -> None:
        """Decelerate to rest with the configured deceleration (STOP)."""
        self.heading_target_deg = None
        self.rot_target_vel = 0.0
        self.trans_target_vel = 0.0

    def emergency_stop(self) -> None:
        """Brake at the e-stop deceleration (E_STOP)."""
        self.stop()
        self.estopped = True

    def hold(self) -> None:
        """Stop at once, zero velocity this instant (motors disabled)."""
        self.stop()
        self.rot_vel_deg_s = 0.0
        self.trans_vel_mm_s = 0.0

    # --- state --------------------------------------------------------------------
    @property
    def moving(self) -> bool:
        return abs(self.rot_vel_deg_s) > ROT_EPS_DEG_S or abs(self.trans_vel_mm_s) > TRANS_EPS_MM_S

    @property
    def busy(self) -> bool:
        """Moving, or still having somewhere to go."""
        return (
            self.moving
            or self.heading_target_deg is not None
            or bool(self.rot_target_vel or self.trans_target_vel)
        )

    def step(self, dt: float) -> None:
        """Advance by `dt` seconds (use small steps, 10 ms or less, for smooth braking)."""
        if dt <= 0:
            return
        lim = self.limits
        decel = lim.estop_decel_deg_s2 if self.estopped else lim.rot_decel_deg_s2
        if self.heading_target_deg is not None:
            err = self.heading_target_deg - self.odo_heading_deg
            # Braking curve, one step early so the discrete brake still lands on target.
            d = max(0.0, abs(err) - abs(self.rot_vel_deg_s) * dt)
            want = math.copysign(
                min(lim.rot_vel_max_deg_s, math.sqrt(2 * lim.rot_decel_deg_s2 * d)), err
            )
            v = _approach(self.rot_vel_deg_s, want, lim.rot_accel_deg_s2, decel, dt)
            if abs(err) <= abs(v) * dt or (abs(err) < 0.02 and abs(v) < 1.0):
                # Lands this step: settle exactly on the target and end the segment.
                dv, v = err, 0.0
                self.heading_target_deg = None
            else:
                dv = v * dt
        else:
            v = _approach(self.rot_vel_deg_s, self.rot_target_vel, lim.rot_accel_deg_s2, decel, dt)
            dv = 0.5 * (v + self.rot_vel_deg_s) * dt
        self._integrate_rotation(dv)
        self.rot_vel_deg_s = v

        tdec = lim.estop_decel_mm_s2 if self.estopped else lim.trans_decel_mm_s2
        tv = _approach(self.trans_vel_mm_s, self.trans_target_vel, lim.trans_accel_mm_s2, tdec, dt)
        ds = 0.5 * (tv + self.trans_vel_mm_s) * dt
        self.trans_vel_mm_s = tv
        if ds:
            o = math.radians(self.odo_heading_deg)
            t = math.radians(self.true_heading_deg)
            self.odo_x_mm += ds * math.cos(o)
            self.odo_y_mm += ds * math.sin(o)
            self.true_x_mm += ds * math.cos(t)
            self.true_y_mm += ds * math.sin(t)
        if not self.moving and self.heading_target_deg is None:
            self._segment_open = False

    def _integrate_rotation(self, d_odo: float) -> None:
        if d_odo and not self._segment_open:
            self._segment_open = True
            self._scale = self.errors.draw_scale(self._rng)
        self.odo_heading_deg += d_odo
        self.true_heading_deg += d_odo * self._scale

    def reset_odometry(self) -> None:
        """SETO: odometry back to (0, 0, 0); the true pose is kept."""
        self.odo_x_mm = self.odo_y_mm = 0.0
        self.odo_heading_deg = 0.0
        self.heading_target_deg = None


def wrap_deg(angle: float) -> float:
    """`angle` wrapped to [-180, 180)."""
    return (angle + 180.0) % 360.0 - 180.0
