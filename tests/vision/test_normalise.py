"""`extract.normalise`: a frame's 0.5th-99.5th percentile grey stretched to 0-255 before
SIFT, every frame ('stretch') or a dark one only ('dark'), on hand-computed histograms and
real extraction of rendered frames."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from hal.world.equirect import render_view
from robotd.errors import DatabaseError
from vision.config import ExtractConfig, preset
from vision.database import KeypointDB
from vision.extract import extract, extract_all, grey_stats, is_dark, normalise

from .conftest import make_pano, sweep_frames

STRETCH = ExtractConfig(normalise="stretch")
DARK = ExtractConfig(normalise="dark")


def _image(counts: dict[int, int]) -> np.ndarray:
    """A 10 x 100 uint8 image holding `counts[g]` pixels of grey g (1,000 in all)."""
    flat = np.concatenate([np.full(n, g, np.uint8) for g, n in counts.items()])
    assert flat.size == 1000
    return np.random.default_rng(0).permutation(flat).reshape(10, 100)


# 4 px at 0 (0.4 %, below the 0.5th percentile), 10 at 20 (cumulative 14: the 0.5th
# percentile is 20), 980 at 100 (994), 2 at 220 (996 >= 995: the 99.5th is 220), 4 at 255.
# Mean (0*4 + 20*10 + 100*980 + 220*2 + 255*4) / 1000 = 99.66.
BRIGHT = {0: 4, 20: 10, 100: 980, 220: 2, 255: 4}
# The same shape darker: 0.5th percentile 5, 99.5th 50 (below 64), mean (50 + 24500 + 100
# + 240) / 1000 = 24.89.
DIM = {0: 4, 5: 10, 25: 980, 50: 2, 60: 4}


def _view(gain: float = 1.0) -> np.ndarray:
    """A 320x240 rendered view of a synthetic room, its light scaled by `gain`."""
    view = render_view(make_pano(100), 90.0, 320, 240).astype(np.float32) * gain
    return np.clip(np.rint(view), 0, 255).astype(np.uint8)


def test_grey_stats_are_the_histograms_percentiles_and_mean():
    """The 0.5th and 99.5th percentile grey and the mean, counted by hand."""
    assert (20, 220, pytest.approx(99.66)) == grey_stats(_image(BRIGHT))


def test_stretch_maps_the_percentiles_to_0_and_255():
    """20 -> 0, 100 -> round(80 * 255 / 200) = 102, 220 -> 255; beyond them clipped."""
    image = _image(BRIGHT)
    expected = {0: 0, 20: 0, 100: 102, 220: 255, 255: 255}
    out = normalise(image, STRETCH)
    assert expected == {int(g): int(out[image == g][0]) for g in BRIGHT}


def test_dark_stretches_a_frame_whose_high_grey_is_low():
    """99.5th percentile 50 < 64: 5 -> 0, 25 -> round(20 * 255 / 45) = 113, 50 -> 255."""
    image = _image(DIM)
    expected = {0: 0, 5: 0, 25: 113, 50: 255, 60: 255}
    out = normalise(image, DARK)
    assert expected == {int(g): int(out[image == g][0]) for g in DIM}


def test_dark_leaves_a_well_exposed_histogram_alone():
    """99.5th percentile 220 and mean 99.66: not dark, returned as it is."""
    image = _image(BRIGHT)
    assert not is_dark(image, DARK)
    assert np.array_equal(image, normalise(image, DARK))


def test_dark_leaves_a_bare_wall_of_one_mid_grey_alone():
    """Percentiles 115 and 120 (ZInD's bare walls): narrow but not dark, so not
    stretched 51 times over into noise."""
    image = _image({115: 5, 120: 990, 126: 5})
    assert (115, 120) == grey_stats(image)[:2]
    assert np.array_equal(image, normalise(image, DARK))


def test_dark_takes_a_low_mean_alone_as_dark():
    """A bright highlight (99.5th percentile 220) over a frame of mean 30.96 < 40."""
    image = _image({0: 4, 10: 10, 30: 980, 220: 2, 255: 4})
    assert is_dark(image, DARK)


def test_default_normalises_dark_frames_and_the_thesis_none():
    """`default` (and `cautious`, made from it) stretches dark frames; `thesis` never."""
    modes = [preset(name).extract.normalise for name in ("default", "cautious", "thesis")]
    assert ["dark", "dark", "none"] == modes


def test_a_frame_of_one_grey_is_left_as_it_is():
    """No spread to stretch: the frame comes back unchanged, not divided by zero."""
    image = np.full((24, 32), 7, np.uint8)
    assert np.array_equal(image, normalise(image, STRETCH))


def test_none_leaves_every_frame_alone():
    """'none' (as before the setting) returns the frame untouched, dark or not."""
    image = _image(DIM)
    assert np.array_equal(image, normalise(image, ExtractConfig()))


def test_a_well_exposed_frame_extracts_the_same_under_dark():
    """A rendered view, not dark, gives `none`'s keypoints and descriptors exactly."""
    view = _view()
    assert not is_dark(view[:, :, 1], DARK)
    plain, dark = extract(view, ExtractConfig()), extract(view, DARK)
    assert np.array_equal(plain.keypoints, dark.keypoints)
    assert np.array_equal(plain.descriptors, dark.descriptors)


def test_a_dark_frames_keypoints_return():
    """Three stops under (x 1/8), SIFT's absolute contrast threshold finds none of the
    view's keypoints; stretched ('dark'), most of the view's are found again within a
    pixel (35 in the view, 30 of them again here)."""
    bright, dim = extract(_view()), _view(0.125)
    assert 0 == len(extract(dim))
    back = extract(dim, DARK)
    near = np.hypot(
        bright.keypoints[:, None, 0] - back.keypoints[None, :, 0],
        bright.keypoints[:, None, 1] - back.keypoints[None, :, 1],
    ).min(axis=1)
    assert np.mean(near < 1.0) > 0.75


def test_a_database_recorded_before_the_setting_reads_as_none():
    """Settings stored without `normalise` (older files) are `none`'s, so they still
    compare equal to a configuration that does not normalise."""
    old = ExtractConfig(upright=True).model_dump(exclude={"normalise"})
    old.pop("dark_high_grey")
    old.pop("dark_mean_grey")
    stored = ExtractConfig.model_validate(old)
    assert preset("default+extract.normalise=none").extract == stored


def test_a_database_extracted_before_the_setting_serves_and_learns_default(tmp_path: Path):
    """The normalisation changes which keypoints a dark frame gives, not what a descriptor
    means: a file extracted as before (`none`) takes a visit of `default` (`dark`) and is
    matched by it, where any other extraction setting is still refused by name (a lab's
    upgrade needs no reextract)."""
    frames = sweep_frames(make_pano(100), (160, 120))
    with KeypointDB(tmp_path / "k.sqlite") as db:
        db.add_visit("room0", "A", frames, preset("default+extract.normalise=none"))
        db.add_visit("room0", "B", frames, preset("default"))
        assert preset("default+extract.normalise=none").extract == db.check_extracted(
            preset("default")
        )
        said = re.escape("extract.upright is True there, False")
        with pytest.raises(DatabaseError, match=said):
            db.add_visit("room0", "C", frames, preset("default+extract.upright=false"))


@pytest.mark.parametrize("gain", [1.0, 0.125])
def test_configurations_extracted_together_give_what_each_would_alone(gain: float):
    """`thesis` (none) beside `default` (dark) on a lit frame (one detection shared) and on
    a dark one (detected apart): each as extracted alone."""
    view = _view(gain)
    cfgs = [preset("thesis").extract, preset("default").extract, STRETCH]
    alone = [extract(view, cfg) for cfg in cfgs]
    together = extract_all(view, cfgs)
    assert [(a.keypoints.tolist(), a.descriptors.tolist()) for a in alone] == [
        (t.keypoints.tolist(), t.descriptors.tolist()) for t in together
    ]
