"""The simulated rig's motion in time, its refusals and its exposures, against the C-arm model and the truth."""

import numpy as np
import pytest

from xray6d.calibration.xray import xray_from_dicom
from xray6d.hardware.sim.device import SimRefused, SimRig
from xray6d.calibration.placement import resting_on_board
from xray6d.hardware.state import RigState, travel_time_s


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.fixture()
def rig(lab):
    clock = Clock()
    return SimRig(lab, seed=3, time_scale=1.0, clock=clock, start=RigState(sid=1000, fov=300)), clock


def test_motion_takes_the_time_the_axis_speeds_give(rig, lab):
    sim, clock = rig
    target = dict(rx=30.0, ry=-12.0, rz=45.0, sid=1100.0, fov=200.0)
    sim.move_carm(**target)
    start = RigState(sid=1000, fov=300).to_dict()
    # rz: 45 deg at 15 deg/s = 3 s is the slowest axis; settling follows.
    expected = travel_time_s(lab.carm, start, target) + lab.carm.settle_s
    assert expected == pytest.approx(3.0 + lab.carm.settle_s, abs=0.05)
    clock.t += 0.5 * expected
    assert sim.moving("carm")
    mid = sim.true_state()
    assert 5 < mid.rz < 40
    clock.t += 0.5 * expected - 0.05
    assert sim.moving("carm")
    clock.t += 0.1  # the positioning error (0.05 deg sigma) adds a few ms of travel
    assert not sim.moving("carm")
    end = sim.true_state()
    np.testing.assert_allclose(end.carm(), list(target.values()), atol=0.3)  # positioning error, 0.05 deg sigma
    assert sim.target("carm") == tuple(target.values())


def test_time_scale_shrinks_motion(lab):
    clock = Clock()
    sim = SimRig(lab, time_scale=0.01, clock=clock)
    sim.move_table(100.0, 0.0, 700.0)
    clock.t += (100 / lab.carm.table.tx.speed + lab.carm.settle_s) * 0.01 - 0.001
    assert sim.moving("table")
    clock.t += 0.002
    assert not sim.moving("table")


def test_refusals_carry_scpi_codes(rig):
    sim, clock = rig
    with pytest.raises(SimRefused) as e:
        sim.move_carm(95.0, 0, 0, 1000, 300)
    assert e.value.code == -222 and "rx=95" in str(e.value)
    sim.move_carm(10.0, 0, 0, 1000, 300)
    with pytest.raises(SimRefused) as e:
        sim.move_carm(0.0, 0, 0, 1000, 300)
    assert e.value.code == -221
    with pytest.raises(SimRefused) as e:
        sim.expose()
    assert e.value.code == -221


def test_stop_freezes_the_axes_where_they_are(rig):
    sim, clock = rig
    sim.move_carm(60.0, 0, 0, 1000, 300)  # 5 s at 12 deg/s
    clock.t += 2.0
    sim.stop("carm")
    assert not sim.moving("carm")
    here = sim.true_state().rx
    assert 20 < here < 28
    clock.t += 10
    assert sim.true_state().rx == here


def test_exposure_header_and_truth_agree(rig, cube, lab):
    sim, clock = rig
    sim.place(cube, resting_on_board(cube, lab.board, "+x", 20.0))
    sim.move_carm(12.0, -7.0, 5.0, 1150.0, 260.0)
    sim.move_table(3.0, -4.0, 710.0)
    clock.t += 60
    exp = sim.expose()
    assert exp.number == 1 and exp.truth["sop_instance_uid"] == exp.uid == exp.dataset.SOPInstanceUID
    np.testing.assert_array_equal(xray_from_dicom(exp.dataset).K, exp.truth["K_xray"])
    assert float(exp.dataset.PositionerSecondaryAngle) == pytest.approx(12.0, abs=0.3)
    assert exp.truth["state_commanded"]["rx"] == 12.0
    # The cube's projected centre lies where the truth says.
    T = np.array(exp.truth["T_src_from_obj"][0])
    uvw = np.array(exp.truth["K_xray"]) @ T[:3, 3]
    u, v = uvw[:2] / uvw[2]
    img = exp.dataset.pixel_array
    assert img[int(v), int(u)] < np.median(img) - 200  # attenuating: dark in MONOCHROME2


def test_in_process_backend_is_the_same_rig(lab, cube):
    from xray6d.hardware.errors import OutOfRange
    from xray6d.hardware.sim.backend import sim_rig

    rig, sim = sim_rig(lab, seed=4)
    sim.place(cube, resting_on_board(cube, lab.board, "-y", -30.0))
    st = RigState(rx=-25, ry=35, rz=-20, sid=1180, fov=200, tx=-10, ty=25, tz=680)
    reported = rig.move_to(st)
    assert abs(reported.ry - 35) < 0.3 and reported.sid == 1180
    cap = rig.capture()
    truth = sim.exposures[-1].truth
    assert truth["sop_instance_uid"] == cap.uid and truth["state_commanded"] == st.to_dict()
    np.testing.assert_array_equal(xray_from_dicom(cap.dataset).K, truth["K_xray"])
    with pytest.raises(OutOfRange, match="ry=-91"):
        rig.move_to(RigState(ry=-91))
