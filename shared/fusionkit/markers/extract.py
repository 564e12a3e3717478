"""Blobs in the Kinect v2 IR image (paper, "Marker Tracking"): amplification and threshold,
connected components with area and circularity limits, intensity-weighted sub-pixel centroids.

The IR image is 512 x 424 uint16 with 13 bits of range (0..8191). Retro-reflective markers
saturate it; the room stays dim. Steps (:func:`extract_blobs`):

1. amplify: ``a = min(255, ir * gain * 255 / 8191)`` as 8 bits (``cv2.convertScaleAbs``);
2. threshold ``a >= threshold`` (``cv2.threshold``), then clear the masked pixels
   (:mod:`fusionkit.markers.mask`);
3. connected components, 8-connected, with their stats (``cv2.connectedComponentsWithStats``,
   run on the rows that hold bright pixels, stacked: markers make a sparse image);
   keep ``min_area_px <= area <= max_area_px``;
4. circularity from the component's second moments: ``sqrt(l_min / l_max)`` of its pixel
   coordinates' covariance (1 for a disc, about 0.5 for two touching discs); blobs of at most
   ``round_below_px`` pixels are too small to tell and count as round;
5. sub-pixel centre: the IR-weighted mean over the component's box grown by three pixels, of
   its own pixels and the unlabelled ones (the blob's graded edge below the threshold counts
   too; other components are left out), weights ``max(ir - floor, 0)`` with ``floor`` the
   darkest of those pixels (the local background).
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


def _windows(img: np.ndarray, x0: np.ndarray, y0: np.ndarray, k: int) -> np.ndarray:
    """(B, k, k) windows of ``img`` with top-left corners (x0, y0) (B,), clipped to the image
    (pixels outside repeat the border; callers mask them)."""
    H, W = img.shape
    ys = np.clip(y0[:, None] + np.arange(k)[None, :], 0, H - 1)
    xs = np.clip(x0[:, None] + np.arange(k)[None, :], 0, W - 1)
    return img[ys[:, :, None], xs[:, None, :]]


def _components(binary: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """``cv2.connectedComponentsWithStats`` (8-connected) of a sparse binary image, run on its
    bright rows only: a row with no bright pixel separates components, so the bands of
    consecutive bright rows, cropped to the bright columns, are stacked into one small image
    with a blank row between two bands (no component crosses it), labelled in one pass, and
    the labels and boxes put back in their rows. Returns (n labels with the background,
    labels (H, W) int32, stats (n, 5)), as OpenCV's on the whole image up to the order of
    the labels (only the background's row 0 of stats is the stacked image's). One pass
    instead of one per band: at 20 markers 0.5 ms, not 0.9."""
    pts = cv2.findNonZero(binary)
    if pts is None:
        return 1, np.zeros(binary.shape, np.int32), np.zeros((1, 5), np.int32)
    pts = np.asarray(pts, dtype=np.int64).reshape(-1, 2)  # (N, 2) x, y (OpenCV: (N, 1, 2))
    rows: np.ndarray = np.unique(pts[:, 1])
    c0, c1 = int(pts[:, 0].min()), int(pts[:, 0].max())
    # the stacked row of each bright row: one blank row more after every gap
    stacked: np.ndarray = np.arange(len(rows)) + np.r_[0, np.cumsum(np.diff(rows) > 1)]
    compact = np.zeros((int(stacked[-1]) + 1, c1 - c0 + 1), np.uint8)
    compact[stacked] = binary[rows, c0 : c1 + 1]
    n, lab, stats, _ = cv2.connectedComponentsWithStats(compact, connectivity=8)
    labels = np.zeros(binary.shape, np.int32)
    labels[rows, c0 : c1 + 1] = lab[stacked]
    row_of = np.zeros(len(compact), np.int64)
    row_of[stacked] = rows  # a component's top row is a bright row
    stats = np.array(stats, dtype=np.int32)
    stats[1:, cv2.CC_STAT_LEFT] += c0
    stats[1:, cv2.CC_STAT_TOP] = row_of[stats[1:, cv2.CC_STAT_TOP].astype(np.int64)]
    return n, labels, stats


def extract_blobs(
    ir: np.ndarray, params: ExtractParams | None = None, keep: np.ndarray | None = None
) -> Blobs:
    """The blobs of one IR image (H, W) uint16; ``keep``: the mask (uint8, 0 = masked).

    After the full-image threshold and components, everything is vectorised over the
    components that pass the area limits, in one square window each (their box grown by
    ``_GROW_PX``, as large as the largest): moments, circularity, the weighted centre."""
    params = params or ExtractParams()
    if ir.ndim != 2 or ir.dtype != np.uint16:
        raise ValueError(f"ir: expected a 2-D uint16 image, got {ir.dtype} {ir.shape}")
    H, W = ir.shape
    binary = amplified_binary(ir, params, keep)
    n, labels, stats = _components(binary)
    area_all = stats[1:, cv2.CC_STAT_AREA]
    sized = (area_all >= params.min_area_px) & (area_all <= params.max_area_px)
    ids = np.flatnonzero(sized) + 1
    rejected = {"area": int((~sized).sum()), "circularity": 0, "count": 0}
    if len(ids) == 0:
        return _empty(rejected)
    st = stats[ids]
    g = _GROW_PX
    k = int(max(st[:, cv2.CC_STAT_WIDTH].max(), st[:, cv2.CC_STAT_HEIGHT].max())) + 2 * g
    x0 = st[:, cv2.CC_STAT_LEFT] - g
    y0 = st[:, cv2.CC_STAT_TOP] - g
    lab = _windows(labels, x0, y0, k)
    val = _windows(ir, x0, y0, k).astype(np.float64)
    xs = (x0[:, None] + np.arange(k)[None, :]).astype(np.float64)  # (B, k) columns
    ys = (y0[:, None] + np.arange(k)[None, :]).astype(np.float64)  # (B, k) rows
    inside = ((xs >= 0) & (xs < W))[:, None, :] & ((ys >= 0) & (ys < H))[:, :, None]
    own = (lab == ids[:, None, None]) & inside
    area = own.sum(axis=(1, 2)).astype(np.float64)
    # second moments of the component's pixel coordinates -> circularity sqrt(l_min / l_max)
    ox, oy = own.sum(axis=1), own.sum(axis=2)  # (B, k): pixels per column, per row
    mx, my = (ox * xs).sum(1) / area, (oy * ys).sum(1) / area
    cxx = (ox * xs * xs).sum(1) / area - mx * mx
    cyy = (oy * ys * ys).sum(1) / area - my * my
    cxy = (own * xs[:, None, :] * ys[:, :, None]).sum(axis=(1, 2)) / area - mx * my
    half_tr = 0.5 * (cxx + cyy)
    root = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy * cxy, 0.0))
    lam_hi, lam_lo = half_tr + root, np.maximum(half_tr - root, 0.0)
    circ = np.where(lam_hi > 0, np.sqrt(lam_lo / np.maximum(lam_hi, 1e-12)), 1.0)
    circ = np.where(area <= params.round_below_px, 1.0, circ)
    peak = np.where(own, val, 0.0).max(axis=(1, 2))
    # the graded edge: the window's own pixels and the unlabelled ones around them, weighted
    # by their IR above the window's darkest pixel (the local background)
    near = (own | (lab == 0)) & inside
    floor = np.where(near, val, np.inf).min(axis=(1, 2))
    wts = np.where(near, np.maximum(val - floor[:, None, None], 0.0), 0.0)
    sw = wts.sum(axis=(1, 2))
    # u = sum(w x) / sum(w), v = sum(w y) / sum(w)
    u = (wts.sum(axis=1) * xs).sum(1) / np.maximum(sw, 1e-12)
    v = (wts.sum(axis=2) * ys).sum(1) / np.maximum(sw, 1e-12)
    flat = sw <= 0  # a blob as bright as its surroundings: its pixels' plain mean
    u, v = np.where(flat, mx, u), np.where(flat, my, v)

    round_ = circ >= params.min_circularity
    rejected["circularity"] = int((~round_).sum())
    ok = np.flatnonzero(round_)
    rejected["count"] = max(len(ok) - params.max_blobs, 0)
    ok = ok[np.argsort(-area[ok], kind="stable")][: params.max_blobs]  # the largest first
    uv = np.column_stack([u[ok], v[ok]])
    border = np.minimum.reduce([uv[:, 0], uv[:, 1], W - 1 - uv[:, 0], H - 1 - uv[:, 1]])
    return Blobs(
        uv=uv,
        area=st[ok, cv2.CC_STAT_AREA].astype(np.int64),
        box=st[ok, :4].astype(np.int64),
        circularity=circ[ok],
        peak=peak[ok],
        border_px=border,
        rejected=rejected,
    )


def _empty(rejected: dict[str, int]) -> Blobs:
    z = np.zeros(0)
    return Blobs(
        np.zeros((0, 2)),
        np.zeros(0, np.int64),
        np.zeros((0, 4), np.int64),
        z,
        z,
        z,
        rejected,
    )
