"""The one train/val split of the toolkit: seeded, exact counts, the paper's 70/30 by default."""

from __future__ import annotations

import numpy as np


def split_frames(frames: list[str], seed: int = 0, val_fraction: float = 0.3) -> dict[str, list[str]]:
    """``{"train": [...], "val": [...]}`` (sorted ids): ``round(val_fraction * n)`` frames drawn for val by a
    permutation seeded with ``seed`` over the sorted ids, so the split depends on the set of frames and the seed
    alone. ``val`` is left out when it would be empty."""
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    ids = sorted(frames)
    order = np.random.default_rng(seed).permutation(len(ids))
    n_val = int(round(val_fraction * len(ids)))
    out = {"train": sorted(ids[i] for i in order[n_val:])}
    if n_val:
        out["val"] = sorted(ids[i] for i in order[:n_val])
    return out
