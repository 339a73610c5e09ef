"""A world generator for scale: N box-room places (up to thousands) from the demo images.

Each place is a random box room (size, paint, floor, doors) hung with 5-9 pictures, each
a random crop of one of the demo world's photographs (CC0 / public domain), so places are
distinct yet share look-alike material, as a large building does. Each place gets
`visits` panoramas 0.3 m apart at random yaws, ray-cast by hal.world.scene, and its
layout, so the parallax renderer and thesis-mode datasets work on it too.

Reproducible: place k depends only on (seed, k), so the first N places of a bigger
world are the N places of a smaller one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from hal.world.dataset_render import check_new_out, staged_out
from hal.world.envchange import photo_patch
from hal.world.manifest import (
    MANIFEST_NAME,
    Layout,
    Panorama,
    Place,
    WorldManifest,
    demo_world_dir,
    save_world,
)
from hal.world.scene import Door, Material, Picture, Room, load_textures, render_panorama
from robotd.errors import DatasetError

CAMERA_HEIGHT_M = 1.0


def random_room(
    rng: np.random.Generator, name: str, base: dict[str, np.ndarray]
) -> tuple[Room, dict[str, np.ndarray]]:
    """A random box room and the picture crops it hangs (texture name -> image)."""
    w, d = float(rng.uniform(3.0, 6.0)), float(rng.uniform(2.6, 5.0))
    ceiling = float(rng.uniform(2.4, 2.8))
    poly = [(0.0, 0.0), (w, 0.0), (w, d), (0.0, d)]
    paint = tuple(int(v) for v in rng.integers(150, 240, 3))
    walls = [Material(paint)] * 4  # type: ignore[arg-type]
    if rng.random() < 0.2:  # an accent wall, as many rooms have
        walls[int(rng.integers(4))] = Material((110, 122, 172), "brick", 0.8, 0.6)
    floor_tex = ("gravel", "brick", None)[int(rng.integers(3))]
    floor_col = tuple(int(v) for v in rng.integers(70, 190, 3))
    floor = Material(floor_col, floor_tex, float(rng.uniform(0.3, 0.9)), 0.35)  # type: ignore[arg-type]
    lengths = [w, d, w, d]
    crops: dict[str, np.ndarray] = {}
    pictures, doors = [], []
    for wall in range(4):
        x = float(rng.uniform(0.1, 0.6))
        if rng.random() < 0.35 and lengths[wall] - x > 1.2:
            doors.append(Door(wall, x, tuple(int(v) for v in rng.integers(40, 160, 3))))  # type: ignore[arg-type]
            x += 1.2
        while x < lengths[wall] - 0.6:
            pw = float(rng.uniform(0.5, 1.2))
            if x + pw > lengths[wall] - 0.1:
                break
            key = f"{name}_p{len(crops)}"
            crops[key] = photo_patch(rng, base)
            pictures.append(Picture(wall, x, float(rng.uniform(0.75, 1.05)), pw, key))
            x += pw + float(rng.uniform(0.25, 0.9))
    room = Room(name, poly, ceiling, walls, floor, pictures=pictures, doors=doors)
    return room, crops


def generate_world(
    out: Path,
    places: int,
    seed: int = 0,
    visits: int = 2,
    pano_width: int = 1024,
    quality: int = 85,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """Write a world of `places` generated places as the new folder `out` (or into an
    empty one), all or nothing; returns world.json's path. Raises DatasetError for an
    `out` that exists and is not empty (its world would be replaced, its old panoramas
    left beside the new ones)."""
    check_new_out(out, "generate")
    # Written beside `out` and renamed into place, so an interrupted run leaves no half
    # world (panoramas without world.json) to trip the next one.
    with staged_out(out, "generate") as staging:
        _generate_into(staging, places, seed, visits, pano_width, quality, progress)
    return out / MANIFEST_NAME


def _generate_into(
    out: Path,
    places: int,
    seed: int,
    visits: int,
    pano_width: int,
    quality: int,
    progress: Callable[[str], None] | None,
) -> None:
    base = load_textures(demo_world_dir() / "textures")
    (out / "panos").mkdir()
    entries = []
    for k in range(places):
        rng = np.random.default_rng([seed, k])
        name = f"g{k:05d}"
        room, crops = random_room(rng, name, base)
        w, d = room.polygon[2]
        cx, cy = float(rng.uniform(0.35, 0.65)) * w, float(rng.uniform(0.35, 0.65)) * d
        # Rooms are rendered in their own coordinates and laid out on a 10 m grid.
        ox, oy = 10.0 * (k % 100), 10.0 * (k // 100)
        panos = []
        for v in range(visits):
            a = 2 * math.pi * v / max(1, visits) + float(rng.uniform(0, 1))
            r = 0.0 if v == 0 else 0.3
            x, y = round(cx + r * math.cos(a), 3), round(cy + r * math.sin(a), 3)
            yaw = round(float(rng.uniform(-180, 180)), 2) if v else 0.0
            img = render_panorama(
                room, {**base, **crops}, (x, y, CAMERA_HEIGHT_M), pano_width, yaw, supersample=1
            )
            rel = f"panos/{name}_{chr(65 + v)}.jpg"
            if not cv2.imwrite(str(out / rel), img, [cv2.IMWRITE_JPEG_QUALITY, quality]):
                raise DatasetError(f"cannot write {out / rel}")
            panos.append(Panorama(id=chr(65 + v), file=rel, x_m=x + ox, y_m=y + oy, yaw_deg=yaw))
            if progress:
                progress(f"{name}/{chr(65 + v)}")
        layout = Layout(
            floor_polygon_m=[(x + ox, y + oy) for x, y in room.polygon],
            camera_height_m=CAMERA_HEIGHT_M,
            ceiling_height_m=round(room.ceiling_height_m, 3),
        )
        entries.append(Place(id=name, label="generated box room", layout=layout, panoramas=panos))
    manifest = WorldManifest(
        name=f"generated-{places}-seed{seed}",
        description=f"{places} generated box rooms (hal.world.generate, seed {seed}), "
        "pictures cut from the demo world's CC0/public-domain photographs.",
        licence="CC0 / public domain (derived from hal/world/demo/textures; see its LICENSES.md)",
        places=entries,
    )
    save_world(out, manifest)
