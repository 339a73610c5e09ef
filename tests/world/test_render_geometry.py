"""Renderer geometry: projections, the heading convention, parallax from the layout."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hal.world.equirect import render_view
from hal.world.layout import Hits, cast
from hal.world.manifest import World
from hal.world.render import CameraModel, ViewRenderer, directions_to_pano_maps, sample_pano


def _dot_pano(az_deg: float, el_deg: float, w: int = 2048) -> np.ndarray:
    """A black panorama with one white dot at panorama azimuth/elevation (CCW, up)."""
    pano = np.zeros((w // 2, w, 3), np.uint8)
    col = (0.5 - az_deg / 360.0) * w
    row = (0.5 - el_deg / 180.0) * (w // 2)
    cv2.circle(pano, (round(col), round(row)), 3, (255, 255, 255), -1)
    return pano


def _centroid(img: np.ndarray) -> tuple[float, float]:
    ys, xs = np.nonzero(img[..., 0] > 100)
    return float(xs.mean()), float(ys.mean())


def test_known_point_projects_where_the_pinhole_model_says() -> None:
    """A point at azimuth 30, elevation 10 seen at heading 20 lands on its pinhole pixel."""
    cam = CameraModel(640, 480)
    view = render_view(_dot_pano(30.0, 10.0), 20.0, cam.width, cam.height)
    # In the camera body frame (fwd, left, up) the dot is 10 deg left and 10 deg up.
    az, el = math.radians(10.0), math.radians(10.0)
    body = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    expected = tuple(float(c) for c in cam.project(body))
    assert expected == pytest.approx(_centroid(view), abs=1.0)


@pytest.mark.parametrize("heading", [0.0, 90.0])
def test_view_centre_agrees_with_direct_equirectangular_crop(demo: World, heading: float) -> None:
    """Heading 0 and 90 views agree with a panorama crop centred on column (0.5 - h/360) W."""
    place = demo.place("office")
    pano = cv2.imread(str(demo.pano_path(place.reference)))
    ph, pw = pano.shape[:2]
    cam = CameraModel(640, 480)
    view = (
        ViewRenderer(demo, cam)
        .render(
            place.id, place.reference.x_m, place.reference.y_m, place.reference.yaw_deg + heading
        )
        .image
    )
    # +-4 deg about the optical axis, the crop resized to the view's pixel scale there.
    half_deg = 4.0
    c0 = (0.5 - heading / 360.0) * pw
    half_px = half_deg / 360.0 * pw
    crop = pano[
        round(ph / 2 - half_px) : round(ph / 2 + half_px), round(c0 - half_px) : round(c0 + half_px)
    ]
    half_v = cam.focal_px * math.tan(math.radians(half_deg))
    centre = view[
        round(240 - half_v) : round(240 + half_v), round(320 - half_v) : round(320 + half_v)
    ]
    crop = cv2.resize(crop, (centre.shape[1], centre.shape[0]), interpolation=cv2.INTER_LINEAR)
    a = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY).astype(float)
    b = cv2.cvtColor(centre, cv2.COLOR_BGR2GRAY).astype(float)
    a, b = a - a.mean(), b - b.mean()
    assert (a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()) > 0.95


def test_heading_turns_the_view_counter_clockwise() -> None:
    """A dot at azimuth +10 (left) appears right of centre once the camera turns to heading 20."""
    view = render_view(_dot_pano(10.0, 0.0), 20.0, 640, 480)
    assert _centroid(view)[0] > 320


def test_ray_from_box_centre_hits_wall_floor_and_ceiling() -> None:
    """Rays from the centre of a 4 x 4 m box meet the wall at 2 m, then floor and ceiling."""
    box = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0)]
    s = math.sqrt(0.5)
    rays = np.array([[1.0, 0.0, 0.0], [0.0, s, -s], [0.0, -s, s]])
    hits = cast((2.0, 2.0, 1.0), rays, box, 2.5)
    assert ([2.0, 1.0 / s, 1.5 / s], [1, Hits.FLOOR, Hits.CEILING]) == (
        [pytest.approx(t) for t in hits.t.tolist()],
        hits.surface.tolist(),
    )


def test_parallax_view_from_one_visit_reproduces_the_other(demo: World) -> None:
    """Demo visit A rendered at visit B's pose matches B's own view (ray-cast scene, so exactly)."""
    place = demo.place("kitchen")
    a, b = place.panorama("A"), place.panorama("B")
    r = ViewRenderer(demo, CameraModel(320, 240))
    moved = r.render(place.id, b.x_m, b.y_m, 200.0, pano_id="A").image.astype(float)
    truth = r.render(place.id, b.x_m, b.y_m, 200.0, pano_id="B").image.astype(float)
    unmoved = r.render(place.id, a.x_m, a.y_m, 200.0, pano_id="A").image.astype(float)
    err_moved = float(np.abs(moved - truth).mean())
    err_unmoved = float(np.abs(unmoved - truth).mean())
    assert (True, True) == (err_moved < 4.0, err_moved < err_unmoved / 3)


def test_without_layout_the_renderer_says_rotation_only(demo: World) -> None:
    """A place without a layout renders rotation only and reports parallax False."""
    place = demo.place("lab").model_copy(update={"layout": None})
    world = World(demo.root, demo.manifest.model_copy(update={"places": [place]}))
    view = ViewRenderer(world, CameraModel(64, 48)).render(
        "lab", place.reference.x_m + 0.3, place.reference.y_m, 0.0
    )
    assert view.parallax is False


def test_maps_wrap_across_the_panorama_seam() -> None:
    """Looking at heading 180 samples both ends of the panorama without a black seam."""
    pano = np.full((512, 1024, 3), 200, np.uint8)
    rays = np.array([[[-1.0, 1e-6, 0.0], [-1.0, -1e-6, 0.0]]], dtype=np.float32)
    mx, my = directions_to_pano_maps(rays, 0.0, 1024, 512)
    assert [200, 200] == sample_pano(pano, mx, my)[0, :, 0].tolist()
