"""The world format: a folder with ``world.json`` listing places and their panoramas.

A world is one right-handed metric frame (x, y in metres, z up from the floor; yaw and
headings in degrees, counter-clockwise positive from +x). Each place lists panoramas
(equirectangular images, paths relative to the world folder) with their pose: position
``x_m``, ``y_m`` and ``yaw_deg``, the world azimuth that the panorama's middle column
looks at (so a view at panorama heading h looks at world azimuth yaw + h). Where known,
a place has a room layout: the floor polygon in world metres, the camera height and the
ceiling height above the floor, which the renderer uses as depth for parallax.

The schema is the pydantic models below (``extra="forbid"``: a misspelt key is an error
naming it). `load_world` validates the JSON, then the geometry and that files exist, and
raises DatasetError naming world.json and the offending key.
"""

from __future__ import annotations

import json
import os
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robotd.errors import DatasetError
from robotd.words import listed
from vision.names import NAME_RE

MANIFEST_NAME = "world.json"
FORMAT_NAME = "placerec-world"
FORMAT_VERSION = 1
#: Place and panorama ids name dataset folders (a real-mode visit is its panorama's id),
#: so they follow the names a dataset takes (vision.names): never "." or ".." (which would
#: write outside the dataset) nor hidden, and a render `offload bench` and `db import` read.
ID_PATTERN = rf"^(?:{NAME_RE.pattern})$"


class Layout(BaseModel):
    """A room: floor polygon (world metres, >= 3 vertices, either winding), heights in metres."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    floor_polygon_m: list[tuple[float, float]] = Field(min_length=3)
    camera_height_m: float = Field(gt=0)
    ceiling_height_m: float = Field(gt=0)

    @model_validator(mode="after")
    def _check(self) -> Layout:
        if self.camera_height_m >= self.ceiling_height_m:
            raise ValueError(
                f"camera_height_m ({self.camera_height_m}) must be below "
                f"ceiling_height_m ({self.ceiling_height_m})"
            )
        if abs(polygon_area(self.floor_polygon_m)) < 1e-6:
            raise ValueError("floor_polygon_m has zero area")
        return self


class Panorama(BaseModel):
    """One equirectangular panorama (width = 2 x height) and where it was taken."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    id: str = Field(min_length=1, pattern=ID_PATTERN)
    file: str = Field(min_length=1)
    x_m: float
    y_m: float
    yaw_deg: float = 0.0
    # Overrides the layout's camera height (ZInD's tripod height varies per panorama).
    camera_height_m: float | None = Field(default=None, gt=0)
    # The depth this panorama sees, where it differs from the place's room layout (ZInD's
    # layout_visible reaches through doorways and openings into the next space).
    layout: Layout | None = None


class Place(BaseModel):
    """A place: panoramas (the first is the place's reference), optional layout."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    id: str = Field(min_length=1, pattern=ID_PATTERN)
    label: str = ""
    # the floor of a building the place is on (ZInD's floor_01 ...): positions of places on
    # different levels share x and y, so only those on one level compare
    level: str = ""
    # the open-plan space of several places it belongs to ("" for none): a localiser can
    # be sure of the area where its places' looks run into each other
    area: str = ""
    layout: Layout | None = None
    panoramas: list[Panorama] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique(self) -> Place:
        ids = [p.id for p in self.panoramas]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"duplicate panorama ids {dup}")
        return self

    @property
    def reference(self) -> Panorama:
        return self.panoramas[0]

    def panorama(self, pano_id: str) -> Panorama:
        for p in self.panoramas:
            if p.id == pano_id:
                return p
        raise DatasetError(f"place {self.id!r} has no panorama {pano_id!r}")

    def layout_for(self, pano: Panorama) -> Layout | None:
        """The layout the renderer uses as depth for `pano`: its own, else the place's."""
        return pano.layout if pano.layout is not None else self.layout

    def camera_height_m(self, pano: Panorama) -> float | None:
        """The camera height of `pano` (its own, else its layout's; None if neither)."""
        if pano.camera_height_m is not None:
            return pano.camera_height_m
        layout = self.layout_for(pano)
        return layout.camera_height_m if layout else None


class WorldManifest(BaseModel):
    """The whole of world.json."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    format: Literal["placerec-world"] = "placerec-world"
    version: Literal[1] = 1
    name: str = Field(min_length=1)
    description: str = ""
    licence: str = ""
    places: list[Place] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique(self) -> WorldManifest:
        ids = [p.id for p in self.places]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"duplicate place ids {dup}")
        return self


class World:
    """A validated world on disk: the manifest plus its folder."""

    def __init__(self, root: Path, manifest: WorldManifest) -> None:
        self.root = root
        self.manifest = manifest

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def places(self) -> list[Place]:
        return self.manifest.places

    @cached_property
    def _by_id(self) -> dict[str, Place]:
        return {p.id: p for p in self.manifest.places}

    def place(self, place_id: str) -> Place:
        try:
            return self._by_id[place_id]
        except KeyError:
            known = listed(sorted(self._by_id), 10)
            raise DatasetError(
                f"world {self.name!r} ({self.root}) has no place {place_id!r}; known: {known}"
            ) from None

    def pano_path(self, pano: Panorama) -> Path:
        return self.root / pano.file


def demo_world_dir() -> Path:
    """The embedded demo world's folder (package data of hal.world)."""
    return Path(str(resources.files("hal.world") / "demo"))


def resolve_world_dir(world: str | os.PathLike[str]) -> Path:
    """`demo` -> the embedded demo world; anything else is a folder path."""
    if str(world) == "demo":
        return demo_world_dir()
    return Path(world)


def load_world(world: str | os.PathLike[str], check_files: bool = True) -> World:
    """Load and validate a world folder (or `demo`). Raises DatasetError naming the problem."""
    root = resolve_world_dir(world)
    path = root / MANIFEST_NAME
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: no world manifest (expected {MANIFEST_NAME})") from None
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: cannot read the world manifest: {err}") from err
    try:
        manifest = WorldManifest.model_validate(raw)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(x) for x in first["loc"]) or "(top level)"
        raise DatasetError(f"{path}: invalid at {loc}: {first['msg']}") from err
    _check_geometry(path, manifest)
    if check_files:
        for place in manifest.places:
            for pano in place.panoramas:
                if not (root / pano.file).is_file():
                    raise DatasetError(
                        f"{path}: place {place.id!r} panorama {pano.id!r}: file {pano.file!r} "
                        "does not exist"
                    )
    return World(root, manifest)


def save_world(root: str | os.PathLike[str], manifest: WorldManifest) -> Path:
    """Write `manifest` as ROOT/world.json (pretty, stable key order); returns the path."""
    path = Path(root) / MANIFEST_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    # written beside and renamed: a reader never sees half a manifest
    part = path.with_name(f".{MANIFEST_NAME}.partial")
    part.write_text(
        json.dumps(manifest.model_dump(mode="json", exclude_none=True), indent=1) + "\n"
    )
    os.replace(part, path)
    return path


def polygon_area(poly: list[tuple[float, float]]) -> float:
    """Signed area (shoelace; > 0 when counter-clockwise), square metres."""
    n = len(poly)
    return 0.5 * sum(
        poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1] for i in range(n)
    )


def point_in_polygon(x: float, y: float, poly: list[tuple[float, float]]) -> bool:
    """Even-odd rule."""
    inside = False
    n = len(poly)
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def _check_geometry(path: Path, manifest: WorldManifest) -> None:
    """A panorama of a place with a layout must stand inside its floor polygon and below
    the ceiling, or the parallax renderer would cast rays from outside the room."""
    for i, place in enumerate(manifest.places):
        for j, pano in enumerate(place.panoramas):
            layout = place.layout_for(pano)
            if layout is None:
                continue
            which = "panoramas.{j}.layout" if pano.layout is not None else "layout"
            if not point_in_polygon(pano.x_m, pano.y_m, layout.floor_polygon_m):
                raise DatasetError(
                    f"{path}: invalid at places.{i}.panoramas.{j} ({place.id}/{pano.id}): "
                    f"position ({pano.x_m}, {pano.y_m}) is outside the floor polygon of "
                    f"places.{i}.{which.format(j=j)}"
                )
            h = place.camera_height_m(pano)
            if h is not None and h >= layout.ceiling_height_m:
                raise DatasetError(
                    f"{path}: invalid at places.{i}.panoramas.{j}.camera_height_m: {h} is not "
                    f"below the ceiling ({layout.ceiling_height_m})"
                )
