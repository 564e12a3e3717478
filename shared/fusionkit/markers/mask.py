"""Masks for the IR image, as in traditional motion capture (paper, "Marker Tracking"): manual
regions from the configuration and an automatic mask learned from stray reflections.

The automatic mask is learned while no marker is meant to be in view (a command of the
marker-extract service): every frame's thresholded image (the same amplification and threshold
as the extraction, :func:`fusionkit.markers.extract.amplified_binary`) is added up; a pixel
bright in at least ``min_share`` of the frames is masked, grown by ``grow_px`` pixels (a
reflection wanders a little with noise and with the people's light). Masked pixels are cleared
from the binary image before the connected components, so a masked reflection is never a blob.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fusionkit.markers.extract import ExtractParams, amplified_binary

__all__ = ["MaskRegion", "MaskLearner", "keep_image"]


@dataclass(frozen=True)
class MaskRegion:
    """A manual mask rectangle: pixels x0 <= u < x1, y0 <= v < y1."""

    x0: int
    y0: int
    x1: int
    y1: int

    def __post_init__(self) -> None:
        if not (0 <= self.x0 < self.x1 and 0 <= self.y0 < self.y1):
            raise ValueError(f"mask region: need 0 <= x0 < x1 and 0 <= y0 < y1, got {self}")


def keep_image(
    shape: tuple[int, int],
    regions: tuple[MaskRegion, ...] = (),
    learned: np.ndarray | None = None,
) -> np.ndarray | None:
    """The ``keep`` image of :func:`fusionkit.markers.extract.extract_blobs`: uint8 (H, W),
    255 where blobs may be, 0 where masked; None when nothing is masked."""
    if not regions and (learned is None or not learned.any()):
        return None
    keep = np.full(shape, 255, np.uint8)
    for r in regions:
        keep[r.y0 : r.y1, r.x0 : r.x1] = 0
    if learned is not None:
        if learned.shape != shape:
            raise ValueError(f"learned mask: shape {learned.shape}, expected {shape}")
        keep[learned] = 0
    return keep


class MaskLearner:
    """Adds up the bright pixels of frames without markers; :meth:`mask` gives the result."""

    def __init__(self, shape: tuple[int, int], params: ExtractParams | None = None):
        self.params = params or ExtractParams()
        self.hits = np.zeros(shape, np.uint32)
        self.frames = 0

    def add(self, ir: np.ndarray) -> None:
        """One IR frame (H, W) uint16."""
        if ir.shape != self.hits.shape:
            raise ValueError(f"ir: shape {ir.shape}, expected {self.hits.shape}")
        self.hits += amplified_binary(ir, self.params) > 0
        self.frames += 1

    def mask(self, min_share: float = 0.2, grow_px: int = 2) -> np.ndarray:
        """(H, W) bool: pixels bright in at least ``min_share`` of the frames, grown."""
        if self.frames == 0:
            return np.zeros(self.hits.shape, bool)
        bright = (self.hits >= max(1, int(np.ceil(min_share * self.frames)))).astype(np.uint8)
        if grow_px <= 0:
            return bright.astype(bool)
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1, 2 * grow_px + 1))
        return np.asarray(cv2.dilate(bright, k)).astype(bool)
