"""The simulated camera: renders the sim world at the sim base's *true* pose.

    sim://?robot=sim                       the pose source registered in this process
    sim://?pose_file=/run/placerec/pose.json   the pose another process writes

Options (all optional): world (demo or a world folder; default: the pose's own world),
width (640), height (480), hfov (48.8 deg), fps (15), seed (0), imperfect (robot | none:
the preset the options below start from), noise (grey levels sd), exposure (sd, stops:
a jitter per frame), exposure_ev (a constant offset, stops: -2 a room in a quarter of the
light, +2 one bright enough to clip), wb (white-balance sd), blur (px while moving), jpeg
(quality, 0 = off), tilt and roll (sd of the fixed mount error, deg), env (0 | 1: the
environment-changed scene), and for drills outage_after (frames) with outage_s (3): after
that many frames no frame comes for outage_s seconds, once, as from a USB camera unplugged
and back (grab times out).

Frames come on a clock of `fps` from open(); grab(not_before_s) waits for the first frame
instant at or after max(now, not_before_s), samples the true pose then (so a frame is
never from before the robot stopped), renders the place's nearest panorama with parallax
where the layout is known, and applies the imperfections (motion blur while moving).
The frame's stamp is that instant. HalTimeoutError if the instant lies beyond timeout_s.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np
from pydantic import ValidationError

from hal import sim_pose
from hal.camera import Camera, Frame
from hal.device import check_no_location, url_options
from hal.world.envchange import apply_env_change
from hal.world.imperfect import Imperfections, apply_photometric
from hal.world.manifest import World, load_world, point_in_polygon
from hal.world.render import CameraModel, ViewRenderer
from robotd.errors import DatasetError, DeviceNotFoundError, HalError, HalTimeoutError, UrlError

_FORMAT = (
    "sim://?robot=NAME or sim://?pose_file=PATH, options world, width, height, hfov, fps, "
    "seed, imperfect=robot|none, noise, exposure, exposure_ev, wb, blur, jpeg, tilt, roll, env, "
    "outage_after, outage_s"
)
_IMPERFECTION_KEYS = {
    "noise": "noise_sd", "exposure": "exposure_sd_ev", "exposure_ev": "exposure_ev",
    "wb": "white_balance_sd",
    "blur": "motion_blur_px", "jpeg": "jpeg_quality", "tilt": "tilt_sd_deg", "roll": "roll_sd_deg",
}  # fmt: skip
_KEYS = {
    "robot",
    "pose_file",
    "world",
    "width",
    "height",
    "hfov",
    "fps",
    "seed",
    "imperfect",
    "env",
    "outage_after",
    "outage_s",
}


@dataclass(frozen=True)
class SimCameraOptions:
    """The parsed options of a sim camera URL."""

    robot: str
    pose_file: str
    world: str
    camera: CameraModel
    fps: float
    seed: int
    env: bool
    imperfections: Imperfections
    outage_after: int | None = None
    outage_s: float = 3.0


def parse_camera_url(url: str) -> SimCameraOptions:
    """Typed options of a sim camera URL. Raises UrlError naming the option that is wrong
    (unknown, given twice, empty, not a finite number, out of range), repeating the
    expected format."""
    parts = urlsplit(url)
    if parts.scheme != "sim":
        raise UrlError(f"not a sim camera URL: {url!r}; expected {_FORMAT}")
    check_no_location(url, _FORMAT)
    given = url_options(url)
    unknown = sorted(set(given) - _KEYS - set(_IMPERFECTION_KEYS))
    if unknown:
        raise UrlError(f"unknown option(s) {unknown} in {url!r}; expected {_FORMAT}")
    if "robot" in given and "pose_file" in given:
        raise UrlError(f"give robot or pose_file, not both, in {url!r}; expected {_FORMAT}")
    for key in ("robot", "pose_file", "world"):
        if key in given and not given[key]:
            raise UrlError(f"option {key} in {url!r} is empty; expected {_FORMAT}")
    preset = given.get("imperfect", "robot")
    if preset not in ("robot", "none"):
        raise UrlError(f"imperfect must be robot or none in {url!r}, got {preset!r}")
    env = given.get("env", "0")
    if env not in ("0", "1"):
        raise UrlError(f"option env in {url!r} must be 0 or 1, got {env!r}")

    def number(key: str, default: float, integer: bool = False) -> float:
        text = given.get(key)
        if text is None:
            return default
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise UrlError(f"option {key} in {url!r} must be {kind}, got {text!r}") from None
        if not math.isfinite(value):  # inf passes >= 0 and then breaks the frame clock
            raise UrlError(f"option {key} in {url!r} must be a finite number, got {text!r}")
        return value

    fps = number("fps", 15.0)
    if not fps > 0:
        raise UrlError(f"option fps in {url!r} must be > 0, got {fps}")
    seed = int(number("seed", 0, integer=True))
    if seed < 0:
        raise UrlError(f"option seed in {url!r} must be >= 0, got {seed}")
    width, height = int(number("width", 640, True)), int(number("height", 480, True))
    hfov = number("hfov", 48.8)
    try:
        camera = CameraModel(width, height, hfov)
    except ValueError as err:
        raise UrlError(f"bad width, height or hfov in {url!r}: {err}") from None
    outage_after = int(number("outage_after", 0, integer=True)) if "outage_after" in given else None
    outage_s = number("outage_s", 3.0)
    if (outage_after is not None and outage_after < 0) or outage_s < 0:
        raise UrlError(f"options outage_after and outage_s in {url!r} must be >= 0")
    base = Imperfections() if preset == "robot" else Imperfections.none()
    upd = {
        name: number(key, 0, integer=name == "jpeg_quality")
        for key, name in _IMPERFECTION_KEYS.items()
        if key in given
    }
    try:
        imperfections = Imperfections.model_validate({**base.model_dump(), **upd})
    except ValidationError as err:
        first = err.errors()[0]
        key = next(k for k, n in _IMPERFECTION_KEYS.items() if n == first["loc"][0])
        raise UrlError(
            f"option {key} in {url!r}: {first['msg']}, got {given[key]!r}; expected {_FORMAT}"
        ) from None
    return SimCameraOptions(
        robot=given.get("robot", "" if "pose_file" in given else "sim"),
        pose_file=given.get("pose_file", ""),
        world=given.get("world", ""),
        camera=camera,
        fps=fps,
        seed=seed,
        env=env == "1",
        imperfections=imperfections,
        outage_after=outage_after,
        outage_s=outage_s,
    )


class SimCamera(Camera):
    """A camera that shows what the sim robot would see."""

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.opts = parse_camera_url(url)
        self._imp = self.opts.imperfections
        self._lock = threading.Lock()
        self._renderers: dict[str, ViewRenderer] = {}
        self._source: sim_pose.PoseSource | None = None
        self._seq = 0
        self._t0 = 0.0
        self._outage_until: float | None = None  # once begun (outage_after), its end
        self._rng = np.random.default_rng(self.opts.seed)
        # The mount's tilt and roll are fixed for this camera: drawn once from the seed.
        imp = self._imp
        self._pitch = float(self._rng.normal(0, imp.tilt_sd_deg)) if imp.tilt_sd_deg else 0.0
        self._roll = float(self._rng.normal(0, imp.roll_sd_deg)) if imp.roll_sd_deg else 0.0

    def reseed(self, seed: int) -> None:
        """Draw the frames' noise and exposure from here on from `seed` (with the URL's),
        the mount's tilt and roll kept: a benchmark that puts the robot down again reseeds
        per put-down, so a sweep sees the same noise whatever other sweeps ran before it."""
        with self._lock:
            self._rng = np.random.default_rng([self.opts.seed, seed])

    # --- the contract -----------------------------------------------------------------
    def _open(self, timeout_s: float) -> None:
        if self._closed:
            raise HalError("sim camera is closed")
        if self.opts.pose_file:
            self._source = sim_pose.FilePoseSource(self.opts.pose_file)
        else:
            self._source = _NamedSource(self.opts.robot)
        if self.opts.world:
            self._renderer(self.opts.world)  # load now: fail at open, not mid-sweep
        self._t0 = time.monotonic()

    def _grab(self, timeout_s: float, not_before_s: float | None) -> Frame:
        if self._closed:
            raise HalError("sim camera is closed")
        source = self._source
        if source is None:
            raise HalError("sim camera is not open: open() first")
        now = time.monotonic()
        deadline = now + timeout_s
        self._outage(now, deadline)
        wanted = max(now, not_before_s if not_before_s is not None else now)
        period = 1.0 / self.opts.fps
        instant = self._t0 + math.ceil((wanted - self._t0) / period - 1e-9) * period
        if instant > deadline:
            time.sleep(max(0.0, deadline - time.monotonic()))
            raise HalTimeoutError(
                f"sim camera: next frame at {instant:.3f} s (not_before_s={not_before_s}) is "
                f"beyond the {timeout_s} s timeout"
            )
        time.sleep(max(0.0, instant - time.monotonic()))
        pose = source.true_pose()
        with self._lock:
            image = self._render(pose)
            self._seq += 1
            return Frame(image=image, stamp_s=instant, seq=self._seq)

    def _outage(self, now: float, deadline: float) -> None:
        """HalTimeoutError, at the grab's deadline, within the one outage of `outage_after`."""
        after = self.opts.outage_after
        if after is None:
            return
        if self._outage_until is None and self._seq >= after:
            self._outage_until = now + self.opts.outage_s
        if self._outage_until is not None and now < self._outage_until:
            time.sleep(max(0.0, min(deadline, self._outage_until) - now))
            if time.monotonic() < self._outage_until:
                raise HalTimeoutError(
                    f"sim camera: no frame (an outage of {self.opts.outage_s:g} s after "
                    f"{after} frames: outage_after)"
                )

    def _close(self) -> None:
        self._renderers.clear()

    # --- rendering --------------------------------------------------------------------
    def _renderer(self, world_ref: str) -> ViewRenderer:
        r = self._renderers.get(world_ref)
        if r is None:
            try:
                world = load_world(world_ref or "demo")
            except DatasetError as err:
                raise DeviceNotFoundError(
                    f"sim camera: cannot load world {world_ref!r}: {err}"
                ) from err
            r = ViewRenderer(world, self.opts.camera)
            if self.opts.env:
                _change_environment(world, r, self.opts.seed)
            self._renderers[world_ref] = r
        return r

    def _render(self, pose: sim_pose.TruePose) -> np.ndarray:
        r = self._renderer(self.opts.world or pose.world)
        place = pose.place or r.world.places[0].id
        try:
            here = r.world.place(place)
        except DatasetError as err:
            raise HalError(f"sim camera: {err}") from err
        room, ref = here.layout, here.reference
        if room is not None and not point_in_polygon(
            ref.x_m + pose.x_m, ref.y_m + pose.y_m, room.floor_polygon_m
        ):
            # outside the walls every ray meets them from behind: a wrong view, silently
            raise HalError(
                f"sim camera: the robot at ({pose.x_m}, {pose.y_m}) m from place {place!r}'s "
                "reference panorama is outside its room"
            )
        try:
            view = r.render_offset(
                place, pose.x_m, pose.y_m, pose.heading_deg, self._pitch, self._roll
            )
        except DatasetError as err:
            raise HalError(f"sim camera: {err}") from err
        return apply_photometric(view.image, self._rng, self._imp, moving=pose.moving)


class _NamedSource:
    """The pose source registered under `name`, looked up at each grab (so the camera may
    be opened before the base connects)."""

    def __init__(self, name: str) -> None:
        self.name = name

    def true_pose(self) -> sim_pose.TruePose:
        return sim_pose.lookup(self.name).true_pose()


def _change_environment(world: World, renderer: ViewRenderer, seed: int) -> None:
    """Apply one seeded environment change to every panorama of `world` (robustness runs)."""
    for i, place in enumerate(world.places):
        for j, pano in enumerate(place.panoramas):
            rng = np.random.default_rng([seed, 7, i, j])
            img = apply_env_change(renderer.panorama_image(place, pano), place, pano, rng)
            renderer.set_override(place.id, pano.id, img)
