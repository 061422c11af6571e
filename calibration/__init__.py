"""Geometry of the imaging chain and of known rigid things, and the calibrate procedures.

Frames and transforms (:mod:`xray6d.calibration.frames`: ``Pose``, the one rvec -> 4x4), rotations
(:mod:`xray6d.calibration.rotations`), the optical camera model (:mod:`xray6d.calibration.camera`), the X-ray
projection model (:mod:`xray6d.calibration.xray`: the one ``project`` and ``pixel_rays``), the C-arm model and its
forward kinematics (:mod:`xray6d.calibration.carm`), the X-ray frame reader (:mod:`xray6d.calibration.dicomfile`),
ChArUco boards and their detector (:mod:`xray6d.calibration.charuco`, :mod:`xray6d.calibration.detect`), instrument
models with the ``Symmetry`` value and the ``ObjectModel`` of a class (:mod:`xray6d.calibration.instrument`), pose
errors (:mod:`xray6d.calibration.pose_error`). Imports nothing of ours but the shared infrastructure
(``xray6d.errors``, ``xray6d.config``, ...).
"""
