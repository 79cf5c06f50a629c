"""Array comparisons for the control step's hot path: the same answers as numpy's, without its wrappers."""

from __future__ import annotations

import numpy as np


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal(a, b)`` for two arrays (without its conversions)."""
    return a.shape == b.shape and bool((a == b).all())
