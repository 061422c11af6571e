"""xray6d: automated 6-DoF pose labeling for C-arm X-ray, and the YOLOv5-6D pose model trained on it.

Every package is imported under this name (``xray6d.calibration``, ``xray6d.dataset``, ``xray6d.hardware``,
``xray6d.acquire``, ``xray6d.labeling``, ``xray6d.model``, ``xray6d.fixtures``), so that no generic top-level name
collides with another distribution's or a user's own ``model.py``. In the repository the packages stay the top-level
folders the design names (docs/design.md §1); ``pyproject.toml`` maps them under this one.
"""

__version__ = "0.1.0"
