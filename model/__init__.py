"""The bundled YOLOv5-6D pose network: training, evaluation, inference and export (DESIGN §9)."""
