"""Fault injection for ``carm-sim serve --faults faults.yaml`` (the format is in docs/protocol.md).

Rates are probabilities per command line (for the link faults) and per exposure (for the C-STORE faults), drawn from
seeded generators (one for the link, one for C-STORE) so that a test run is repeatable. Lines of the ``SIM:``
namespace (scene control and ground truth, which no real device has) are never faulted.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
from pydantic import Field, field_validator

from xray6d.config import Strict, load_model

_P = Field(default=0.0, ge=0.0, le=1.0)

#: Link fault kinds, in the order they are drawn.
LINK_FAULTS = ("disconnect", "timeout", "stall", "garbled", "error")


class FaultRates(Strict):
    disconnect: float = _P  # the connection is closed before the command is carried out
    timeout: float = _P  # the command is carried out, no reply is ever sent
    stall: float = _P  # the command is carried out, the reply comes stall_s late
    garbled: float = _P  # the command is carried out, the reply is corrupted on the wire
    error: float = _P  # the command is not carried out, the reply is -240 (transient hardware error)
    cstore_lost: float = _P  # the exposure's image is never sent
    cstore_duplicate: float = _P  # the exposure's image is sent twice


class FaultSpec(Strict):
    seed: int = 0
    stall_s: float = Field(default=2.0, ge=0.0)
    rates: FaultRates = FaultRates()
    #: Commands the link faults hit, as headers with their ``?`` (``XRAY:EXP?``); None: every command.
    only: list[str] | None = None

    @field_validator("only")
    @classmethod
    def _upper(cls, v: list[str] | None) -> list[str] | None:
        return None if v is None else [h.strip().upper() for h in v]


def load_faults(path: str | Path) -> FaultSpec:
    return load_model(FaultSpec, path)


class FaultInjector:
    """Draws the faults; thread-safe. ``counts`` says how many of each kind were injected."""

    def __init__(self, spec: FaultSpec | None = None):
        self.spec = spec or FaultSpec()
        # Link faults are drawn per line, and how many lines a frame takes depends on timing (status polls); the
        # C-STORE faults have their own generator so that their sequence depends only on the exposures.
        link_seed, cstore_seed = np.random.SeedSequence(self.spec.seed).spawn(2)
        self._rng = np.random.default_rng(link_seed)
        self._cstore_rng = np.random.default_rng(cstore_seed)
        self._lock = threading.Lock()
        self.counts = {k: 0 for k in (*LINK_FAULTS, "cstore_lost", "cstore_duplicate")}

    def link_fault(self, header: str) -> str | None:
        """The fault for one command line (``header`` upper case, with its ``?`` for a query), or None."""
        if header.startswith("SIM:") or (self.spec.only is not None and header not in self.spec.only):
            return None
        r = self.spec.rates
        if not any(getattr(r, k) for k in LINK_FAULTS):
            return None
        with self._lock:
            u = self._rng.random()
            acc = 0.0
            for kind in LINK_FAULTS:
                acc += getattr(r, kind)
                if u < acc:
                    self.counts[kind] += 1
                    return kind
        return None

    def cstore_copies(self) -> int:
        """How many times to send this exposure's image: 0 (lost), 1, or 2 (duplicated)."""
        r = self.spec.rates
        with self._lock:
            u = self._cstore_rng.random()
            if u < r.cstore_lost:
                self.counts["cstore_lost"] += 1
                return 0
            if u < r.cstore_lost + r.cstore_duplicate:
                self.counts["cstore_duplicate"] += 1
                return 2
        return 1

    def garble(self, reply: bytes) -> bytes:
        """Line noise: a few bytes of the reply replaced by non-ASCII, the terminator kept (as a UART would)."""
        with self._lock:
            b = bytearray(reply)
            # A block is hit in its header, where the damage is detectable (its payload has no checksum of its own).
            span = min(len(b) - 1, 12) if b[:1] == b"#" else len(b) - 1
            for i in self._rng.integers(0, max(span, 1), size=2):
                b[int(i)] = int(self._rng.integers(0x80, 0x100))
            return bytes(b)
