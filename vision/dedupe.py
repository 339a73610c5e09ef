"""One row per physical feature of a stored sweep.

Neighbouring frames of a sweep overlap (48.8 deg field of view, 10 deg steps), so most
features are stored in three to five sets. For the `votes` model a visit only needs each
feature once: keypoints matched (distance < threshold) between adjoining headings of the
same visit are chained into one feature, and the one nearest its image centre (least lens
and perspective distortion) stands for it. That cuts the rows to match 2-4x.
"""

from __future__ import annotations

import numpy as np

from vision.match import match_blas, unit_descriptors
from vision.prune import neighbour_index


def representatives(
    descriptors: list[np.ndarray], xs: list[np.ndarray], widths: list[float],
    headings_deg: list[float], threshold: float = 0.35, step_deg: float = 10.0,
) -> list[np.ndarray]:
    """A boolean mask per set of one visit: True for the keypoints that stand for their
    feature."""
    offsets = np.cumsum([0] + [d.shape[0] for d in descriptors])
    parent = np.arange(offsets[-1])

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    units = [unit_descriptors(d) for d in descriptors]
    for i, nbs in enumerate(neighbour_index(headings_deg, step_deg)):
        for j in nbs:
            if j < i or not units[i].shape[0] or not units[j].shape[0]:
                continue
            pairs = match_blas(units[i], units[j], threshold)
            for a, b in zip(pairs.q + offsets[i], pairs.d + offsets[j], strict=True):
                ra, rb = find(int(a)), find(int(b))
                if ra != rb:
                    parent[rb] = ra
    roots = np.array([find(int(a)) for a in range(offsets[-1])], dtype=np.int64)
    centrality = np.concatenate(
        [np.abs(x - w / 2.0) for x, w in zip(xs, widths, strict=True)]) if xs else np.zeros(0)
    keep = np.zeros(offsets[-1], bool)
    if roots.size:
        order = np.lexsort((centrality, roots))
        first = np.r_[True, roots[order][1:] != roots[order][:-1]]
        keep[order[first]] = True
    return [keep[offsets[i]:offsets[i + 1]] for i in range(len(descriptors))]
