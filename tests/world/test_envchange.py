"""Environment change: lighting and real photo objects, seeded."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from hal.world.envchange import EnvChange, apply_env_change
from hal.world.manifest import World


def _pano(demo: World) -> tuple[np.ndarray, object, object]:
    place = demo.place("bedroom")
    pano = place.reference
    return cv2.imread(str(demo.pano_path(pano))), place, pano


def test_env_change_repeats_with_the_seed(demo: World) -> None:
    """The same seed changes the panorama identically."""
    img, place, pano = _pano(demo)
    a = apply_env_change(img, place, pano, np.random.default_rng(4))  # type: ignore[arg-type]
    b = apply_env_change(img, place, pano, np.random.default_rng(4))  # type: ignore[arg-type]
    assert a.tobytes() == b.tobytes()


def test_objects_move_with_another_seed(demo: World) -> None:
    """Another seed puts the objects elsewhere (lighting off, so only objects differ)."""
    img, place, pano = _pano(demo)
    change = EnvChange(exposure_ev=0, color_temp=0, lamp_amplitude=0, objects=3)
    a = apply_env_change(img, place, pano, np.random.default_rng(1), change)  # type: ignore[arg-type]
    b = apply_env_change(img, place, pano, np.random.default_rng(2), change)  # type: ignore[arg-type]
    changed_a = np.any(a != img, axis=-1)
    changed_b = np.any(b != img, axis=-1)
    assert (True, True, False) == (
        changed_a.any(),
        changed_b.any(),
        bool((changed_a == changed_b).all()),
    )


def test_darker_lighting_lowers_brightness(demo: World) -> None:
    """An exposure change of -0.5 EV without objects makes the panorama darker."""
    img, place, pano = _pano(demo)
    change = EnvChange(exposure_ev=-0.5, objects=0)
    out = apply_env_change(img, place, pano, np.random.default_rng(0), change)  # type: ignore[arg-type]
    assert float(out.mean()) < 0.85 * float(img.mean())


def test_non_finite_setting_is_refused() -> None:
    """An infinite exposure shift (which would make every pixel white) is refused."""
    with pytest.raises(ValidationError, match="exposure_ev"):
        EnvChange(exposure_ev=float("inf"))
