"""Acquisition plans, grid sampling and ordering, the run loop, and the session on disk (DESIGN §7)."""
