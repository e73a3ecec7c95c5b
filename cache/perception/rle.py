"""Run-length encoding of binary masks (row-major; counts alternate, starting with a run of
False that may be empty). A 64x48 floor mask takes a few dozen integers instead of 3,072."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def encode(mask: np.ndarray) -> list[int]:
    """RLE counts of a 2-D boolean mask, row-major; sum(counts) == mask.size."""
    flat = np.asarray(mask, dtype=bool).reshape(-1)
    if flat.size == 0:
        return []
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(edges).tolist()
    return ([0] + runs) if flat[0] else runs


def decode(counts: Sequence[int], height: int, width: int) -> np.ndarray:
    """The (height, width) boolean mask of ``counts``; ValueError if they do not add up."""
    c = np.asarray(counts, dtype=np.int64)
    if (c < 0).any() or int(c.sum()) != height * width:
        raise ValueError(f"RLE counts add up to {int(c.sum())}, expected {height}x{width}"
                         f"={height * width}")
    values = np.zeros(len(c), dtype=bool)
    values[1::2] = True
    return np.repeat(values, c).reshape(height, width)
