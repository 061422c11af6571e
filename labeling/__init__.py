"""Frame-by-frame pose recovery, projection into X-ray frames, masks, quality gates and dataset export (DESIGN §8)."""
