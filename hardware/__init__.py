"""Devices: C-arm, table, X-ray image delivery and camera interfaces, and their simulated twins (``hardware.sim``)."""
