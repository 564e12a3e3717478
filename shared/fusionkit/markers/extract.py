"""Blobs in the Kinect v2 IR image (paper, "Marker Tracking"): amplification and threshold,
connected components with area and circularity limits, intensity-weighted sub-pixel centroids.

The IR image is 512 x 424 uint16 with 13 bits of range (0..8191). Retro-reflective markers
saturate it; the room stays dim. Steps (:func:`extract_blobs`):

1. amplify: ``a = min(255, ir * gain * 255 / 8191)`` as 8 bits (``cv2.convertScaleAbs``);
2. threshold ``a >= threshold`` (``cv2.threshold``), then clear the masked pixels
   (:mod:`fusionkit.markers.mask`);
3. connected components, 8-connected, with their stats (``cv2.connectedComponentsWithStats``);
   keep ``min_area_px <= area <= max_area_px``;
4. circularity from the component's second moments: ``sqrt(l_min / l_max)`` of its pixel
   coordinates' covariance (1 for a disc, about 0.5 for two touching discs); blobs of at most
   ``round_below_px`` pixels are too small to tell and count as round;
5. sub-pixel centre: the IR-weighted mean of the component grown by three pixels (the blob's
   graded edge below the threshold counts too), weights ``max(ir - floor, 0)`` with ``floor``
   the darkest pixel of the grown component (the local background).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["IR_FULL_SCALE", "ExtractParams", "Blobs", "extract_blobs", "amplified_binary"]

#: The largest IR value (13 bits).
IR_FULL_SCALE = 8191


@dataclass(frozen=True)
class ExtractParams:
    """gain: amplification of the IR image before the 8-bit threshold; threshold: 0..255 on
    the amplified image (128 at gain 1: half the IR range). Areas in pixels."""

    gain: float = 1.0
    threshold: int = 128
    min_area_px: int = 1
    max_area_px: int = 1500
    min_circularity: float = 0.45
    round_below_px: int = 6
    max_blobs: int = 64

    def __post_init__(self) -> None:
        if not self.gain > 0:
            raise ValueError(f"gain: must be positive, got {self.gain}")
        if not 1 <= self.threshold <= 255:
            raise ValueError(f"threshold: must be 1..255, got {self.threshold}")
        if not 1 <= self.min_area_px <= self.max_area_px:
            raise ValueError("min_area_px / max_area_px: need 1 <= min <= max")
        if not 0.0 <= self.min_circularity <= 1.0:
            raise ValueError(f"min_circularity: must be 0..1, got {self.min_circularity}")


@dataclass(frozen=True)
class Blobs:
    """B blobs of one IR image. uv: (B, 2) sub-pixel centre (px); area: (B,) pixels over the
    threshold; box: (B, 4) x, y, w, h of the component; circularity: (B,) 0..1; peak: (B,)
    largest IR value; border_px: (B,) distance of the centre to the nearest image border.
    rejected: how many components each limit refused (``area``, ``circularity``, ``count``).
    """

    uv: np.ndarray
    area: np.ndarray
    box: np.ndarray
    circularity: np.ndarray
    peak: np.ndarray
    border_px: np.ndarray
    rejected: dict[str, int]

    def __len__(self) -> int:
        return len(self.uv)

    @property
    def radius_px(self) -> np.ndarray:
        """(B,) the radius of a disc of the blob's area (px)."""
        return np.sqrt(self.area / np.pi)


def amplified_binary(ir: np.ndarray, params: ExtractParams, keep: np.ndarray | None = None):
    """Steps 1-2: the thresholded 8-bit image (255 = bright); ``keep``: uint8 (H, W), 0 where
    masked (the binary is cleared there), or None."""
    amp = cv2.convertScaleAbs(ir, alpha=params.gain * 255.0 / IR_FULL_SCALE)
    _, binary = cv2.threshold(amp, params.threshold - 1, 255, cv2.THRESH_BINARY)
    if keep is not None:
        binary = cv2.bitwise_and(binary, keep)
    return binary


#: How far beyond the component its centroid window reaches (px): the blob's graded edge.
_GROW_PX = 3
_GROW_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * _GROW_PX + 1, 2 * _GROW_PX + 1))


def _per_label(labels: np.ndarray, values: list[np.ndarray], pix: np.ndarray, n: int):
    """Sums over each label's pixels ``pix`` (flat indices) of each array in ``values``."""
    lab = labels.reshape(-1)[pix]
    return [np.bincount(lab, v, minlength=n) for v in values]


def extract_blobs(
    ir: np.ndarray, params: ExtractParams | None = None, keep: np.ndarray | None = None
) -> Blobs:
    """The blobs of one IR image (H, W) uint16; ``keep``: the mask (uint8, 0 = masked).

    Vectorised over the components: moments and weighted sums by ``np.bincount`` over the
    bright pixels only (a frame has a few hundred of them)."""
    params = params or ExtractParams()
    if ir.ndim != 2 or ir.dtype != np.uint16:
        raise ValueError(f"ir: expected a 2-D uint16 image, got {ir.dtype} {ir.shape}")
    H, W = ir.shape
    binary = amplified_binary(ir, params, keep)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    if n <= 1:
        return _empty()
    area = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
    flat_ir = ir.reshape(-1)
    # second moments of each component's pixel coordinates -> circularity sqrt(l_min / l_max)
    pix = np.flatnonzero(binary)
    ys, xs = np.divmod(pix, W)
    xs, ys = xs.astype(np.float64), ys.astype(np.float64)
    sx, sy, sxx, syy, sxy = _per_label(labels, [xs, ys, xs * xs, ys * ys, xs * ys], pix, n)
    a = np.maximum(area, 1.0)
    mx, my = sx / a, sy / a
    cxx, cyy, cxy = sxx / a - mx * mx, syy / a - my * my, sxy / a - mx * my
    half_tr = 0.5 * (cxx + cyy)
    root = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy * cxy, 0.0))
    lam_hi, lam_lo = half_tr + root, np.maximum(half_tr - root, 0.0)
    circ = np.where(lam_hi > 0, np.sqrt(lam_lo / np.maximum(lam_hi, 1e-12)), 1.0)
    circ = np.where(area <= params.round_below_px, 1.0, circ)
    peak = np.zeros(n)
    np.maximum.at(peak, labels.reshape(-1)[pix], flat_ir[pix].astype(np.float64))
    # the graded edge: every pixel within _GROW_PX of a component joins it (the largest label
    # wins where two grown components meet), weighted by its IR above the local floor
    grown = cv2.dilate(labels.astype(np.float32), _GROW_KERNEL).astype(np.int64)
    gpix = np.flatnonzero(grown)
    glab = grown.reshape(-1)[gpix]
    gval = flat_ir[gpix].astype(np.float64)
    floor = np.full(n, np.inf)
    np.minimum.at(floor, glab, gval)
    wts = np.maximum(gval - floor[glab], 0.0)
    gy, gx = np.divmod(gpix, W)
    sw = np.bincount(glab, wts, minlength=n)
    # u = sum(w x) / sum(w), v = sum(w y) / sum(w)
    u = np.bincount(glab, wts * gx, minlength=n) / np.maximum(sw, 1e-12)
    v = np.bincount(glab, wts * gy, minlength=n) / np.maximum(sw, 1e-12)
    flat = sw <= 0  # a blob as bright as its surroundings: its pixels' plain mean
    u, v = np.where(flat, mx, u), np.where(flat, my, v)

    ids = np.arange(1, n)
    sized = (area[ids] >= params.min_area_px) & (area[ids] <= params.max_area_px)
    round_ = circ[ids] >= params.min_circularity
    ok = ids[sized & round_]
    rejected = {
        "area": int((~sized).sum()),
        "circularity": int((sized & ~round_).sum()),
        "count": max(len(ok) - params.max_blobs, 0),
    }
    ok = ok[np.argsort(-area[ok], kind="stable")][: params.max_blobs]  # the largest first
    uv = np.column_stack([u[ok], v[ok]])
    border = np.minimum.reduce([uv[:, 0], uv[:, 1], W - 1 - uv[:, 0], H - 1 - uv[:, 1]])
    return Blobs(
        uv=uv,
        area=stats[ok, cv2.CC_STAT_AREA].astype(np.int64),
        box=stats[ok, :4].astype(np.int64),
        circularity=circ[ok],
        peak=peak[ok],
        border_px=border,
        rejected=rejected,
    )


def _empty() -> Blobs:
    z = np.zeros(0)
    return Blobs(
        np.zeros((0, 2)),
        np.zeros(0, np.int64),
        np.zeros((0, 4), np.int64),
        z,
        z,
        z,
        {"area": 0, "circularity": 0, "count": 0},
    )
