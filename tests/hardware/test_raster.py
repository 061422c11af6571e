"""The X-ray rasteriser against ground truth: exact coverage, a float64 ray/triangle reference, analytic lengths."""

import numpy as np
import pytest

from xray6d.calibration.rotations import euler_to_matrix, rotation_about
from xray6d.calibration.xray import XrayProjection
from xray6d.calibration.raster import rasterise

XRAY = XrayProjection(1100.0, (0.25, 0.25), (480.0, 371.0), (960, 742))


def ray_reference(V, F, d):
    """Length inside a closed mesh of the ray t*d from the origin: Moller-Trumbore in float64, signed by facing."""
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = B - A, C - A
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = -A
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
    hit = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    facing = np.sign(np.cross(e1, e2) @ d)
    return float(np.sum(facing[hit] * t[hit]) * np.linalg.norm(d))


def test_layer_count_is_zero_everywhere_over_many_poses(cube, screw):
    """Front-minus-back coverage must vanish at every pixel: any leak in the tie rule shows up here."""
    rng = np.random.default_rng(0)
    K = XRAY.K
    meshes = [cube.parts[0].mesh, cube.parts[1].mesh, screw.parts[0].mesh]
    worst = 0.0
    for trial in range(300):
        mesh = meshes[trial % 3]
        R = euler_to_matrix(rng.uniform(-np.pi, np.pi, 3))
        if trial % 4 == 0:  # axis-aligned poses put whole edges on pixel rows and columns
            R = rotation_about("z", np.pi / 2 * rng.integers(4))
        V = mesh.vertices @ R.T + [rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(600, 800)]
        if trial % 2 == 0:
            # Move a vertex's projection exactly onto a pixel centre (the hardest tie), keeping its depth.
            uv = XRAY.project(V)
            k = rng.integers(len(V))
            target = np.round(uv[k])
            V = V + (np.append((target - uv[k]) / K[0, 0] * V[k, 2], 0.0))
        tile = rasterise(V, mesh.faces, K, XRAY.image_size, weight="count")
        worst = max(worst, float(np.abs(tile.data).max()))
    assert worst == 0.0


@pytest.mark.parametrize("name", ["cube", "screw"])
def test_matches_float64_ray_triangle_reference(name, cube, screw):
    mesh = (cube if name == "cube" else screw).parts[0].mesh
    rng = np.random.default_rng(1)
    Kinv = np.linalg.inv(XRAY.K)
    for _ in range(3):
        R = euler_to_matrix(rng.uniform(-np.pi, np.pi, 3))
        V = mesh.vertices @ R.T + [rng.uniform(-15, 15), rng.uniform(-15, 15), 700.0]
        tile = rasterise(V, mesh.faces, XRAY.K, XRAY.image_size)
        ys, xs = np.nonzero(tile.data > 0)
        for i in rng.choice(len(xs), 60, replace=False):
            d = Kinv @ [xs[i] + tile.x0, ys[i] + tile.y0, 1.0]
            assert abs(tile.data[ys[i], xs[i]] - ray_reference(V, mesh.faces, d)) < 1e-5


@pytest.mark.parametrize("theta_deg", [0.0, 17.0, 38.0])
def test_central_ray_through_cube_has_analytic_length(cube, theta_deg):
    """A 30 mm cube turned by theta about y, centred on the central ray: the ray crosses 30 / cos(theta) mm."""
    R = rotation_about("y", np.radians(theta_deg))
    V = cube.parts[0].mesh.vertices @ R.T + [0.0, 0.0, 720.0]
    tile = rasterise(V, cube.parts[0].mesh.faces, XRAY.K, XRAY.image_size)
    u0, v0 = (int(c) for c in XRAY.principal_point_px)
    L = tile.data[v0 - tile.y0, u0 - tile.x0]
    expected = 30.0 / np.cos(np.radians(theta_deg))
    assert abs(L - expected) / expected < 1e-3
    assert abs(L - expected) < 1e-9  # in fact exact


def test_bad_input_is_refused(cube):
    mesh = cube.parts[0].mesh
    with pytest.raises(ValueError, match="in front of the source"):
        rasterise(mesh.vertices, mesh.faces, XRAY.K, XRAY.image_size)
    with pytest.raises(ValueError, match="allowed: depth, count"):
        rasterise(mesh.vertices + [0, 0, 700], mesh.faces, XRAY.K, XRAY.image_size, weight="area")
    assert rasterise(mesh.vertices + [5000, 0, 700], mesh.faces, XRAY.K, XRAY.image_size) is None
