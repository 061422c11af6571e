"""Exact X-ray path lengths through closed triangle meshes by rasterising signed plane depths.

For a closed, outward-oriented mesh, the length of the ray through pixel centre ``p`` inside the solid is

    L(p) = |d(p)| * sum over triangles covering p of  sign * z_t(p)

where ``z_t(p)`` is the depth (along the central ray) at which the ray meets triangle t's plane and ``sign`` is +1 for
triangles seen from behind (the ray leaves the solid) and -1 for those seen from the front (it enters). This holds for
non-convex and hollow meshes (threads, the screw's cannulation) as long as every pixel centre is covered exactly once
per surface layer. Coverage is therefore decided in exact integer arithmetic:

* projected vertices are snapped to a grid of 2^-17 px relative to an integer reference pixel, as int64;
* edge functions are evaluated exactly in int64 (|coordinates| < 2^28, products < 2^57);
* pixel centres on an edge or vertex are settled by a symbolic perturbation of the centre by (e, e^2), i.e. a
  top-left rule, so neighbouring triangles never both take or both miss a shared centre;
* the sign comes from the snapped 2-D orientation (snapping may flip an edge-on sliver; its sign must follow).

Depths are float64: terms of +-1000 mm cancel to the object's thickness of a few mm. We wrote this by hand because
ray casting (trimesh + Embree) was 20x slower and missed hits at grazing edges.

The simulator renders X-ray path lengths with it, and labeling draws the true silhouette of an instrument with it,
so a label's mask and the rendering agree pixel for pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xray6d.calibration.xray import project

SNAP_BITS = 17
SNAP = 1 << SNAP_BITS


@dataclass(frozen=True)
class Tile:
    """A rectangle of an image: ``data`` (h, w) float64 whose pixel (0, 0) is image pixel (x0, y0)."""

    x0: int
    y0: int
    data: np.ndarray

    def paste_into(self, image: np.ndarray, scale: float = 1.0) -> None:
        """Add ``scale * data`` into ``image`` (H, W) in place."""
        h, w = self.data.shape
        image[self.y0:self.y0 + h, self.x0:self.x0 + w] += scale * self.data


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For counts (n,), return (owner index, rank within owner), both of length counts.sum()."""
    owner = np.repeat(np.arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    rank = np.arange(owner.size) - np.repeat(starts, counts)
    return owner, rank


def _ceil_div(a: np.ndarray, s: int) -> np.ndarray:
    return -((-a) // s)


def rasterise(vertices_src, faces, K, image_size, weight: str = "depth") -> Tile | None:
    """Rasterise a closed mesh seen from the X-ray source.

    Args:
        vertices_src: (V, 3) float64 vertex positions in the ``src`` frame, mm; all must have z > 0.
        faces: (F, 3) int vertex indices, outward-oriented (counter-clockwise seen from outside).
        K: (3, 3) X-ray intrinsics (pixels).
        image_size: (width, height) in pixels.
        weight: ``"depth"`` for the path length in mm, ``"count"`` for the front-minus-back layer count (0 at every
            pixel of a closed mesh; tests use it to catch coverage leaks), ``"front"`` for the number of
            front-facing layers (> 0 exactly where the ray enters the solid: its silhouette, at half the cost).

    Returns:
        The tile of the image covered by the mesh's projected bounding box, or None if it misses the image.
    """
    V = np.asarray(vertices_src, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    K = np.asarray(K, dtype=np.float64)
    width, height = (int(v) for v in image_size)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {V.shape} and {F.shape}")
    if np.any(V[:, 2] <= 1e-6):
        raise ValueError("every vertex must lie in front of the source (z > 0 in the src frame)")
    if weight not in ("depth", "count", "front"):
        raise ValueError(f"unknown weight {weight!r}; allowed: depth, count, front")

    uv = project(K, None, V)
    u_v, v_v = uv[:, 0], uv[:, 1]
    ref_x, ref_y = float(np.round(u_v.mean())), float(np.round(v_v.mean()))
    limit = 2.0 ** (62 - 2 * SNAP_BITS - 2) - 2
    if max(np.abs(u_v - ref_x).max(), np.abs(v_v - ref_y).max()) > limit:
        raise ValueError("mesh projects too large for exact rasterisation (over ~2^10 px from its centre)")
    # Snapped vertex positions, relative to the integer pixel (ref_x, ref_y).
    qx = np.round((u_v - ref_x) * SNAP).astype(np.int64)
    qy = np.round((v_v - ref_y) * SNAP).astype(np.int64)

    # The tile: the mesh's pixel-centre bbox clipped to the image, in pixels relative to ref.
    lo_x = max(int(_ceil_div(qx.min(), SNAP)), -int(ref_x))
    lo_y = max(int(_ceil_div(qy.min(), SNAP)), -int(ref_y))
    hi_x = min(int(qx.max() // SNAP), width - 1 - int(ref_x))
    hi_y = min(int(qy.max() // SNAP), height - 1 - int(ref_y))
    if hi_x < lo_x or hi_y < lo_y:
        return None
    tile_w, tile_h = hi_x - lo_x + 1, hi_y - lo_y + 1

    ax, ay, bx, by, cx, cy = qx[F[:, 0]], qy[F[:, 0]], qx[F[:, 1]], qy[F[:, 1]], qx[F[:, 2]], qy[F[:, 2]]
    area2 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    xmin = np.maximum(_ceil_div(np.minimum(np.minimum(ax, bx), cx), SNAP), lo_x)
    xmax = np.minimum(np.maximum(np.maximum(ax, bx), cx) // SNAP, hi_x)
    ymin = np.maximum(_ceil_div(np.minimum(np.minimum(ay, by), cy), SNAP), lo_y)
    ymax = np.minimum(np.maximum(np.maximum(ay, by), cy) // SNAP, hi_y)
    # Drop triangles whose bbox holds no pixel centre, and snapped-degenerate ones (they cover no perturbed centre).
    # Front-facing triangles (the ray enters the solid there) have negative snapped area; "front" needs no others.
    facing = (area2 < 0) if weight == "front" else (area2 != 0)
    tri = np.flatnonzero(facing & (xmax >= xmin) & (ymax >= ymin))
    if tri.size == 0:
        return Tile(lo_x + int(ref_x), lo_y + int(ref_y), np.zeros((tile_h, tile_w)))
    sign = np.sign(area2[tri]).astype(np.float64)
    neg = sign < 0
    xmin, xmax, ymin, ymax = xmin[tri], xmax[tri], ymin[tri], ymax[tri]
    # Canonical positive orientation: swap b and c where the projected triangle is clockwise.
    ax, ay = ax[tri], ay[tri]
    bx, by, cx, cy = (np.where(neg, cx[tri], bx[tri]), np.where(neg, cy[tri], by[tri]),
                      np.where(neg, bx[tri], cx[tri]), np.where(neg, by[tri], cy[tri]))

    # Edge a->b: E(p) = ex (py - ay) - ey (px - ax) = ex py - ey px + g. A centre exactly on the edge counts as
    # inside when the perturbed centre p + (e, e^2) is: -ey > 0, or ey == 0 and ex > 0. E is an integer, so
    # "E > 0 or (E == 0 and tie)" is "E + tie > 0"; the tie is folded into g.
    edges = []
    for (x0_, y0_), (x1_, y1_) in (((ax, ay), (bx, by)), ((bx, by), (cx, cy)), ((cx, cy), (ax, ay))):
        ex, ey = x1_ - x0_, y1_ - y0_
        edges.append((x0_, y0_, ex, ey, ey * x0_ - ex * y0_ + ((ey < 0) | ((ey == 0) & (ex > 0)))))

    # Candidate pixel centres. Small triangles (most of a fine mesh): every centre of the bbox. Large ones: per row,
    # the x-span from the edges' crossings, widened by a few grid units; it only has to be a superset (float error
    # is ~1e-7 grid units), exactness comes from the integer edge test.
    bw, bh = xmax - xmin + 1, ymax - ymin + 1
    small = bw * bh <= 16
    s_idx = np.flatnonzero(small)
    own, rank = _expand((bw * bh)[s_idx])
    t_small = s_idx[own]
    px_small = xmin[t_small] + rank % bw[t_small]
    py_small = ymin[t_small] + rank // bw[t_small]

    b_idx = np.flatnonzero(~small)
    own, rank = _expand(bh[b_idx])
    t_row = b_idx[own]
    y_row = ymin[t_row] + rank
    Y = (y_row * SNAP).astype(np.float64)
    xl = np.full(Y.shape, np.inf)
    xr = np.full(Y.shape, -np.inf)
    for x0_, y0_, ex, ey, _ in edges:
        e0x, e0y = x0_[t_row].astype(np.float64), y0_[t_row].astype(np.float64)
        dx, dy = ex[t_row].astype(np.float64), ey[t_row].astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            tp = (Y - e0y) / dy
        hit = (tp >= 0) & (tp <= 1)  # false for horizontal edges (tp is inf or nan)
        xc = e0x + tp * dx
        xl = np.where(hit & (xc < xl), xc, xl)
        xr = np.where(hit & (xc > xr), xc, xr)
    has = np.isfinite(xl)
    x_lo = np.maximum(_ceil_div(np.floor(np.where(has, xl, 0) - 16).astype(np.int64), SNAP), xmin[t_row])
    x_hi = np.minimum(np.floor(np.where(has, xr, 0) + 16).astype(np.int64) // SNAP, xmax[t_row])
    own, rank = _expand(np.where(has, np.maximum(x_hi - x_lo + 1, 0), 0))
    t_big = t_row[own]
    px_big = x_lo[own] + rank
    py_big = y_row[own]

    t_idx = np.concatenate([t_small, t_big])
    px = np.concatenate([px_small, px_big])
    py = np.concatenate([py_small, py_big])
    PX, PY = px * SNAP, py * SNAP
    inside = np.ones(px.shape, dtype=bool)
    for _, _, ex, ey, g in edges:
        inside &= ex[t_idx] * PY - ey[t_idx] * PX + g[t_idx] > 0
    t_idx, px, py = t_idx[inside], px[inside], py[inside]
    pix = (py - lo_y) * tile_w + (px - lo_x)
    x0_img, y0_img = lo_x + int(ref_x), lo_y + int(ref_y)

    if weight in ("count", "front"):
        acc = np.bincount(pix, weights=np.abs(sign[t_idx]) if weight == "front" else sign[t_idx],
                          minlength=tile_w * tile_h)
        return Tile(x0_img, y0_img, acc.reshape(tile_h, tile_w))

    # Plane of each triangle in src: n . X = h. Depth along the central ray at pixel (u, v):
    # z = h / (n . d~), d~ = ((u - u0) / fx, (v - v0) / fy, 1), so n . d~ = cA u + cB v + cC.
    Ft = F[tri]
    A3, B3, C3 = V[Ft[:, 0]], V[Ft[:, 1]], V[Ft[:, 2]]
    e1, e2 = B3 - A3, C3 - A3
    nx = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    ny = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    nz = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    h = nx * A3[:, 0] + ny * A3[:, 1] + nz * A3[:, 2]
    fx, fy, u0, v0 = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cA, cB = nx / fx, ny / fy
    cC = nz - cA * u0 - cB * v0
    zlo = np.minimum(np.minimum(A3[:, 2], B3[:, 2]), C3[:, 2])
    zhi = np.maximum(np.maximum(A3[:, 2], B3[:, 2]), C3[:, 2])
    u = (px + ref_x).astype(np.float64)
    v = (py + ref_y).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = h[t_idx] / (cA[t_idx] * u + cB[t_idx] * v + cC[t_idx])
    # The true crossing lies inside the triangle, hence between its vertex depths; clamping tames edge-on planes,
    # where snapping can put a centre a hair outside the real triangle and the plane depth runs away.
    z = np.clip(np.nan_to_num(z, nan=0.0), zlo[t_idx], zhi[t_idx])
    acc = np.bincount(pix, weights=sign[t_idx] * z, minlength=tile_w * tile_h).reshape(tile_h, tile_w)

    gu = (np.arange(tile_w) + x0_img - u0) / fx
    gv = (np.arange(tile_h) + y0_img - v0) / fy
    ray_len = np.sqrt(1.0 + gu[None, :] ** 2 + gv[:, None] ** 2)
    return Tile(x0_img, y0_img, acc * ray_len)


def silhouette(meshes, T_src_from_obj, K, image_size, value: int = 1, out: np.ndarray | None = None) -> np.ndarray:
    """The true silhouette of closed meshes placed by ``T_src_from_obj`` (4, 4, mm): ``value`` at every pixel whose
    centre ray passes through them (path length > 0), into ``out`` (h, w) uint8 (a new zero image if None).

    ``meshes``: objects with ``vertices`` (V, 3) and ``faces`` (F, 3) in ``obj`` (mm); ``K`` (3, 3) X-ray intrinsics;
    ``image_size`` (w, h). Threads and the screw's cannulation show, since it is the exact rasterisation of the solid
    and not a hull.
    """
    w, h = (int(v) for v in image_size)
    if out is None:
        out = np.zeros((h, w), np.uint8)
    T = np.asarray(T_src_from_obj, dtype=np.float64)
    for mesh in meshes:
        V = np.asarray(mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        tile = rasterise(V, mesh.faces, K, (w, h), weight="front")
        if tile is None:
            continue
        th, tw = tile.data.shape
        region = out[tile.y0:tile.y0 + th, tile.x0:tile.x0 + tw]
        region[tile.data > 0.5] = value
    return out
