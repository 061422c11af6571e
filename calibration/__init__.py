"""Geometry of the imaging chain and of known rigid things.

Frames and transforms (:mod:`xray6d.calibration.frames`, :mod:`xray6d.calibration.rotations`), the optical camera model
(:mod:`xray6d.calibration.camera`), the X-ray projection model (:mod:`xray6d.calibration.xray`), ChArUco boards
(:mod:`xray6d.calibration.charuco`) and instrument models (:mod:`xray6d.calibration.instrument`). Imports nothing of ours.
"""
