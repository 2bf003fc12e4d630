"""What every region-proposal method produces (SPEC §4): instance proposals."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


@dataclass
class Proposal:
    """One image region that may show one of the known objects.

    Attributes:
        mask: (H, W) bool, the region's pixels.
        box: ``(x, y, w, h)`` of the mask (px).
        score: how strongly the region stands out as an object (higher is better; comparable
            between proposals of one image and one method).
        candidates: ``(obj_id, score)`` pairs, best first: the objects the region may show.
        source: which method made it (``classical``, ``cnn``).
    """

    mask: np.ndarray
    box: tuple[float, float, float, float]
    score: float
    candidates: list[tuple[int, float]] = field(default_factory=list)
    source: str = "classical"

    @property
    def obj_ids(self) -> list[int]:
        return [o for o, _ in self.candidates]


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    """``(x, y, w, h)`` of a mask's pixels (pixel (i, j) spans [i, i + 1)); None when empty."""
    cols = np.flatnonzero(mask.any(axis=0))  # two projections: ~20x faster than np.nonzero
    if len(cols) == 0:
        return None
    rows = np.flatnonzero(mask.any(axis=1))
    x0, y0 = float(cols[0]), float(rows[0])
    return (x0, y0, float(cols[-1]) + 1.0 - x0, float(rows[-1]) + 1.0 - y0)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) masks (0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def covering_proposal(proposals: Sequence[Proposal], mask: np.ndarray, min_iou: float = 0.5) -> Proposal | None:
    """The proposal whose mask overlaps ``mask`` (H, W) most, if by mask IoU >= ``min_iou``
    (the first of equals); None when none does."""
    ious = [mask_iou(p.mask, mask) for p in proposals]
    if not ious or max(ious) < min_iou:
        return None
    return proposals[int(np.argmax(ious))]
