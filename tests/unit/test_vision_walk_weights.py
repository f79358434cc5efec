"""The track walk's centroids (vision.needle): a pixel that the mask's closing added may be lighter
than the reference; its weight must not cancel its neighbours' (a walk once jumped 100 px past the
tip into bare gel, on the realistic world's seed 39, where a pushed bead lay ahead of the tip)."""
from __future__ import annotations

import numpy as np
import pytest

from needlerig.vision.needle import MIN_PIXEL_WEIGHT, NeedleDetector, _filled_pixels


def test_the_walk_weights_are_positive_even_where_the_darkening_is_not():
    d = np.array([[5.0, -4.999], [0.0, 2.0]])
    mask = np.array([[2, 2], [0, 2]], np.uint8)
    pix, w = _filled_pixels(mask, d, (0, 0, 2, 2))
    assert pix.tolist() == [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]
    assert w.tolist() == [5.0, MIN_PIXEL_WEIGHT, 2.0]


@pytest.mark.parametrize("end", [50, 53, 57])
def test_a_walk_stops_at_the_end_of_the_needle_where_the_last_pixels_nearly_cancel(end):
    h, w = 120, 60
    det = NeedleDetector(np.full((h, w), 200, np.uint8), (30.0, 2.0))
    d = np.zeros((h, w))
    mask = np.zeros((h, w), np.uint8)
    d[2:end, 29:32] = 20.0  # the needle: straight down from the port
    mask[2:end, 29:32] = 1
    # its last three pixels as a closing leaves them: two lighter than the reference, one darker,
    # their darkening summing to nearly 0 (its centroid, so weighted, lies 5 m further on)
    d[end, 30], d[end + 1, 30], d[end + 2, 30] = -2.0, -1.0, 3.001
    mask[end:end + 3, 30] = 1
    pix, weights = det._component_at_port(mask, d)
    pts = det._walk(pix, weights, mask, d)
    assert end - 1 <= float(pts[-1, 1]) <= end + 3  # it ends where the needle does
    assert np.all(np.hypot(*np.diff(pts, axis=0).T) <= det.params.step_px + 1e-9)
