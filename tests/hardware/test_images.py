"""Image delivery by export folder and the cv2.VideoCapture camera, on real files."""

import threading
import time

import cv2
import numpy as np
import pytest

from xray6d.hardware.camera import VideoCaptureCamera
from xray6d.hardware.errors import CameraError, DeviceError, ImageNotReceived
from xray6d.hardware.images import ExportFolder
from xray6d.hardware.sim.device import SimRig
from xray6d.hardware.sim.dicom import write_atomic


@pytest.fixture(scope="module")
def exposures(lab):
    sim = SimRig(lab, seed=1, time_scale=0)
    return [sim.expose() for _ in range(3)]


def test_export_folder_matches_by_uid_and_waits_out_partial_files(tmp_path, exposures):
    folder = ExportFolder(tmp_path, poll_s=0.02)
    a, b, c = exposures
    write_atomic(a.dataset, tmp_path / "0001.dcm")
    data = (tmp_path / "0001.dcm").read_bytes()
    (tmp_path / "0002.dcm").write_bytes(data[: len(data) // 3])  # a file the modality is still writing
    assert folder.wait_for(a.uid, 1.0).SOPInstanceUID == a.uid

    def finish_later():
        time.sleep(0.2)
        write_atomic(b.dataset, tmp_path / "0002.dcm")

    threading.Thread(target=finish_later).start()
    got = folder.wait_for(b.uid, 5.0)
    assert got.SOPInstanceUID == b.uid
    np.testing.assert_array_equal(got.pixel_array, b.dataset.pixel_array)
    t0 = time.monotonic()
    with pytest.raises(ImageNotReceived, match=c.uid):
        folder.wait_for(c.uid, 0.3)
    assert time.monotonic() - t0 < 2


def test_export_folder_must_exist(tmp_path):
    with pytest.raises(DeviceError, match="does not exist"):
        ExportFolder(tmp_path / "nope")


def test_videocapture_camera_reads_an_image_sequence(tmp_path, lab):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"cam_{i:03d}.png"), f)
    cam = VideoCaptureCamera(str(tmp_path / "cam_%03d.png"))
    for f in frames:
        np.testing.assert_array_equal(cam.grab(), cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
    with pytest.raises(CameraError, match="no frame"):
        cam.grab()
    cam.close()


def test_videocapture_camera_that_cannot_open(tmp_path):
    with pytest.raises(CameraError, match="cannot be opened"):
        VideoCaptureCamera(str(tmp_path / "missing_%03d.png"))


class _LateSlices:
    """Image delivery whose CBCT slices arrive ``at`` seconds after the sweep's command, as a modality's
    reconstruction and a retried C-STORE make them."""

    def __init__(self, at):
        self.at, self.t0 = dict(at), None

    def wait_for(self, uid, timeout_s):
        from pydicom.dataset import Dataset

        left = self.t0 + self.at[uid] - time.monotonic()
        if left > timeout_s:
            time.sleep(timeout_s)
            raise ImageNotReceived(f"no image with SOP Instance UID {uid} within {timeout_s:g} s")
        time.sleep(max(left, 0.0))
        ds = Dataset()
        ds.SOPInstanceUID = uid
        return ds


class _SweepingCarm:
    def __init__(self, uids, images):
        self.uids, self.images = uids, images
        self.model = type("Model", (), {"settle_s": 0.0})()

    def cbct(self):
        self.images.t0 = time.monotonic()
        return list(self.uids)


def test_a_cbct_series_has_one_deadline_not_one_exposures_per_slice():
    from xray6d.hardware.rig import Rig

    uids = ["1.2.3.1", "1.2.3.2", "1.2.3.3"]
    images = _LateSlices({"1.2.3.1": 0.3, "1.2.3.2": 0.32, "1.2.3.3": 0.34})
    rig = Rig(_SweepingCarm(uids, images), None, images, None, settle_s=0.0, image_timeout_s=0.1,
              cbct_timeout_s=2.0)
    # the first slice comes three exposures' timeouts after the sweep, and the series is still whole
    assert [ds.SOPInstanceUID for ds in rig.scan_cbct()] == uids
    rig.cbct_timeout_s = 0.2
    with pytest.raises(ImageNotReceived, match=r"CBCT series: 3 of its 3 slices not received within 0.2 s"):
        rig.scan_cbct()
