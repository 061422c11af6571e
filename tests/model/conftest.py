from pathlib import Path

import pytest

from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset

ROOT = Path(__file__).resolve().parents[2]

# Small frames with the cube near the source: about 60 px across at 160x128, strong perspective, so that PnP
# depth is well conditioned and an overfit model can reach sub-millimetre ADD.
OVERFIT_GEO = SimGeometry(image_size=(160, 128), sid_mm=(950, 1050), fov_mm=(480, 520), depth_mm=(200, 230),
                          margin=0.05)
TINY_GEO = SimGeometry(image_size=(96, 80), sid_mm=(950, 1050), fov_mm=(480, 520), depth_mm=(220, 260),
                       margin=0.05)


@pytest.fixture(scope="session")
def overfit_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("overfit") / "cube"
    return make_sim_dataset(out, [ROOT / "fixtures/objects/cube.yaml"], 8, OVERFIT_GEO, seed=1, val_fraction=0,
                            dicom=True)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "cube"
    return make_sim_dataset(out, [ROOT / "fixtures/objects/cube.yaml"], 6, TINY_GEO, seed=2, val_fraction=0.34,
                            dicom=True)
