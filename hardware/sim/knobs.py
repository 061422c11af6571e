"""The simulator's noise and error knobs (``fixtures/sim/*.yaml``). Each is a named quantity; 0 turns it off."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from xray6d.config import Strict, load_model, yaml_load


class CarmKnobs(Strict):
    angle_error_deg: float = Field(default=0.05, ge=0)
    encoder_noise_deg: float = Field(default=0.02, ge=0)
    #: Flex (hardware/sim/kinematics.py, source_offset_mm): how far the focal spot moves against the detector, in
    #: the detector's axes (x along columns, y along rows, z along the central ray; mm), per unit of gravity across
    #: each axis relative to the rest pose -- the sag at a 90 deg tilt. The detector, and the camera on it, follow
    #: the C-arm model; only the source moves against them. 0: a rigid C-arm.
    flex_mm: tuple[float, float, float] = Field(default=(0.0, 0.0, 0.0))
    #: a second harmonic of the angles on the lateral offsets (mm): the arm's stiffness is not the same at every angle
    flex_harmonic_mm: float = 0.0


class TableKnobs(Strict):
    position_error_mm: float = Field(default=0.1, ge=0)
    encoder_noise_mm: float = Field(default=0.05, ge=0)


class OpticalKnobs(Strict):
    exposure: float = Field(default=1.0, ge=0)
    ambient: float = Field(default=0.08, ge=0, le=1)
    vignetting: float = Field(default=0.25, ge=0, lt=1)
    blur_sigma_px: float = Field(default=0.6, ge=0)
    noise_sigma: float = Field(default=2.0, ge=0)
    paper_white: float = Field(default=225, ge=0, le=255)
    ink_black: float = Field(default=30, ge=0, le=255)
    table_gray: float = Field(default=70, ge=0, le=255)


class XrayKnobs(Strict):
    photons_per_pixel: float = Field(default=20000, gt=0)
    quantum_noise: float = Field(default=1.0, ge=0)
    electronic_noise: float = Field(default=1.5, ge=0)
    blur_sigma_px: float = Field(default=0.5, ge=0)
    white_level: float = Field(default=3600, gt=0, le=4095)
    counts_per_attenuation: float = Field(default=700, gt=0)
    table_attenuation: float = Field(default=0.05, ge=0)


class CbctKnobs(Strict):
    """The C-arm's cone-beam CT of a calibration dome: a cubic volume centred on the isocentre."""

    voxel_mm: float = Field(default=0.5, gt=0.05, le=2.0)
    volume_mm: float = Field(default=128.0, gt=10, le=512)
    blur_sigma_mm: float = Field(default=0.4, ge=0)
    noise_hu: float = Field(default=20.0, ge=0)


class BoardKnobs(Strict):
    """The printed board as it lies in the lab (``hardware/sim/board.py``)."""

    print_scale: float = Field(default=1.0, gt=0.9, lt=1.1, description="physical mm per nominal mm of the print "
                               "(along the board's x, and y unless print_scale_y says otherwise)")
    print_scale_y: float | None = Field(default=None, gt=0.9, lt=1.1, description="the same along the board's y, "
                                        "where a printer stretches one axis more than the other; None: print_scale")
    flatness_mm: float = Field(default=0.0, ge=0, le=5, description="largest height of the board's bulge, mm")
    flatness_wavelength_mm: float = Field(default=400.0, gt=10, description="length scale of the bulge")
    flatness_seed: int = 0


class SimKnobs(Strict):
    carm: CarmKnobs = CarmKnobs()
    table: TableKnobs = TableKnobs()
    optical: OpticalKnobs = OpticalKnobs()
    xray: XrayKnobs = XrayKnobs()
    cbct: CbctKnobs = CbctKnobs()
    board: BoardKnobs = BoardKnobs()

    def noiseless(self) -> "SimKnobs":
        """The same knobs with every noise and error source set to zero (blur included; a flat board printed to
        scale)."""
        return SimKnobs(
            carm=CarmKnobs(angle_error_deg=0, encoder_noise_deg=0),
            table=TableKnobs(position_error_mm=0, encoder_noise_mm=0),
            optical=self.optical.model_copy(update={"blur_sigma_px": 0, "noise_sigma": 0, "vignetting": 0}),
            xray=self.xray.model_copy(update={"quantum_noise": 0, "electronic_noise": 0, "blur_sigma_px": 0}),
            cbct=self.cbct.model_copy(update={"blur_sigma_mm": 0, "noise_hu": 0}),
            board=BoardKnobs(),
        )


def load_knobs(path: str | Path) -> SimKnobs:
    return load_model(SimKnobs, path)


def noiseless_plan(name: str, folder: str | Path) -> Path:
    """A copy of the bundled plan ``name`` whose lab (a copy of the default lab, its board at the designed size)
    names knobs with every noise source at zero; written under ``folder``, returns the plan's path. For measuring
    what the toolkit's methods give when the lab itself adds no error."""
    from xray6d.resources import bundle_root

    return plan_with_knobs(name, folder, load_knobs(bundle_root() / "sim" / "default.yaml").noiseless())


def plan_with_knobs(name: str, folder: str | Path, knobs: "SimKnobs") -> Path:
    """A copy of the bundled plan ``name`` whose lab (a copy of the default lab) names ``knobs``; written under
    ``folder``, returns the plan's path. For a lab unlike the bundled one (another print, more noise)."""
    import yaml

    from xray6d.resources import bundle_root

    root, folder = bundle_root(), Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "knobs.yaml").write_text(yaml.safe_dump(knobs.model_dump()))
    lab = yaml_load((root / "lab" / "default.yaml").read_text())
    lab["carm"] = str(root / "carm" / "generic_ceiling.yaml")
    lab["board"] = str(root / "boards" / "charuco_11x9_25mm.yaml")
    lab["knobs"] = str(folder / "knobs.yaml")
    (folder / "lab.yaml").write_text(yaml.safe_dump(lab))
    plan = yaml_load((root / "plans" / f"{name}.yaml").read_text())
    plan["lab"] = str(folder / "lab.yaml")
    plan["object"] = str((root / "plans" / plan["object"]).resolve())
    (folder / f"{name}.yaml").write_text(yaml.safe_dump(plan))
    return folder / f"{name}.yaml"
