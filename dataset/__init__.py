"""The labeled-dataset format (DESIGN §8): label lines, the writer and the validating reader, BOP and LINEMOD
exports, train/val/test splits, de-identification and the 8-bit images. ``labeling``, ``model`` and the simulator's
oracle all read and write datasets through it; it imports only :mod:`xray6d.calibration`."""
