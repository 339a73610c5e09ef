"""Build the embedded demo world (hal/world/demo/): ``python -m hal.world.build_demo``.

Six simple rooms, each with three panoramas ("visits" A, B, C) taken 0.3-0.4 m apart and
at different yaws, ray-cast by hal.world.scene from public-domain / CC0 photographs that
scikit-image bundles (hung on the walls, used as wall, floor and rug textures). Rooms
share some pictures and finishes, as real homes do, so recognition is not trivial.

Deterministic: the same inputs give the same files. Needs scikit-image (a build-time
tool only: the textures are exported to demo/textures/, so runtime never imports it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from hal.world.manifest import Layout, Panorama, Place, WorldManifest, save_world
from hal.world.scene import Door, Material, Picture, Room, Rug, load_textures, render_panorama

DEMO_DIR = Path(__file__).resolve().parent / "demo"
PANO_WIDTH = 2048
JPEG_QUALITY = 85
CAMERA_HEIGHT_M = 1.0  # a camera on a mast on a Pioneer 2-DX
ROOM_SPACING_M = 10.0  # rooms sit side by side along world x

# skimage.data name -> (source, licence), from each function's docstring (skimage 0.26).
TEXTURES: dict[str, tuple[str, str]] = {
    "astronaut": (
        "NASA Great Images database (Eileen Collins)",
        "public domain (no known copyright restrictions)",
    ),
    "coffee": ("photograph by Rachel Michetti", "CC0"),
    "chelsea": ("photograph by Stefan van der Walt", "CC0"),
    "rocket": ("SpaceX Photos (DSCOVR launch on Falcon 9)", "public domain"),
    "coins": (
        "Brooklyn Museum Collection (Greek coins from Pompeii)",
        "no known copyright restrictions",
    ),
    "camera": ("photograph by Lav Varshney", "CC0"),
    "brick": ("CC0Textures Bricks25", "CC0"),
    "grass": ("DeviantArt, linolafett, Grass-01", "CC0"),
    "gravel": ("CC0Textures Gravel04", "CC0"),
    "text": ("Wikipedia, File:Corner.png", "public domain"),
    "hubble_deep_field": ("HubbleSite, NASA (eXtreme Deep Field)", "public domain"),
    "immunohistochemistry": (
        "Center for Microscopy And Molecular Imaging (CMMI)",
        "no known copyright restrictions",
    ),
    "horse": ("openclipart, Andreas Preuss (marauder)", "CC0"),
    "clock": ("photograph by Stefan van der Walt", "public domain"),
    "retina": ("Wikimedia Commons, Mikael Haggstrom, fundus photograph", "CC0 1.0"),
    "cell": ("Paul Muller et al., Optics Express 26(8) 2018", "CC0"),
}

# Visits: offsets (m) from the room's reference spot and yaws (deg): 0.3-0.4 m apart.
VISITS = (("A", 0.0, 0.0, 0.0), ("B", 0.30, 0.10, 14.0), ("C", -0.10, 0.35, -23.0))


def export_textures(folder: Path) -> None:
    """Write each skimage photo as folder/NAME.jpg (longest side <= 512 px)."""
    import skimage.data  # build-time only

    folder.mkdir(parents=True, exist_ok=True)
    for name in TEXTURES:
        img = np.asarray(getattr(skimage.data, name)())
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        else:
            img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2BGR)
        scale = 512.0 / max(img.shape[:2])
        if scale < 1.0:
            size = (round(img.shape[1] * scale), round(img.shape[0] * scale))
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / f"{name}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])


def box(w: float, d: float) -> list[tuple[float, float]]:
    """A w x d box, CCW: edge 0 south (y=0), 1 east, 2 north, 3 west."""
    return [(0.0, 0.0), (w, 0.0), (w, d), (0.0, d)]


def P(wall: int, left_m: float, bottom_m: float, width_m: float, texture: str) -> Picture:
    """A picture, 1.25 x the listed width, hung 0.1 m lower: big enough that most 48.8 deg
    views see one, as in a furnished room."""
    return Picture(wall, left_m, bottom_m - 0.1, width_m * 1.25, texture)


def rooms() -> list[tuple[Room, tuple[float, float]]]:
    """The demo rooms (in room coordinates) and each one's reference camera spot."""
    yellow, beige, blue = (150, 212, 236), (188, 214, 226), (226, 206, 182)
    white, sage = (228, 231, 232), (186, 204, 186)
    tiles = Material((176, 176, 182), "gravel", 0.5, 0.45)
    parquet = Material((82, 124, 164), "brick", 0.6, 0.3)
    carpet = Material((150, 146, 160), "gravel", 0.3, 0.25)
    return [
        (
            Room(
                "kitchen",
                box(4.2, 3.4),
                2.5,
                [Material(yellow)] * 4,
                tiles,
                pictures=[
                    P(0, 0.6, 0.9, 0.9, "coffee"),
                    P(0, 2.5, 1.1, 0.6, "clock"),
                    P(1, 1.0, 1.0, 1.0, "text"),
                    P(2, 2.3, 1.0, 0.7, "coins"),
                    P(3, 1.2, 0.95, 0.8, "chelsea"),
                    P(3, 0.1, 1.0, 0.5, "immunohistochemistry"),
                    P(0, 3.3, 1.0, 0.6, "retina"),
                ],
                doors=[Door(2, 0.4)],
            ),
            (1.9, 1.5),
        ),
        (
            Room(
                "living",
                box(5.0, 4.0),
                2.6,
                [Material(beige)] * 4,
                parquet,
                pictures=[
                    P(0, 0.5, 0.9, 0.8, "astronaut"),
                    P(0, 2.4, 0.85, 1.1, "hubble_deep_field"),
                    P(1, 0.8, 0.9, 1.0, "rocket"),
                    P(2, 1.0, 0.95, 0.9, "coffee"),
                    P(2, 3.0, 1.0, 0.9, "horse"),
                    P(3, 1.5, 1.0, 0.7, "retina"),
                    P(0, 3.9, 1.0, 0.7, "camera"),
                ],
                doors=[Door(1, 2.6)],
                rugs=[Rug(1.5, 1.2, 3.3, 2.6, "grass", (150, 230, 170))],
            ),
            (2.2, 1.8),
        ),
        (
            Room(
                "bedroom",
                box(3.6, 3.3),
                2.5,
                [Material(blue)] * 4,
                carpet,
                pictures=[
                    P(0, 1.2, 0.9, 0.9, "chelsea"),
                    P(1, 1.8, 1.0, 0.8, "horse"),
                    P(2, 0.8, 1.0, 0.6, "cell"),
                    P(2, 2.0, 1.0, 0.7, "immunohistochemistry"),
                    P(3, 1.4, 1.2, 0.5, "clock"),
                    P(3, 0.2, 0.95, 0.7, "astronaut"),
                    P(3, 2.3, 1.0, 0.6, "coffee"),
                ],
                doors=[Door(1, 0.3)],
            ),
            (1.6, 1.5),
        ),
        (
            Room(
                "office",
                box(4.4, 3.0),
                2.5,
                [Material(white)] * 4,
                Material((150, 150, 150), "gravel", 0.5, 0.4),
                pictures=[
                    P(0, 0.6, 0.95, 0.8, "camera"),
                    P(0, 2.2, 1.0, 1.2, "text"),
                    P(1, 1.0, 1.0, 0.7, "coins"),
                    P(2, 2.4, 0.95, 0.7, "astronaut"),
                    P(3, 0.9, 0.9, 0.9, "hubble_deep_field"),
                ],
                doors=[Door(2, 0.5)],
            ),
            (2.0, 1.3),
        ),
        (
            Room(
                "hallway",
                [(0.0, 0.0), (6.0, 0.0), (6.0, 1.8), (2.0, 1.8), (2.0, 4.0), (0.0, 4.0)],
                2.5,
                [
                    Material((110, 122, 172), "brick", 0.8, 0.6),
                    Material(white),
                    Material(white),
                    Material(white),
                    Material(white),
                    Material(white),
                ],
                tiles,
                pictures=[
                    P(2, 1.0, 0.9, 0.9, "rocket"),
                    P(2, 2.6, 1.0, 0.7, "coffee"),
                    P(3, 0.8, 1.0, 0.6, "cell"),
                    P(5, 1.5, 1.0, 0.6, "retina"),
                    P(5, 2.6, 1.0, 0.6, "horse"),
                    P(3, 1.6, 1.0, 0.4, "clock"),
                ],
                doors=[Door(1, 0.45), Door(4, 0.55)],
            ),
            (1.2, 0.95),
        ),
        (
            Room(
                "lab",
                box(4.6, 3.6),
                2.6,
                [Material(sage)] * 4,
                Material((160, 164, 168), "brick", 0.9, 0.25),
                pictures=[
                    P(0, 0.6, 0.9, 0.9, "immunohistochemistry"),
                    P(0, 2.6, 0.9, 0.8, "rocket"),
                    P(1, 1.2, 0.95, 0.8, "camera"),
                    P(2, 0.8, 0.95, 0.8, "cell"),
                    P(3, 1.0, 0.9, 0.9, "coins"),
                    P(2, 1.95, 0.95, 0.8, "chelsea"),
                ],
                doors=[Door(2, 3.2)],
            ),
            (2.1, 1.7),
        ),
    ]


def build(out: Path = DEMO_DIR, width: int = PANO_WIDTH, quality: int = JPEG_QUALITY) -> Path:
    """Render the demo world into `out` (textures, panos, world.json, LICENSES.md)."""
    tex_dir = out / "textures"
    export_textures(tex_dir)
    textures = load_textures(tex_dir)
    (out / "panos").mkdir(parents=True, exist_ok=True)
    places = []
    for k, (room, (cx, cy)) in enumerate(rooms()):
        ox = k * ROOM_SPACING_M
        world_room = Room(
            room.name,
            [(x + ox, y) for x, y in room.polygon],
            room.ceiling_height_m,
            room.walls,
            room.floor,
            room.ceiling,
            room.pictures,
            room.doors,
            [
                Rug(r.x0_m + ox, r.y0_m, r.x1_m + ox, r.y1_m, r.texture, r.tint_bgr)
                for r in room.rugs
            ],
        )
        panos = []
        for vid, dx, dy, yaw in VISITS:
            x, y = round(ox + cx + dx, 3), round(cy + dy, 3)
            img = render_panorama(world_room, textures, (x, y, CAMERA_HEIGHT_M), width, yaw)
            rel = f"panos/{room.name}_{vid}.jpg"
            cv2.imwrite(str(out / rel), img, [cv2.IMWRITE_JPEG_QUALITY, quality])
            panos.append(Panorama(id=vid, file=rel, x_m=x, y_m=y, yaw_deg=yaw))
        layout = Layout(
            floor_polygon_m=world_room.polygon,
            camera_height_m=CAMERA_HEIGHT_M,
            ceiling_height_m=room.ceiling_height_m,
        )
        places.append(Place(id=room.name, label=room.name, layout=layout, panoramas=panos))
    manifest = WorldManifest(
        name="demo",
        description="Six ray-cast box rooms hung with public-domain/CC0 photographs; "
        "three visits (A, B, C) per room, 0.3-0.4 m apart. Built by hal.world.build_demo.",
        licence="CC0 / public domain; see LICENSES.md",
        places=places,
    )
    save_world(out, manifest)
    _write_licences(out / "LICENSES.md")
    return out


def _write_licences(path: Path) -> None:
    lines = [
        "# Licences of the demo world",
        "",
        "The panoramas in `panos/` are rendered by `python -m hal.world.build_demo` from the",
        "photographs in `textures/`, which are scikit-image's bundled sample images",
        "(`skimage.data`, scikit-image 0.26). Each one's source and licence, as its",
        "`skimage.data` docstring states:",
        "",
        "| texture | source | licence |",
        "|---|---|---|",
    ]
    lines += [f"| {n} | {src} | {lic} |" for n, (src, lic) in TEXTURES.items()]
    lines += [
        "",
        "Images without a stated licence in scikit-image (moon, page, logo, colorwheel, the",
        "Middlebury motorcycle) are deliberately not used. The rendered panoramas and",
        "world.json are derived from these images only and are released under CC0.",
        "",
    ]
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEMO_DIR)
    parser.add_argument("--width", type=int, default=PANO_WIDTH)
    parser.add_argument("--quality", type=int, default=JPEG_QUALITY)
    args = parser.parse_args(argv)
    try:
        import skimage.data  # noqa: F401  # checked before anything is written
    except ImportError:
        print(
            "python -m hal.world.build_demo: needs scikit-image 0.26 (the photographs' "
            "source, demo/LICENSES.md), a build-time tool the project does not install: "
            "pip install 'scikit-image>=0.26,<0.27' into the venv",
            file=sys.stderr,
        )
        return 2
    out = build(args.out, args.width, args.quality)
    print(f"demo world written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
