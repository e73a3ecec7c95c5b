"""Counter-based, order-independent randomness for the simulated backend.

Every random draw is a pure function of the names of what it is about (scan, viewpoint, view,
object, label, purpose) and the seed: ``uniform(seed, "miss", scan, vp, view, obj)``. Nothing
depends on the order work is done in, on how a scan is split across workers, or on which other
labels are in the vocabulary, so a resumed or a grown cache equals one computed in one go.
Vectorised over numpy uint64 keys (splitmix64 finaliser).
"""

from __future__ import annotations

import hashlib

import numpy as np

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def key(*parts: object) -> np.uint64:
    """A 64-bit key from the canonical text of ``parts``."""
    h = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    return np.uint64(int.from_bytes(h[:8], "little"))


def keys(prefix: np.uint64, items: list[str] | tuple[str, ...]) -> np.ndarray:
    """One key per item, each combined with ``prefix`` (vectorised per call site)."""
    return mix(np.full(len(items), prefix, dtype=np.uint64),
               np.array([key(i) for i in items], dtype=np.uint64))


def _splitmix(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = x + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def mix(*arrays: np.ndarray | np.uint64 | int) -> np.ndarray:
    """Combine broadcastable uint64 key arrays into one key array."""
    out: np.ndarray | None = None
    for a in arrays:
        arr = np.asarray(a, dtype=np.uint64)
        out = _splitmix(arr) if out is None else _splitmix(out ^ _splitmix(arr))
    assert out is not None
    return out


def uniform(k: np.ndarray) -> np.ndarray:
    """U[0, 1) from keys (53 bits)."""
    return (np.asarray(k, dtype=np.uint64) >> np.uint64(11)).astype(np.float64) * (2.0 ** -53)


def normal(k: np.ndarray) -> np.ndarray:
    """N(0, 1) from keys (Box-Muller over two derived uniforms)."""
    u1 = uniform(mix(k, 1))
    u2 = uniform(mix(k, 2))
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)
