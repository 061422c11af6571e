"""Errors between two poses of one object (paper § Evaluation Criteria): ADD, ADD-S, the 2D projection distance and
the rotation angle. The model's evaluation and labeling's report against truth measure with these same functions.

Poses are ``T_src_from_obj`` (4, 4) in mm; model points (N, 3) in mm in ``obj``; K (3, 3) pixels.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from xray6d.calibration.frames import transform_points
from xray6d.calibration.rotations import rotation_angle_between
from xray6d.calibration.xray import project


def add(points: np.ndarray, T_gt: np.ndarray, T_pred: np.ndarray) -> float:
    """Mean distance (mm) between corresponding model points under the two poses."""
    return float(np.linalg.norm(transform_points(T_gt, points) - transform_points(T_pred, points), axis=1).mean())


#: Points per leaf of ADD-S's tree. Far from a screw's dense, thin shell of 18k vertices a query visits many
#: leaves; larger ones cost fewer visits. Training's validation of the screw's whole-frame stage (180 frames,
#: 12-24): 25.2 s with 16 (scipy's default), 20.7 with 64, 14.0 with 64 on both cores (35.0 s before, with the tree
#: on the predicted pose's points in the source frame, where the screw's axis is not along one of the tree's).
ADD_S_LEAFSIZE = 64


def add_s(points: np.ndarray, T_gt: np.ndarray, T_pred: np.ndarray) -> float:
    """Mean over the ground-truth-posed points of the distance to the nearest predicted-posed point (mm): the true
    nearest neighbour over all points (cKDTree), not over a subsample.

    Measured in ``obj`` with the ground-truth-posed points carried into the prediction's frame, which a rigid
    motion leaves the distances of; the query runs on every core, as nothing else does while a metric is taken."""
    q = transform_points(np.linalg.solve(T_pred, T_gt), points)
    d, _ = cKDTree(points, leafsize=ADD_S_LEAFSIZE).query(q, k=1, workers=-1)
    return float(d.mean())


def proj_2d(points: np.ndarray, K: np.ndarray, T_gt: np.ndarray, T_pred: np.ndarray) -> float:
    """Mean pixel distance between the model points projected under the two poses."""
    d = project(K, T_gt, points) - project(K, T_pred, points)
    return float(np.linalg.norm(d, axis=1).mean())


def rotation_error_deg(R_gt: np.ndarray, R_pred: np.ndarray, axis: np.ndarray | None = None) -> float:
    """Angle of ``R_gt^T R_pred`` in degrees; for an object with a continuous symmetry about ``axis`` (in ``obj``),
    the angle between the axis under the two rotations, since the spin about it is undefined."""
    if axis is not None:
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        u, v = R_gt @ a, R_pred @ a
        # atan2 of the cross and dot products keeps precision at small angles, where arccos does not.
        return math.degrees(math.atan2(float(np.linalg.norm(np.cross(u, v))), float(np.dot(u, v))))
    return math.degrees(rotation_angle_between(R_gt, R_pred))
