"""Keypoint pruning by the robot's own overlap (thesis section 3.3).

A keypoint of set (place, visit, heading h) is kept only if it matches a keypoint of the
same visit at h - step or h + step: a feature seen from one heading only is not robust.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vision.match import match, unit_descriptors


def neighbour_index(headings_deg: Sequence[float], step_deg: float = 10.0) -> list[list[int]]:
    """For each heading, the indices of the sets at heading -/+ step (mod 360)."""
    h = np.mod(np.asarray(headings_deg, dtype=np.float64), 360.0)
    out: list[list[int]] = []
    for hi in h:
        nb = []
        for target in ((hi - step_deg) % 360.0, (hi + step_deg) % 360.0):
            diff = np.abs((h - target + 180.0) % 360.0 - 180.0)
            j = int(np.argmin(diff))
            # half a step of slack: sweeps with a start offset keep their spacing
            if diff[j] < step_deg / 2 and j not in nb:
                nb.append(j)
        out.append(nb)
    return out


def keep_masks(
    descriptors: Sequence[np.ndarray],
    headings_deg: Sequence[float],
    threshold: float = 0.35,
    step_deg: float = 10.0,
) -> list[np.ndarray]:
    """One boolean mask per set of a visit: True where the keypoint survives pruning."""
    units = [unit_descriptors(d) for d in descriptors]
    masks = []
    for i, nbs in enumerate(neighbour_index(headings_deg, step_deg)):
        keep = np.zeros(units[i].shape[0], dtype=bool)
        for j in nbs:
            if units[i].shape[0] and units[j].shape[0]:
                keep[match(units[i], units[j], threshold, "blas").q] = True
        masks.append(keep)
    return masks
