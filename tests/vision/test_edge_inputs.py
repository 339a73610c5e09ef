"""Degenerate inputs a real robot produces: odd frames, odd headings, damaged stored sets."""

import dataclasses

import cv2
import numpy as np
import pytest

from hal.world.equirect import render_view
from robotd.errors import DatasetError
from vision.config import preset
from vision.extract import extract, to_gray
from vision.session import Sweep, build_model
from vision.visits import SetRecord

from .conftest import make_pano


@pytest.fixture(scope="module")
def view() -> np.ndarray:
    return render_view(make_pano(100), 0.0, 160, 120)


def _one_hot(idx: list[int]) -> np.ndarray:
    d = np.zeros((len(idx), 128), np.uint8)
    d[np.arange(len(idx)), idx] = 200
    return d


def _rec(idx: list[int]) -> SetRecord:
    kp = np.zeros((len(idx), 6), np.float32)
    kp[:, :2] = (160.0, 120.0)
    return SetRecord("P", "A", 0.0, kp, _one_hot(idx), np.ones(len(idx), bool), 320, 240)


def test_gray_image_with_a_channel_axis_is_gray(view):
    """An (h, w, 1) frame is taken as the (h, w) gray frame it is."""
    gray = cv2.cvtColor(view, cv2.COLOR_BGR2GRAY)
    assert gray.tolist() == to_gray(gray[:, :, None]).tolist()


def test_empty_image_is_a_named_error():
    """A 0x0 frame raises DatasetError, not OpenCV's error."""
    with pytest.raises(DatasetError, match="empty image"):
        to_gray(np.zeros((0, 0, 3), np.uint8))


def test_sixteen_bit_frame_is_refused_not_wrapped():
    """uint16 values above 255 raise DatasetError (astype would wrap them modulo 256)."""
    with pytest.raises(DatasetError, match="expected 8-bit values 0-255"):
        to_gray(np.full((48, 64), 1024, np.uint16))


def test_fractional_float_frame_is_refused():
    """A 0-1 float frame raises DatasetError (truncated it would be black)."""
    with pytest.raises(DatasetError, match="expected 8-bit values 0-255"):
        to_gray(np.full((48, 64, 3), 0.5, np.float32))


def test_colour_frame_of_whole_numbers_in_another_dtype_extracts_as_uint8(view):
    """A float32 BGR frame of values 0-255 gives the uint8 frame's keypoints."""
    expected = extract(view).keypoints.tolist()
    assert expected == extract(view.astype(np.float32)).keypoints.tolist()


@pytest.mark.parametrize("config", ["thesis", "default"])
def test_non_finite_heading_is_a_named_error(config):
    """A NaN heading raises DatasetError (the thesis answered a NaN heading)."""
    cfg = preset(config)
    sweep = Sweep(build_model([_rec([*range(10)])], cfg), cfg)
    with pytest.raises(DatasetError, match="finite"):
        sweep.add_frame(np.zeros((48, 64, 3), np.uint8), float("nan"))


def test_stored_keypoints_at_nan_positions_are_not_matched():
    """A set of 10 with 3 rows at NaN x: k = 10 - 3 = 7."""
    r = _rec([*range(10)])
    kp = r.keypoints.copy()
    kp[:3, 0] = np.nan
    model = build_model([dataclasses.replace(r, keypoints=kp)], preset("thesis"))
    assert [7] == model.set_k.tolist()


def test_stored_non_finite_descriptors_are_not_matched():
    """A set of 10 with one NaN and one inf descriptor row: k = 10 - 2 = 8, no NaN rows."""
    r = _rec([*range(10)])
    d = r.descriptors.astype(np.float32)
    d[0, 0], d[1, 5] = np.nan, np.inf
    model = build_model([dataclasses.replace(r, descriptors=d)], preset("thesis"))
    assert ([8], True) == (model.set_k.tolist(), bool(np.isfinite(model.desc).all()))


def test_a_nan_measured_heading_is_measured_again():
    """default: a visit whose stored measured headings hold a NaN gets finite headings."""
    recs = [
        dataclasses.replace(
            _rec([*range(10 * i, 10 * i + 10)]), heading_deg=h, measured_heading_deg=h + 1.0
        )
        for i, h in enumerate([0.0, 10.0, 20.0])
    ]
    recs[1] = dataclasses.replace(recs[1], measured_heading_deg=float("nan"))
    headings = build_model(recs, preset("default")).set_heading
    assert True is bool(np.isfinite(headings).all())
