"""Traversal order of a plan's frames, and its duration estimated from the C-arm model's axis speeds.

A move's time is that of its slowest axis (all axes of both devices move at once), plus ``settle_s`` per frame.
Placements are visited in the plan's order (each change is an operator's job); within a placement the states are
ordered to cut travel: greedy nearest neighbour in that time metric, or a serpentine over the stepped axes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from xray6d.calibration.carm import CarmModel
from xray6d.hardware.state import AXES, axis_ranges



def _inv_speeds(carm: CarmModel) -> np.ndarray:
    r = axis_ranges(carm)
    return np.array([1.0 / r[a].speed if r[a].speed else 0.0 for a in AXES])


def _matrix(frames) -> np.ndarray:
    return np.array([[getattr(f.state, a) for a in AXES] for f in frames], float).reshape(-1, len(AXES))


def travel_s(carm: CarmModel, frames: Sequence) -> float:
    """Seconds of motion to visit ``frames`` in the given order, starting at the first one."""
    if len(frames) < 2:
        return 0.0
    X = _matrix(frames)
    return float((np.abs(np.diff(X, axis=0)) * _inv_speeds(carm)).max(axis=1).sum())


def estimate_s(carm: CarmModel, frames: Sequence) -> float:
    """Travel plus settling: the time the rig spends moving for this order (capture time not included)."""
    return travel_s(carm, frames) + carm.settle_s * len(frames)


def _nearest(frames: list, w: np.ndarray) -> list:
    X = _matrix(frames) * w
    n = len(frames)
    left = np.ones(n, bool)
    order = [0]
    left[0] = False
    here = X[0]
    for _ in range(n - 1):
        cost = np.abs(X - here).max(axis=1)
        cost[~left] = np.inf
        j = int(np.argmin(cost))
        order.append(j)
        left[j] = False
        here = X[j]
    return [frames[i] for i in order]


def _serpentine(frames: list, shape: tuple[int, ...], samples: int) -> list:
    """Boustrophedon over the stepped axes (grid ``shape``, outermost first): each axis reverses direction whenever
    a slower one steps, so consecutive grid points differ by one step of one axis."""
    def key(f):
        idx = np.unravel_index(f.index // samples, shape) if shape else ()
        out, rank = [], 0
        for v, n in zip(idx, shape, strict=True):
            # An axis runs backwards whenever the path over the slower axes is at an odd position.
            v = n - 1 - int(v) if rank % 2 else int(v)
            out.append(v)
            rank = rank * n + v
        return (*out, f.index % samples)

    return sorted(frames, key=key)


def order_frames(frames: Sequence, carm: CarmModel, order: str, shape: tuple[int, ...] | dict = (),
                 samples: int = 1) -> list:
    """``frames`` (with ``placement``, ``index`` and ``state``) in traversal order for ``order``.

    ``shape``: sizes of the stepped axes (and the number of points, innermost), outermost first, or a dict of them
    per placement (placements with points of their own); ``samples``: visits per grid point (frame index =
    grid point * samples + visit).
    """
    by_placement: dict[int, list] = {}
    for f in sorted(frames, key=lambda f: (f.placement, f.index)):
        by_placement.setdefault(f.placement, []).append(f)
    out = []
    w = _inv_speeds(carm)
    for group in by_placement.values():
        if order == "nearest":
            out.extend(_nearest(group, w))
        elif order == "serpentine":
            out.extend(_serpentine(group, shape[group[0].placement] if isinstance(shape, dict) else shape,
                                   samples))
        elif order == "lexicographic":
            out.extend(group)
        else:
            raise ValueError(f"order {order!r} unknown; allowed: nearest, serpentine, lexicographic")
    return out
