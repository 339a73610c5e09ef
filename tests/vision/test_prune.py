"""Pruning keeps a keypoint only if the adjoining headings of its visit see it too."""

import numpy as np

from vision.prune import keep_masks, neighbour_index


def test_neighbours_wrap_around_north():
    """Heading 0's neighbours are 350 and 10."""
    headings = list(range(0, 360, 10))
    assert [35, 1] == neighbour_index(headings)[0]


def test_neighbours_of_a_partial_sweep():
    """A missing neighbour is simply absent."""
    assert [[1], [0, 2], [1]] == neighbour_index([0, 10, 20])


def test_keypoint_seen_in_a_neighbour_is_kept():
    """Set 0's first keypoint reappears in set 1; its second appears nowhere."""
    rng = np.random.default_rng(1)
    d = rng.integers(0, 255, (4, 128)).astype(np.uint8)
    sets = [d[[0, 1]], d[[0, 2]], d[[3]]]
    masks = keep_masks(sets, [0, 10, 20])
    assert [[True, False], [True, False], [False]] == [m.tolist() for m in masks]
