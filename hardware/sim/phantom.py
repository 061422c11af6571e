"""A procedural lumbar-spine phantom for the screw test protocol: a soft-tissue slab with five vertebrae.

Each vertebra is a cortical-bone shell around a cancellous core (the vertebral body), with two pedicles and a
spinous process. Parts are closed meshes with effective attenuations (each inclusion over what it displaces), in a
``phantom`` frame: origin at the centre of the slab's top face, x lateral, y along the spine, z up. The phantom is
seen by the X-ray renderer only: the optical camera keeps its view of the board.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import trimesh

from xray6d.hardware.sim.xray import Body

MU_SOFT_TISSUE = 0.0217  # 1/mm at 60 keV (ICRU soft tissue, NIST XCOM)
MU_CORTICAL = 0.0604
MU_CANCELLOUS = 0.0300


def _cylinder(radius, height, centre, axis=(0, 0, 1), sections=48) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    axis = np.asarray(axis, float)
    if not np.allclose(axis, [0, 0, 1]):
        m.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], axis))
    m.apply_translation(centre)
    return m


@lru_cache(maxsize=4)
def spine_phantom(seed: int = 0, slab_mm: tuple[float, float, float] = (260.0, 300.0, 70.0)) -> tuple[Body, ...]:
    """The phantom's bodies in the ``phantom`` frame (mm). Vertebra sizes vary slightly with ``seed``."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = slab_mm
    slab = trimesh.creation.box(extents=slab_mm)
    slab.apply_translation([0, 0, -sz / 2])
    bodies = [Body(slab.vertices.copy(), slab.faces.copy(), MU_SOFT_TISSUE)]
    pitch = 40.0
    z_body = -sz + 22.0
    for i in range(5):
        y = (i - 2) * pitch
        r = 20.0 + rng.uniform(-1.5, 1.5)
        hgt = 26.0 + rng.uniform(-1.5, 1.5)
        shell = _cylinder(r, hgt, [0, y, z_body])
        core = _cylinder(r - 2.0, hgt - 4.0, [0, y, z_body])
        bodies.append(Body(shell.vertices, shell.faces, MU_CORTICAL - MU_SOFT_TISSUE))
        bodies.append(Body(core.vertices, core.faces, MU_CANCELLOUS - MU_CORTICAL))
        for side in (-1, 1):
            ped = _cylinder(5.0, 22.0, [side * 11.0, y, z_body + hgt / 2 + 12.5], axis=(side * 0.35, 0, 1), sections=24)
            bodies.append(Body(ped.vertices, ped.faces, MU_CORTICAL - MU_SOFT_TISSUE))
        spinous = trimesh.creation.box(extents=(6.0, 14.0, 20.0))
        spinous.apply_translation([0, y + 4.0, z_body + hgt / 2 + 13.0])
        bodies.append(Body(spinous.vertices, spinous.faces, MU_CORTICAL - MU_SOFT_TISSUE))
    for b in bodies:
        b.vertices.setflags(write=False)
    return tuple(bodies)
