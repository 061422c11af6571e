"""Bundled data files by name: ``--plan cube_sides.yaml`` or ``--object cube`` work from any folder.

The toolkit ships ``fixtures/`` as the package ``xray6d.fixtures`` (plans, labs, boards, C-arm models, instruments,
calibration targets, simulator knobs). A reference is a path first -- a local file wins over a bundled one of the
same name -- and else the name of a bundled file of that kind, with or without ``.yaml``.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

from xray6d.errors import ConfigError

#: kind -> folder of the bundle
KINDS = {"plans": "plans", "labs": "lab", "boards": "boards", "carms": "carm", "objects": "objects",
         "targets": "targets", "knobs": "sim"}


def bundle_root() -> Path:
    """The folder of the bundled data files (the repository's ``fixtures/`` in a checkout)."""
    return Path(str(importlib.resources.files("xray6d.fixtures")))


def bundled(kind: str) -> list[str]:
    """Names of the bundled files of ``kind`` (one of :data:`KINDS`)."""
    folder = bundle_root() / KINDS[kind]
    return sorted(p.name for p in folder.glob("*.yaml")) if folder.is_dir() else []


def resolve(ref: str | Path, kind: str, field: str | None = None) -> Path:
    """The file ``ref`` names: itself where it exists, else the bundled ``kind`` of that name. Raises
    :class:`ConfigError` listing what is bundled."""
    p = Path(ref)
    if p.exists():
        return p
    if p.parent != Path("."):
        raise ConfigError(ref, field or kind, "file not found")  # a path, not a name: nothing bundled to fall back on
    folder = bundle_root() / KINDS[kind]
    for name in (p.name, p.name + ".yaml"):
        if (folder / name).is_file():
            return folder / name
    names = ", ".join(bundled(kind)) or "none"
    raise ConfigError(ref, field or kind, f"no such file, and no bundled {kind[:-1]} of that name; bundled: {names}")
