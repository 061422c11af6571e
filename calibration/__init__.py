"""Geometry of the imaging chain and of known rigid things.

Frames and transforms (:mod:`calibration.frames`, :mod:`calibration.rotations`), the optical camera model
(:mod:`calibration.camera`), the X-ray projection model (:mod:`calibration.xray`), ChArUco boards
(:mod:`calibration.charuco`) and instrument models (:mod:`calibration.instrument`). Imports nothing of ours.
"""
