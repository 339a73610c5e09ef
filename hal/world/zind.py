"""Import a Zillow Indoor Dataset tour (its zind_data.json) as a world.

Each partial room is a place; its panoramas (the primary first, as the place's
reference) are the place's panoramas, and the primary's ``layout_raw`` is the place's
layout (the room). Each panorama also keeps its own ``layout_visible`` as its depth
layout: it reaches through doorways and openings, so what a panorama sees through them
moves with the right parallax instead of being painted onto a fake wall.

Frames. ZInD gives every panorama a local frame in which its room polygon is drawn
(units of camera height) and the azimuth of a local point (x, y) is atan2(-x, y), so the
middle column looks along local +y and local +x is to its left: a left-handed frame.
``floor_plan_transformation`` takes local to floor-plan coordinates,
g = (local . R) * scale + translation with R = [[cos r, sin r], [-sin r, cos r]], and
``scale_meters_per_coordinate`` takes floor-plan units to metres. Our world must be
right-handed with CCW headings, so world = (g_x, -g_y) * metres_per_unit. Then:
- a panorama stands at world (t_x, -t_y) * m, with yaw (world azimuth of its middle
  column) = -90 - rotation degrees;
- its camera height is camera_height * scale * m metres, the ceiling likewise.
Same-room panoramas are thus related by the known rotation (yaw difference) and
translation. The panoramas stay where they are (ZInD's licence forbids copying them):
world.json refers to them by relative path.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import tempfile
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from hal.world.manifest import (
    MANIFEST_NAME,
    Layout,
    Panorama,
    Place,
    WorldManifest,
    load_world,
    point_in_polygon,
    save_world,
)
from robotd.errors import DatasetError

DEFAULT_ZIND_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "zind"
# ZInD may give no metric scale for a floor ("calibration or annotation issues", its
# data_organization.md). Its local units are camera heights, and every panorama of the
# sample tour stands 1.435 m above the floor (camera_height * scale * metres per unit), so
# such a floor is scaled by that height instead of refused.
ZIND_CAMERA_HEIGHT_M = 1.435


def zind_dir() -> Path:
    """ZInD's folder: $PLACEREC_ZIND, else ../shared/data/zind next to the repository."""
    env = os.environ.get("PLACEREC_ZIND")
    return Path(env) if env else DEFAULT_ZIND_DIR.resolve()


def zind_tours(root: Path) -> list[Path]:
    """The ZInD tours in `root`: itself where it holds zind_data.json, else its
    subfolders that do (ZInD ships one folder per home: 000, 001, ...), by name."""
    if (root / "zind_data.json").is_file():
        return [root]
    if not root.is_dir():
        return []
    return sorted(d for d in root.iterdir() if (d / "zind_data.json").is_file())


def to_world(
    local_xy: tuple[float, float], transform: dict[str, Any], m_per_unit: float
) -> tuple[float, float]:
    """A ZInD local point -> world metres (right-handed; see the module docstring)."""
    r = math.radians(float(transform["rotation"]))
    s = float(transform["scale"])
    tx, ty = (float(v) for v in transform["translation"])
    x, y = local_xy
    gx = (x * math.cos(r) - y * math.sin(r)) * s + tx
    gy = (x * math.sin(r) + y * math.cos(r)) * s + ty
    return (gx * m_per_unit, -gy * m_per_unit)


def yaw_deg(transform: dict[str, Any]) -> float:
    """World azimuth of a ZInD panorama's middle column, in [-180, 180)."""
    return (-90.0 - float(transform["rotation"]) + 180.0) % 360.0 - 180.0


def build_manifest(zind: Path, out: Path) -> WorldManifest:
    """The world manifest of the ZInD tour in `zind`, with panorama paths relative to `out`."""
    path = zind / "zind_data.json"
    try:
        data = json.loads(path.read_text())
        merger = data["merger"]
        scales = data["scale_meters_per_coordinate"]
    except (FileNotFoundError, NotADirectoryError):  # no such folder, or a file given
        tours = [t.name for t in zind_tours(zind)]
        hint = (
            f"it holds the tours {', '.join(tours)}: import each"
            if tours
            else (f"is {zind} a ZInD tour folder?")
        )
        raise DatasetError(f"{path}: not found ({hint})") from None
    except (OSError, ValueError, KeyError) as err:
        raise DatasetError(f"{path}: cannot read ZInD annotations: {err}") from err
    places: list[Place] = []
    floors = sorted(merger)
    assumed = []
    for floor in floors:
        m = scales.get(floor)
        if m is None:
            m = _scale_from_camera_height(path, floor, merger[floor])
            assumed.append(floor)
        for complete in sorted(merger[floor]):
            for partial, panos in sorted(merger[floor][complete].items()):
                pid = partial if len(floors) == 1 else f"{floor}.{partial}"
                place = _place(
                    path, zind, out, pid, f"{floor}/{complete}/{partial}", panos, float(m)
                )
                # a ZInD complete room of several partial rooms is the open-plan space
                # they share
                area = ""
                if len(merger[floor][complete]) > 1:
                    area = complete if len(floors) == 1 else f"{floor}.{complete}"
                places.append(place.model_copy(update={"level": floor, "area": area}))
    description = f"Imported from {path} by hal.world.zind: one place per partial room."
    if assumed:
        description += (
            f" {', '.join(assumed)}: no metric scale in the annotations; metres assume the"
            f" camera {ZIND_CAMERA_HEIGHT_M} m above the floor."
        )
    return WorldManifest(
        name=f"zind:{zind.name}",
        description=description,
        licence="ZInD Terms of Use: academic, non-commercial research only; do not redistribute",
        places=places,
    )


def _scale_from_camera_height(path: Path, floor: str, rooms: dict[str, Any]) -> float:
    """Metres per floor-plan unit where ZInD gives none: the camera assumed at
    ZIND_CAMERA_HEIGHT_M (the median over the floor's panoramas)."""
    try:
        units = [
            float(p.get("camera_height", 1.0)) * float(p["floor_plan_transformation"]["scale"])
            for partials in rooms.values()
            for panos in partials.values()
            for p in panos.values()
        ]
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise DatasetError(f"{path}: merger/{floor}: malformed ({err!r})") from err
    if not units or min(units) <= 0:
        raise DatasetError(f"{path}: {floor} has no metric scale nor camera heights to assume one")
    return ZIND_CAMERA_HEIGHT_M / statistics.median(units)


def _place(
    path: Path, zind: Path, out: Path, pid: str, where: str, panos: dict[str, Any], m: float
) -> Place:
    # The primary panorama is the place's reference (first); the rest by name.
    names = sorted(panos, key=lambda n: (not panos[n].get("is_primary", False), _num(n)))
    try:
        ref = panos[names[0]]
        # ZInD leaves layouts out where it has none to give ("expected behavior ... e.g.
        # small closet", its floor_plan.py): the room is the first panorama's raw layout
        # there is, the reference's where it has one; without any the place is rendered by
        # rotation only
        layout = next(
            (r for r in (_annotated(panos[n], "layout_raw", m) for n in names) if r), None
        )
        entries = []
        for name in names:
            p = panos[name]
            ptf = p["floor_plan_transformation"]
            x, y = to_world((0.0, 0.0), ptf, m)
            punit = float(ptf["scale"]) * m
            if not (zind / p["image_path"]).is_file():  # named in the tour, not in a world
                raise DatasetError(
                    f"{zind}: zind_data.json names {p['image_path']} (place {pid!r}), which "
                    "is not there: is the tour's copy complete?"
                )
            file = os.path.relpath((zind / p["image_path"]).resolve(), out.resolve())
            entries.append(
                Panorama(
                    id=name,
                    file=file,
                    x_m=round(x, 4),
                    y_m=round(y, 4),
                    yaw_deg=round(yaw_deg(ptf), 4),
                    camera_height_m=round(float(p.get("camera_height", 1.0)) * punit, 4),
                    layout=_annotated(p, "layout_visible", m),
                )
            )
    except DatasetError:
        raise  # names what is wrong already (and is a ValueError, caught below)
    except (KeyError, TypeError, ValueError) as err:
        raise DatasetError(f"{path}: merger/{where}: malformed ({err!r})") from err
    # A panorama outside the reference's polygon (annotation slack) would break parallax
    # rays; keep the place but drop the layout rather than invent one.
    inside = layout is not None and all(
        point_in_polygon(p.x_m, p.y_m, layout.floor_polygon_m) for p in entries
    )
    label = str(ref.get("label", ""))
    return Place(id=pid, label=label, layout=layout if inside else None, panoramas=entries)


def _annotated(pano: dict[str, Any], key: str, m: float) -> Layout | None:
    """The panorama's layout `key` (layout_raw, layout_visible) in world metres, or None
    where it has none (or no ceiling height to make it a room of)."""
    if key not in pano or "ceiling_height" not in pano:
        return None
    tf = pano["floor_plan_transformation"]
    unit = float(tf["scale"]) * m  # metres per local unit (= camera height units)
    return _layout(
        [to_world((float(x), float(y)), tf, m) for x, y in pano[key]["vertices"]],
        float(pano.get("camera_height", 1.0)) * unit,
        float(pano["ceiling_height"]) * unit,
    )


def _layout(poly: list[tuple[float, float]], camera_m: float, ceiling_m: float) -> Layout | None:
    """The room as the renderer's parallax needs it, or None where the annotation cannot
    be one (a ceiling annotated below the camera, a polygon of no area): the place keeps
    its panoramas and is rendered by rotation only, as a panorama outside its room is."""
    try:
        return Layout(
            floor_polygon_m=[(round(x, 4), round(y, 4)) for x, y in poly],
            camera_height_m=round(camera_m, 4),
            ceiling_height_m=round(ceiling_m, 4),
        )
    except ValidationError:
        return None


def _num(name: str) -> tuple[int, str]:
    digits = "".join(c for c in name if c.isdigit())
    return (int(digits) if digits else 0, name)


def import_zind(zind: str | os.PathLike[str], out: str | os.PathLike[str]) -> Path:
    """Write OUT/world.json for the ZInD tour in `zind` and return its path, or raise
    DatasetError (also where OUT holds a world.json already) and leave OUT as it was:
    the world is checked (every panorama file there) in a folder beside OUT, whose
    relative paths are OUT's, before it is moved in."""
    zdir, odir = Path(zind), Path(out)
    if (odir / MANIFEST_NAME).exists():
        # a world there (generated, or another home) would be replaced without a word
        raise DatasetError(f"{odir / MANIFEST_NAME}: already exists (import into a new folder)")
    manifest = build_manifest(zdir, odir)
    odir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{odir.name}.", dir=odir.parent) as staging:
        try:
            load_world(save_world(staging, manifest).parent)
        except DatasetError as err:  # named as where it was to be written
            raise DatasetError(str(err).replace(staging, str(odir))) from None
        odir.mkdir(exist_ok=True)
        return Path(shutil.move(Path(staging) / MANIFEST_NAME, odir / MANIFEST_NAME))
