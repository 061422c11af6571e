"""The simulator's pixel noise: normal, reproducible from the frame's seed alone, blind to OpenCV's global RNG."""

import cv2
import numpy as np
import pytest
from scipy import stats

from xray6d.hardware.sim.noise import gaussian


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_is_normal_with_the_asked_sigma(seed):
    z = gaussian(np.random.default_rng(seed), (300, 400), 2.5)
    assert z.dtype == np.float32 and z.shape == (300, 400)
    assert abs(z.mean()) < 0.02 and abs(z.std() / 2.5 - 1) < 0.01
    assert stats.kstest(z.ravel()[:50_000] / 2.5, "norm").pvalue > 0.01
    assert np.abs(z).max() <= 2.5 * 4.33  # the quantile table's truncation


def test_noise_depends_on_the_frame_generator_only():
    a = gaussian(np.random.default_rng(7), (64, 65))
    cv2.setRNGSeed(123)  # another OpenCV user in the process
    cv2.randn(np.empty((10, 10), np.float32), 0, 1)
    b = gaussian(np.random.default_rng(7), (64, 65))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, gaussian(np.random.default_rng(8), (64, 65)))
