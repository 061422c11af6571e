from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"


@pytest.fixture(scope="session")
def lab():
    from hardware.sim.lab import SimulatedLab

    return SimulatedLab.from_file(FIXTURES / "lab" / "default.yaml")


@pytest.fixture(scope="session")
def cube():
    from calibration.instrument import load_instrument

    return load_instrument(FIXTURES / "objects" / "cube.yaml")


@pytest.fixture(scope="session")
def screw():
    from calibration.instrument import load_instrument

    return load_instrument(FIXTURES / "objects" / "screw.yaml")
