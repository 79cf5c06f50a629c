"""Held-out data by blocks of time.

Rows are in time order; neighbouring rows share state (motion direction, the backlash
play, drift), so holding out random rows would leak. The usable rows are cut into
``n_blocks`` consecutive blocks of equal size and every ``every``-th block (from block
``first``) is held out: the held-out data is spread over the whole run (a drift is
interpolated, not extrapolated) but each held-out stretch is contiguous.
Predictions always run over the whole sequence (a row's backlash state and direction
depend on every row before it); the split only chooses which rows a loss counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError


@dataclass(frozen=True)
class Split:
    """Row indices of the training and held-out rows, and the blocks (first row, last row, held out?)."""

    train: np.ndarray
    held_out: np.ndarray
    blocks: tuple[tuple[int, int, bool], ...]

    def block_rows(self, held_out: bool | None = None) -> list[np.ndarray]:
        """The usable rows of each block in time order (``held_out`` True/False: only those blocks)."""
        rows = np.sort(np.concatenate([self.train, self.held_out]))
        return [rows[(rows >= a) & (rows <= b)] for a, b, h in self.blocks if held_out is None or h == held_out]

    def describe(self, t_s: np.ndarray) -> list[dict]:
        return [
            {"t_start_s": float(t_s[a]), "t_end_s": float(t_s[b]), "held_out": h} for a, b, h in self.blocks
        ]


def time_blocks(usable: np.ndarray, n_blocks: int = 12, every: int = 4, first: int = 1) -> Split:
    """Split the usable rows (boolean mask or indices, time order) into training and held-out blocks."""
    idx = np.flatnonzero(usable) if np.asarray(usable).dtype == bool else np.asarray(usable)
    if idx.size < n_blocks:
        raise DataError(f"{idx.size} usable rows cannot be cut into {n_blocks} time blocks")
    parts = np.array_split(idx, n_blocks)
    train, held, blocks = [], [], []
    for b, part in enumerate(parts):
        h = b >= first and (b - first) % every == 0
        (held if h else train).append(part)
        blocks.append((int(part[0]), int(part[-1]), bool(h)))
    return Split(np.concatenate(train), np.concatenate(held), tuple(blocks))
