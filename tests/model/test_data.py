"""Image reading and the photometric / compositing augmentations."""

import cv2
import numpy as np
import pydicom
import pytest

from xray6d.errors import ConfigError
from xray6d.dataset.reader import read_dataset
from xray6d.model.data import (DEFAULT_AUG, PoseDataset, clutter, occlude, photometric, read_image, relevel,
                               replace_background)


def test_png_8_and_16_bit_and_dicom_read_to_the_same_scale(tiny_data, tmp_path):
    ds = read_dataset(tiny_data)
    fr = ds.split("train")[0]
    dcm = tiny_data / "dicom" / f"{fr.frame}.dcm"
    stored = pydicom.dcmread(dcm).pixel_array
    from_dicom = read_image(dcm, 1)
    np.testing.assert_allclose(from_dicom, stored / 4095.0, atol=1e-7)
    from_png8 = read_image(fr.image_path, 1)
    assert np.abs(from_png8 - from_dicom).max() <= 0.5 / 255 + 1e-6  # the 8-bit rendering's rounding only
    p16 = tmp_path / "x16.png"
    cv2.imwrite(str(p16), (from_dicom * 65535).round().astype(np.uint16))
    np.testing.assert_allclose(read_image(p16, 1), from_dicom, atol=1e-5)
    rgb = read_image(p16, 3)
    assert rgb.shape == from_dicom.shape + (3,)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"nope")
    with pytest.raises(ConfigError, match="cannot be read"):
        read_image(bad, 1)


def test_xray_background_replacement_keeps_the_objects_attenuation():
    img = np.full((60, 80), 0.8, np.float32)
    mask = np.zeros((60, 80), np.uint8)
    mask[20:40, 30:50] = 1
    img[mask > 0] = 0.5  # 0.3 of attenuation over air
    bg = np.tile(np.linspace(0.4, 0.9, 80, dtype=np.float32), (60, 1))
    out = replace_background(img, mask, bg, xray=True)
    np.testing.assert_allclose(out[mask > 0], bg[mask > 0] - 0.3, atol=1e-6)
    far = np.ones_like(mask, bool)
    far[10:50, 20:60] = False
    np.testing.assert_allclose(out[far], bg[far], atol=1e-6)
    rgb = replace_background(np.dstack([img] * 3), mask, np.dstack([bg] * 3), xray=False)
    np.testing.assert_allclose(rgb[mask > 0], 0.5)


def test_xray_occlusion_reduces_attenuation_only():
    rng = np.random.default_rng(0)
    img = np.full((100, 100), 0.9, np.float32)
    img[30:70, 30:70] = 0.4
    kp = np.array([[[50, 50]] + [[30, 30], [30, 70], [70, 30], [70, 70]] * 2], float)
    out = occlude(img, kp, xray=True, rng=rng)
    changed = out != img
    assert changed.any()
    # never darker (more attenuating) than before, never brighter than the air
    assert np.all(out >= img - 1e-6) and out.max() <= 0.9 + 1e-6


def test_clutter_adds_attenuation_whatever_the_image_holds():
    """Line integrals add: the clutter subtracts the same field from any image (where nothing clips at 0), only
    darkens, and reaches beyond the object into the whole frame."""
    air = np.full((742, 960), 0.87, np.float32)
    screw = air.copy()
    screw[300:320, 400:560] = 0.45
    a, b = clutter(air, np.random.default_rng(4)), clutter(screw, np.random.default_rng(4))
    assert a.dtype == np.float32 and a.shape == air.shape
    field = air - a
    assert field.min() >= -1e-6 and field.max() > 0.01
    unclipped = b > 0
    np.testing.assert_allclose((screw - b)[unclipped], field[unclipped], atol=1e-6)
    assert np.mean(field > 1e-3) > 0.3  # clutter everywhere, not only near the object
    assert not np.allclose(clutter(air, np.random.default_rng(5)), a)


def test_clutter_lies_over_the_instrument_it_is_told_of():
    """Bone lies around an instrument in use: with the object's keypoints given, solids gather on it, so that a
    corner object is crossed by far more than the frame-wide scatter puts there (measured against the slab's
    level, the same with or without)."""
    air = np.full((742, 960), 0.95, np.float32)
    at = np.array([[60.0, 60.0], [90.0, 70.0]])

    def over_object(near):
        out = []
        for seed in range(40):
            field = air - clutter(air, np.random.default_rng(seed), near)
            out.append(field[60:71, 60:91].mean() - np.median(field))
        return np.mean(out)

    assert over_object(at) > 0.05 and over_object(None) < 0.02  # measured: 0.10 and -0.003


def test_no_clutter_leaves_the_augmentation_draws_alone(tiny_data):
    """clutter 0 (the default) draws nothing: runs from before it existed augment exactly as they did."""
    ds = read_dataset(tiny_data)
    plain = PoseDataset(ds.split("train"), 1, 64, augment=True, seed=5)
    off = PoseDataset(ds.split("train"), 1, 64, augment=True, seed=5, aug={"clutter": 0.0})
    on = PoseDataset(ds.split("train"), 1, 64, augment=True, seed=5, aug={"clutter": 1.0})
    assert torch_equal(plain[0][0], off[0][0])
    assert not torch_equal(plain[0][0], on[0][0])


def test_a_relevelled_window_is_the_augmented_one_less_its_median(tiny_data):
    """Training's re-levelled windows are its plain ones, every augmentation drawn alike, less their median: the
    input a re-levelling point stage gets at inference (model.points.PointStage.maps_in)."""
    ds = read_dataset(tiny_data)
    kw = dict(augment=True, seed=3, aug={"clutter": 1.0}, objects=ds.objects, stage="zoom", zoom=(64, 1.5))
    plain = PoseDataset(ds.split("train"), 1, 64, **kw)
    level = PoseDataset(ds.split("train"), 1, 64, relevel=True, **kw)
    for i in range(len(plain)):
        x, t, K, _ = plain[i]
        y, u, L, _ = level[i]
        assert torch_equal(t, u) and torch_equal(K, L)
        np.testing.assert_allclose(y.numpy()[0], relevel(x.numpy()[0]), atol=1e-6)
        sample = y.numpy()[0, ::2, ::2]
        # The middle value of every other pixel is 0: as many below it as the order statistic allows, ties aside.
        assert int((sample < 0).sum()) <= sample.size // 2 < int((sample <= 0).sum()) and float(y.max()) > 0


def test_a_uniform_attenuator_leaves_a_relevelled_window_as_it_was():
    """A slab of even thickness behind the instrument lowers every pixel of a log image by one amount: re-levelled,
    the window is the same whatever the amount, bit for bit but for float rounding."""
    rng = np.random.default_rng(2)
    win = rng.uniform(0.3, 0.9, (40, 56)).astype(np.float32)
    for slab in (0.05, 0.26, 0.29):
        np.testing.assert_allclose(relevel(win - np.float32(slab)), relevel(win), atol=2e-7)
    assert relevel(win).dtype == np.float32


def test_photometric_stays_in_range_and_changes_the_image():
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 1, (50, 50)).astype(np.float32)
    out = photometric(img, DEFAULT_AUG, rng)
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1
    assert np.abs(out - img).mean() > 1e-3


def test_augmented_samples_are_deterministic_per_seed_and_epoch(tiny_data):
    ds = read_dataset(tiny_data)
    a = PoseDataset(ds.split("train"), 1, 64, augment=True, seed=5)
    b = PoseDataset(ds.split("train"), 1, 64, augment=True, seed=5)
    x1, t1, K1, _ = a[0]
    x2, t2, K2, _ = b[0]
    assert torch_equal(x1, x2) and torch_equal(t1, t2) and torch_equal(K1, K2)
    b.epoch = 1
    assert not torch_equal(b[0][0], x1)
    assert 0 <= float(x1.min()) and float(x1.max()) <= 1


def torch_equal(a, b):
    return a.shape == b.shape and bool((a == b).all())


def test_image_size_that_contradicts_its_label_fails(tiny_data, tmp_path):
    import shutil

    d = tmp_path / "ds"
    shutil.copytree(tiny_data, d)
    victim = (d / "train.txt").read_text().split()[0]
    cv2.imwrite(str(d / victim), np.zeros((50, 50), np.uint8))
    with pytest.raises(ConfigError, match="image_w image_h"):
        read_dataset(d)
