"""Where the simulated robot truly is, shared between a sim base and the sim camera.

The sim camera renders at the base's *true* pose (not its drifting odometry). In one
process the sim base registers itself by name (``sim://?robot=NAME``); across processes
(the ARCOS emulator drives the base, robotd runs the camera) the emulator writes the true
pose to a small JSON file, replaced atomically, and the camera reads it (``pose_file=PATH``).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

from robotd.errors import HalError


@dataclass(frozen=True)
class TruePose:
    """Where the sim robot truly is. `place` is the world place it was put down in;
    `x_m`, `y_m` are metres from that place's reference panorama (the first the manifest
    lists for it), along the world frame's axes; `heading_deg` is CCW in the world frame;
    `moving` is true while the wheels turn (the camera blurs then)."""

    world: str
    place: str
    x_m: float
    y_m: float
    heading_deg: float
    moving: bool = False


class PoseSource(Protocol):
    def true_pose(self) -> TruePose: ...


_registry: dict[str, PoseSource] = {}
_lock = threading.Lock()


def register(name: str, source: PoseSource) -> None:
    with _lock:
        _registry[name] = source


def unregister(name: str, source: PoseSource | None = None) -> None:
    """Forget `name`; given `source`, only while `name` is still that source (a base
    closed after another of its name connected must not unregister the newer one)."""
    with _lock:
        if source is None or _registry.get(name) is source:
            _registry.pop(name, None)


def lookup(name: str) -> PoseSource:
    with _lock:
        src, names = _registry.get(name), sorted(_registry)
    if src is None:
        here = ", ".join(map(repr, names))
        raise HalError(
            f"no sim base named {name!r} in this process "
            + (
                f"(sim bases here: {here}; the camera's robot= names the base URL's robot=)"
                if names
                else "(start the sim base first; beside an ARCOS base or the emulator, "
                "the sim camera reads the emulator's --pose-file: sim://?pose_file=PATH)"
            )
        )
    return src


def write_pose_file(path: str | os.PathLike[str], pose: TruePose) -> None:
    """Replace `path` atomically with `pose` as JSON (readers never see half a file)."""
    write_json(path, asdict(pose))


def write_json(path: str | os.PathLike[str], data: object) -> None:
    """Replace `path` atomically with `data` as JSON."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)  # no temporary files left beside it
        raise


class FilePoseSource:
    """Reads the pose another process writes with `write_pose_file`."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def true_pose(self) -> TruePose:
        """The pose in the file. HalError naming the file (and the key) where it cannot be
        read or a value is not what TruePose holds: a string for a number would fail deep
        in the renderer, a NaN heading would render a blank frame."""
        try:
            raw = json.loads(self.path.read_text())
            pose = TruePose(**raw)
        except (OSError, ValueError, TypeError) as err:
            raise HalError(f"cannot read the sim pose file {self.path}: {err}") from err
        for key in ("world", "place"):
            if not isinstance(raw[key], str):
                raise HalError(f"sim pose file {self.path}: {key} must be a string")
        for key in ("x_m", "y_m", "heading_deg"):
            value = raw[key]
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (ok and math.isfinite(value)):
                raise HalError(
                    f"sim pose file {self.path}: {key} must be a finite number, got {value!r}"
                )
        if not isinstance(pose.moving, bool):
            raise HalError(f"sim pose file {self.path}: moving must be true or false")
        return pose
