"""Typed errors shared by every package. The CLIs map :class:`Xray6dError` to exit code 2."""

from __future__ import annotations

from pathlib import Path


class Xray6dError(Exception):
    """Base of every error the toolkit raises on bad input or a failed device."""


class ConfigError(Xray6dError, ValueError):
    """A data file (YAML fixture, plan, calibration) is malformed.

    The message always names the file and the field, and where it helps the offending value and what is allowed.
    """

    def __init__(self, path: str | Path | None, field: str, message: str):
        self.path = None if path is None else str(path)
        self.field = field
        self.detail = message
        where = f"{self.path}: " if self.path else ""
        super().__init__(f"{where}{field}: {message}")


class MeshError(ConfigError):
    """A mesh file cannot serve as an instrument model (unreadable, open, wrongly scaled)."""


class DicomGeometryError(Xray6dError, ValueError):
    """A DICOM file lacks the geometry needed to build its projection model.

    ``tag`` is the DICOM keyword with its (group,element); the message says how to supply the value.
    """

    def __init__(self, path: str | Path | None, tag: str, message: str):
        self.path = None if path is None else str(path)
        self.tag = tag
        where = f"{self.path}: " if self.path else ""
        super().__init__(f"{where}{tag}: {message}")


class FrameMismatchError(Xray6dError, ValueError):
    """Two transforms were composed whose frame names do not chain (``T_a_from_b @ T_c_from_d`` with b != c)."""
