"""Array comparisons for the control step's hot path: the same answers as numpy's, without its wrappers."""

from __future__ import annotations

import math

import numpy as np


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal(a, b)`` for two arrays (without its conversions)."""
    return a.shape == b.shape and bool((a == b).all())


def max_abs(a: np.ndarray) -> float:
    """``float(np.abs(a).max())`` of a small non-empty array (NaN if any entry is NaN), without numpy's reduction."""
    out = -math.inf
    for x in a.ravel().tolist():
        x = abs(x)
        if x != x:
            return x
        if x > out:
            out = x
    if out == -math.inf:
        raise ValueError("max_abs of an empty array")
    return out
