"""The simulator's exposure offset (`Imperfections.exposure_ev`, `sim://?exposure_ev=`,
`offload dataset render --exposure-ev`): a dark or bright room rehearsed, applied before
the clip; at 0 the renders are those without an offset, byte for byte."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal import sim_pose
from hal.camera import open_camera
from hal.camera.sim import parse_camera_url
from hal.world.dataset_render import RenderOptions, render_dataset
from hal.world.imperfect import Imperfections, apply_photometric
from hal.world.manifest import World, load_world
from hal.world.render import CameraModel
from robotd.errors import UrlError
from tests.offload.conftest import run_offload


def _kitchen() -> World:
    """The demo world's first place with a layout (kitchen) alone: a thesis render of it
    is 180 frames."""
    demo = load_world("demo")
    place = next(p for p in demo.places if p.layout is not None)
    return World(demo.root, demo.manifest.model_copy(update={"places": [place]}))


def _render(out: Path, ev: float | None) -> Path:
    imp = Imperfections() if ev is None else Imperfections(exposure_ev=ev)
    opts = RenderOptions(mode="thesis", camera=CameraModel(80, 60, 48.8), seed=3, imperfections=imp)
    render_dataset(_kitchen(), out, opts)
    return out


def _digest(out: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(out.rglob("*")):
        if f.is_file() and f.name != "dataset.json":  # it records the settings, offset too
            h.update(f.relative_to(out).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def _grey(out: Path) -> np.ndarray:
    """Every frame of the render as grey levels, in path order, stacked."""
    frames = []
    for f in sorted(out.rglob("*.jpg")):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        assert img is not None, f
        frames.append(img)
    return np.stack(frames).astype(np.float64)


@pytest.fixture(scope="module")
def renders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The kitchen rendered without an offset, at 0 given, at -3 and at +2.5 stops."""
    root = tmp_path_factory.mktemp("exposure")
    return {
        "default": _render(root / "default", None),
        "0": _render(root / "zero", 0.0),
        "-3": _render(root / "minus3", -3.0),
        "+2.5": _render(root / "plus2.5", 2.5),
    }


def test_an_offset_of_zero_renders_as_none_byte_for_byte(renders: dict[str, Path]) -> None:
    """An offset of 0 given writes the frames that no offset writes, byte for byte.

    Against the code before the offset existed this was checked by running both (the
    same digest, on OpenCV 5.1.0.95 and numpy 2.4.6); a digest kept here as a constant
    broke when a fresh install brought another JPEG encoder, the code unchanged."""
    assert _digest(renders["default"]) == _digest(renders["0"])


def test_minus_three_stops_is_an_eighth_of_the_light(renders: dict[str, Path]) -> None:
    """At -3 stops the frames' grey is 1/8 of the default's where that is not clipped
    (nor so dark that the sensor noise's clip at 0 lifts it)."""
    ref, dark = _grey(renders["default"]), _grey(renders["-3"])
    where = (ref >= 40) & (ref <= 245)
    assert 0.125 == pytest.approx(dark[where].sum() / ref[where].sum(), abs=0.006)


def test_plus_two_and_a_half_stops_mostly_clips(renders: dict[str, Path]) -> None:
    """At +2.5 stops most of every frame is white (the gain comes before the clip)."""
    bright = _grey(renders["+2.5"])
    assert (bright >= 250).mean() > 0.6


def test_an_offset_draws_nothing_from_the_random_stream() -> None:
    """A frame at an offset is the default's frame times the gain, noise and all: the
    offset takes no draw, so the jitter and noise of a dark render are the default's."""
    img = np.full((48, 64, 3), 100, np.uint8)
    imp = Imperfections(jpeg_quality=0, noise_sd=0)
    a = apply_photometric(img, np.random.default_rng(5), imp)
    b = apply_photometric(img, np.random.default_rng(5), imp.model_copy(update={"exposure_ev": -1}))
    assert np.abs(a.astype(float) / 2 - b).max() <= 1.0


def test_the_sim_url_takes_an_exposure_offset() -> None:
    """sim://?exposure_ev=-2 shifts the camera's exposure by -2 stops, jitter kept."""
    imp = parse_camera_url("sim://?exposure_ev=-2").imperfections
    assert (-2.0, 0.15) == (imp.exposure_ev, imp.exposure_sd_ev)


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("sim://?exposure_ev=11", "option exposure_ev"),
        ("sim://?exposure_ev=nan", "option exposure_ev"),
        ("sim://?exposure_ev=dark", "option exposure_ev"),
    ],
)
def test_a_bad_offset_is_refused_naming_it(url: str, words: str) -> None:
    """An offset beyond +-10 stops, not finite or no number is refused by name."""
    with pytest.raises(UrlError, match=words):
        parse_camera_url(url)


class _Robot:
    """A real (tiny) pose source: the robot stands in the demo living room."""

    pose = sim_pose.TruePose("demo", "living", 0.1, -0.1, 37.0, False)

    def true_pose(self) -> sim_pose.TruePose:
        return self.pose


@pytest.fixture()
def robot() -> Iterator[None]:
    sim_pose.register("test-exposure", _Robot())
    yield
    sim_pose.unregister("test-exposure")


def test_a_sim_camera_at_minus_two_stops_is_a_quarter_as_bright(robot: None) -> None:
    """A sim camera's frame at exposure_ev=-2 is a quarter as bright as at 0 (no jitter)."""
    base = "sim://?robot=test-exposure&width=160&height=120&fps=50&imperfect=none"
    grey = []
    for url in (base, base + "&exposure_ev=-2"):
        with open_camera(url) as cam:
            cam.open()
            grey.append(float(cam.grab(2.0).image.mean()))
    assert 0.25 == pytest.approx(grey[1] / grey[0], abs=0.01)


def test_the_render_cli_refuses_an_offset_in_real_mode(tmp_path: Path) -> None:
    """`--exposure-ev` in real mode (the panoramas' own views, no camera) is refused."""
    run = run_offload(
        "dataset", "render", "--world", "demo", "--out", tmp_path / "ds", "--exposure-ev", "-2"
    )
    said = "offload: error: --exposure-ev needs --mode thesis, got --mode real"
    assert (2, said) == (run.returncode, run.stderr.strip())


def test_the_render_cli_writes_a_darker_dataset(tmp_path: Path) -> None:
    """`offload dataset render --mode thesis --exposure-ev -2` writes frames a quarter as
    bright as the same render at 0, and records the offset in dataset.json."""
    world = tmp_path / "world"
    run = run_offload("world", "generate", "--places", 1, "--visits", 1, "--pano-width", 256,
                      "--out", world)  # fmt: skip
    assert 0 == run.returncode, run.stderr
    grey = []
    for ev in ("0", "-2"):
        out = tmp_path / f"ds{ev}"
        run = run_offload("dataset", "render", "--world", world, "--out", out, "--mode", "thesis",
                          "--size", "64x48", "--exposure-ev", ev)  # fmt: skip
        assert 0 == run.returncode, run.stderr
        grey.append(_grey(out).mean())
    recorded = (out / "dataset.json").read_text()
    assert 0.25 == pytest.approx(grey[1] / grey[0], abs=0.03)
    assert '"exposure_ev": -2.0' in recorded
