"""The camera view at any pose near a panorama, with parallax where the room layout is known.

A pinhole camera (`CameraModel`: size, 48.8 deg horizontal field of view, principal point)
stands at world (x, y) at the panorama's camera height, looking at world heading h (CCW
degrees, DESIGN.md convention), optionally pitched and rolled. For each of its pixels the
ray is cast against the layout (walls, floor, ceiling) from the *camera's* position; the
point it hits is looked up in the panorama from the *panorama's* position. So a camera
displaced by a few decimetres sees the walls shift and scale as a real one would. Without
a layout (or where a ray meets nothing) every point is taken as infinitely far: rotation
only, and `RenderedView.parallax` says so.

Occlusions inside the room are not modelled: the layout is the only depth (ZInD rooms are
empty, the demo rooms are boxes), so displacements beyond about half a metre, or close to
furniture, show stretching.
"""

from __future__ import annotations

import math
import typing  # typing.cast: `cast` here is hal.world.layout's ray cast
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from hal.world.equirect import HFOV_DEG, _rotation
from hal.world.layout import cast
from hal.world.manifest import Panorama, Place, World
from robotd.errors import DatasetError
from vision.extract import decode

#: The largest frame side: a typo of 64000 would otherwise take tens of GB per frame.
MAX_SIDE_PX = 8192


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera: `width` x `height` pixels, horizontal field of view `hfov_deg`,
    principal point offset (`cx_px`, `cy_px`) from the image centre (pixels, right/down)."""

    width: int = 640
    height: int = 480
    hfov_deg: float = HFOV_DEG
    cx_px: float = 0.0
    cy_px: float = 0.0

    def __post_init__(self) -> None:
        if not (8 <= self.width <= MAX_SIDE_PX and 8 <= self.height <= MAX_SIDE_PX):
            raise ValueError(
                f"camera size must be 8x8 to {MAX_SIDE_PX}x{MAX_SIDE_PX}, "
                f"got {self.width}x{self.height}"
            )
        if not 1.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"hfov_deg must be in [1, 170], got {self.hfov_deg}")
        if not (math.isfinite(self.cx_px) and math.isfinite(self.cy_px)):
            raise ValueError(f"principal point must be finite, got ({self.cx_px}, {self.cy_px})")

    @property
    def focal_px(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def project(self, body_fwd_left_up: np.ndarray) -> np.ndarray:
        """Pixel (u, v) of points given in the camera body frame (fwd, left, up); (.., 2)."""
        fwd, left, up = (body_fwd_left_up[..., k] for k in range(3))
        f = self.focal_px
        u = self.width / 2.0 + self.cx_px - f * left / fwd
        v = self.height / 2.0 + self.cy_px - f * up / fwd
        return np.stack([u, v], axis=-1)


@lru_cache(maxsize=8)
def _body_rays(cam: CameraModel) -> np.ndarray:
    """Unit rays (H, W, 3) of `cam` in its body frame (fwd, left, up), pixel centres."""
    f = cam.focal_px
    u = (np.arange(cam.width) + 0.5) - (cam.width / 2.0 + cam.cx_px)
    v = (np.arange(cam.height) + 0.5) - (cam.height / 2.0 + cam.cy_px)
    uu, vv = np.meshgrid(u / f, v / f)
    rays = np.stack([np.ones_like(uu), -uu, -vv], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    rays = rays.astype(np.float32)  # float32 halves the time of every per-pixel step
    rays.setflags(write=False)
    return rays


def world_rays(
    cam: CameraModel, heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> np.ndarray:
    """Unit rays (H, W, 3, float32) in the world frame (x, y, up) of `cam` looking at
    `heading_deg`."""
    rot = _rotation(heading_deg, pitch_deg, roll_deg).astype(np.float32)
    return typing.cast(np.ndarray, _body_rays(cam) @ rot.T)


def directions_to_pano_maps(
    dirs: np.ndarray, pano_yaw_deg: float, pano_width: int, pano_height: int
) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps into an equirectangular panorama whose middle column looks at world
    azimuth `pano_yaw_deg`, for world directions `dirs` (..., 3, any length)."""
    az = np.degrees(np.arctan2(dirs[..., 1], dirs[..., 0])) - pano_yaw_deg
    el = np.degrees(np.arctan2(dirs[..., 2], np.hypot(dirs[..., 0], dirs[..., 1])))
    map_x = ((0.5 - az / 360.0) * pano_width - 0.5) % pano_width
    map_y = (0.5 - el / 180.0) * pano_height - 0.5
    return map_x.astype(np.float32), map_y.astype(np.float32)


def pad_seam(pano: np.ndarray) -> np.ndarray:
    """`pano` with its first column repeated at the right, so lookups wrap at the seam."""
    return np.concatenate([pano, pano[:, :1]], axis=1)


def sample_pano(
    pano: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, padded: bool = False
) -> np.ndarray:
    """Bilinear lookup in `pano` (already `pad_seam`ed if `padded`), wrapping at the seam."""
    src = pano if padded else pad_seam(pano)
    return cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def view_directions(
    place: Place,
    pano: Panorama,
    cam: CameraModel,
    x_m: float,
    y_m: float,
    heading_deg: float,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
) -> tuple[np.ndarray, bool]:
    """For each pixel of `cam` at world (x_m, y_m, heading), the direction from `pano`'s
    centre to the scene point it sees; and whether parallax was applied (layout known)."""
    rays = world_rays(cam, heading_deg, pitch_deg, roll_deg)
    cam_h = place.camera_height_m(pano)
    layout = place.layout_for(pano)
    if layout is None or cam_h is None:
        return rays, False
    if math.hypot(x_m - pano.x_m, y_m - pano.y_m) < 1e-4:
        return rays, True  # at the panorama's own centre parallax is the identity
    origin = (x_m, y_m, cam_h)
    hits = cast(origin, rays, layout.floor_polygon_m, layout.ceiling_height_m)
    finite = np.isfinite(hits.t)
    t = np.where(finite, hits.t, 0.0)[..., None]
    # Relative to the panorama's centre directly: fewer float32 round-off steps.
    offset = np.asarray((x_m - pano.x_m, y_m - pano.y_m, 0.0), dtype=rays.dtype)
    dirs = offset + rays * t
    # No hit (the camera left the room): treat the point as far away, rotation only.
    dirs = np.where(finite[..., None], dirs, rays)
    return dirs, True


@dataclass(frozen=True)
class RenderedView:
    """A rendered view (BGR uint8), the panorama it came from, and whether the layout gave
    it parallax (False: rotation only, the view is exact only at the panorama's centre)."""

    image: np.ndarray
    pano_id: str
    parallax: bool


class ViewRenderer:
    """Renders views of one world, keeping the last few decoded panoramas in memory."""

    def __init__(self, world: World, camera: CameraModel | None = None, cache: int = 6) -> None:
        self.world = world
        self.camera = camera or CameraModel()
        self._cache: OrderedDict[tuple[str, str], np.ndarray] = OrderedDict()
        self._cache_size = max(1, cache)
        self._overrides: dict[tuple[str, str], np.ndarray] = {}

    def panorama_image(self, place: Place, pano: Panorama) -> np.ndarray:
        """The decoded panorama (BGR uint8). Raises DatasetError if it cannot be read."""
        return self._padded(place, pano)[:, :-1]

    def _padded(self, place: Place, pano: Panorama) -> np.ndarray:
        key = (place.id, pano.id)
        if key in self._overrides:
            return self._overrides[key]
        img = self._cache.get(key)
        if img is None:
            path = self.world.pano_path(pano)
            img = _decode_panorama(path, place.id)
            if img.shape[1] != 2 * img.shape[0]:
                raise DatasetError(
                    f"panorama {path} is {img.shape[1]}x{img.shape[0]}, not equirectangular 2:1"
                )
            img = pad_seam(img)
            self._cache[key] = img
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return img

    def set_override(self, place_id: str, pano_id: str, image: np.ndarray | None) -> None:
        """Use `image` instead of the file for that panorama (an environment-changed copy);
        None restores the file."""
        if image is None:
            self._overrides.pop((place_id, pano_id), None)
        else:
            self._overrides[(place_id, pano_id)] = pad_seam(image)

    def nearest_panorama(self, place: Place, x_m: float, y_m: float) -> Panorama:
        """The place's panorama closest to world (x_m, y_m)."""
        return min(place.panoramas, key=lambda p: (p.x_m - x_m) ** 2 + (p.y_m - y_m) ** 2)

    def render(
        self,
        place_id: str,
        x_m: float,
        y_m: float,
        heading_deg: float,
        pitch_deg: float = 0.0,
        roll_deg: float = 0.0,
        pano_id: str | None = None,
    ) -> RenderedView:
        """The view at world (x_m, y_m) looking at world `heading_deg`, from panorama
        `pano_id` (default: the place's nearest). Raises DatasetError for unknown ids."""
        place = self.world.place(place_id)
        pano = place.panorama(pano_id) if pano_id else self.nearest_panorama(place, x_m, y_m)
        img = self._padded(place, pano)
        dirs, parallax = view_directions(
            place, pano, self.camera, x_m, y_m, heading_deg, pitch_deg, roll_deg
        )
        mx, my = directions_to_pano_maps(dirs, pano.yaw_deg, img.shape[1] - 1, img.shape[0])
        return RenderedView(sample_pano(img, mx, my, padded=True), pano.id, parallax)

    def render_offset(
        self,
        place_id: str,
        dx_m: float,
        dy_m: float,
        heading_deg: float,
        pitch_deg: float = 0.0,
        roll_deg: float = 0.0,
        pano_id: str | None = None,
    ) -> RenderedView:
        """As `render`, with the position given as an offset (metres, world axes) from the
        place's reference panorama, as hal.sim_pose.TruePose gives it."""
        ref = self.world.place(place_id).reference
        return self.render(
            place_id, ref.x_m + dx_m, ref.y_m + dy_m, heading_deg, pitch_deg, roll_deg, pano_id
        )


def _decode_panorama(path: Path, place: str) -> np.ndarray:
    """The file decoded as BGR; DatasetError naming it (and `place`) where it is not an
    image. From its bytes, as a worker decodes frames (vision.extract.decode): cv2.imread
    fills a JPEG cut short with grey and returns it, with only libjpeg's warning on stderr,
    so a truncated copy would render as grey walls and pass `offload world check`."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise DatasetError(f"cannot read panorama {path}: {err.strerror}") from err
    try:
        return decode(data)
    except DatasetError:
        raise DatasetError(
            f"cannot read panorama {path} (place {place!r}): not an image OpenCV decodes, or "
            "cut short (an interrupted copy?)"
        ) from None


def check_panoramas(world: World) -> int:
    """Decode every panorama of `world` as the renderer will, so a file that is not an
    image or not equirectangular 2:1 is found before a render, not halfway through it.
    Returns how many were checked; raises DatasetError naming the first bad one."""
    renderer = ViewRenderer(world, cache=1)
    n = 0
    for place in world.places:
        for pano in place.panoramas:
            renderer.panorama_image(place, pano)
            n += 1
    return n
