"""Blob centres under uneven light: a disk's refined centre is where the disk is, not pulled towards the brighter
side of an illumination gradient (vignetting scales paper and ink alike)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xray6d.calibration.detect import _refine_centres


def _disk_image(centre, radius, paper, ink, gradient, angle, blur, size=96, oversample=8):
    """A disk of ``radius`` px at ``centre`` on paper, lit by ``1 + gradient * (distance along angle) / size``,
    blurred by a Gaussian of ``blur`` px; rendered at ``oversample`` x and averaged down (area sampling)."""
    n = size * oversample
    yy, xx = (np.mgrid[0:n, 0:n] + 0.5) / oversample - 0.5
    inside = np.hypot(xx - centre[0], yy - centre[1]) <= radius
    light = 1.0 + gradient * ((xx - size / 2) * np.cos(angle) + (yy - size / 2) * np.sin(angle)) / size
    img = np.where(inside, ink, paper) * light
    img = img.reshape(size, oversample, size, oversample).mean((1, 3))
    return cv2.GaussianBlur(img, (0, 0), blur) if blur > 0 else img


@settings(max_examples=25, deadline=None)
@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(4.0, 12.0), st.floats(0.0, 0.6),
       st.floats(0.0, 2 * np.pi), st.floats(0.0, 1.0))
def test_a_dark_disk_is_found_where_it_is_under_an_illumination_gradient(dx, dy, radius, gradient, angle, blur):
    """Up to 60 % more light across the image (the lab's vignetting gives ~5 % across a circle): the centre is
    within 0.02 px of the disk's (0.015 the worst on a grid over these ranges, at 4 px radius and 1 px blur; the
    lab's circles are ~10 px across); a constant background estimate was off by up to ~0.05 px here."""
    c = np.array([48.0 + dx, 48.0 + dy])
    img = _disk_image(c, radius, 220.0, 40.0, gradient, angle, blur)
    start = c + [0.6, -0.4]  # what the blob detector gives, roughly
    out = _refine_centres(img, start[None], dark=True)[0]
    assert np.hypot(*(out - c)) < 0.02, (out, c)


@pytest.mark.parametrize("gradient", [0.0, 0.1])
def test_a_bright_end_is_found_where_it_is(gradient):
    """A dome's bright end on dark foam keeps the ring's median as its background (a plane would follow the
    cylinder's side, and measured on the dome it doubled the calibration's residual): with light 2 % uneven across
    the window, a lab's vignetting, the centre is within 0.015 px (0.003 with even light)."""
    c = np.array([47.3, 48.8])
    img = _disk_image(c, 5.0, 30.0, 230.0, gradient, 0.7, 0.6)
    out = _refine_centres(img, (c + [0.08, -0.06])[None], dark=False)[0]
    assert np.hypot(*(out - c)) < (0.005 if gradient == 0 else 0.015), (out, c)
