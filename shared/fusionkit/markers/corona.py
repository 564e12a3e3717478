"""A marker's depth from its corona, its 3-D centre and its real-world size (paper, "Marker
Tracking": the saturated marker has no valid depth, the ring around it has).

For each blob (:mod:`fusionkit.markers.extract`), with ``r_b = sqrt(area / pi)`` its radius:

1. **sample** the valid depth (> 0) of the annulus ``r_b + gap_px <= |p - c| <= r_b + gap_px +
   width_px`` around the blob's centre ``c`` (pixel centres);
2. **reject outliers**: keep samples within ``clip(k * 1.4826 * MAD, floor_mm, cap_mm)`` of
   the median (the flying pixels at the ring's edge, multipath, a body covering part of the
   ring, a neighbouring marker's corona); the corona's z is the inliers' mean, its spread
   their standard deviation; a corona with fewer than ``min_samples`` inliers, or fewer than
   ``min_inlier_share`` of its samples, gives no z (it lies on several surfaces: the blob is
   dropped rather than placed at a wrong depth);
3. **back-project** the sub-pixel centre with the sensor's intrinsics and distortion
   (``cv2.undistortPoints``) at that z: the marker's front surface ``s = (x z, y z, z)``;
4. **centre**: the surface is nearer than the centre by the marker's radius along the ray,
   ``p = s + r s / |s|``;
5. **size**: the blob's diameter in pixels, ``2 r_b``, must be that of a marker of the
   configured diameters at z, ``f d / z``, plus the bloom (the saturated halo, wider the
   nearer the marker: ``b0 + b1 / z^2`` px), within ``size_tolerance_px``.

Camera space is the Kinect's (X left, Y up, Z forward, m) and the image its mirrored view: the
OpenCV point (x, y, z) of a pixel is the camera point (x, -y, z).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fusionkit.frames import Intrinsics

__all__ = [
    "CoronaParams",
    "Corona",
    "corona_depths",
    "back_project",
    "marker_centres",
    "bloom_px",
    "blob_diameters_m",
    "sizes_ok",
    "marker_radii",
]


@dataclass(frozen=True)
class CoronaParams:
    """gap_px / width_px: where the annulus starts beyond the blob and how wide it is.
    min_samples: fewer inliers and the blob has no depth (dropped); min_inlier_share: nor
    when fewer than this share of its samples are inliers (a corona split between surfaces).
    mad_k / floor_mm / cap_mm: the outlier rule (the inlier band is k robust SDs, at least
    floor_mm and at most cap_mm: a corona spread over several surfaces has a huge MAD).
    marker_diameters_m: the smallest and largest marker in use; marker_radius_m:
    the radius for the centre correction (None: the blob's own size, clamped to the range).
    bloom_px: (b0, b1) of the blob's growth past its marker, ``b0 + b1 / z^2`` px on the
    diameter (fitted on the simulator's blobs; to measure on a real Kinect);
    size_tolerance_px: the size check's slack on the diameter (px)."""

    gap_px: float = 0.5
    width_px: float = 2.0
    min_samples: int = 4
    mad_k: float = 3.0
    floor_mm: float = 6.0
    cap_mm: float = 25.0
    marker_diameters_m: tuple[float, float] = (0.01, 0.025)
    marker_radius_m: float | None = None
    size_tolerance_px: float = 1.5
    bloom_px: tuple[float, float] = (0.5, 2.2)
    min_inlier_share: float = 0.6
    min_depth_m: float = 0.4
    max_depth_m: float = 6.0

    def __post_init__(self) -> None:
        lo, hi = self.marker_diameters_m
        if not 0 < lo <= hi:
            raise ValueError(f"marker_diameters_m: need 0 < min <= max, got {lo}, {hi}")
        if self.width_px <= 0 or self.min_samples < 1:
            raise ValueError("width_px must be positive and min_samples >= 1")


@dataclass(frozen=True)
class Corona:
    """Per blob (B,): z (m, NaN when too few samples), inlier count, spread (m, SD of the
    inliers) and samples taken before the outlier rule."""

    z: np.ndarray
    count: np.ndarray
    spread: np.ndarray
    taken: np.ndarray


def corona_depths(
    depth: np.ndarray, uv: np.ndarray, radius_px: np.ndarray, params: CoronaParams | None = None
) -> Corona:
    """Steps 1-2 for blobs with centres uv (B, 2) and radii (B,) px in a depth image (H, W)
    uint16 mm. Vectorised over the blobs: one square window per blob, as large as the
    largest annulus, with NaN for pixels outside the annulus, the image or without depth."""
    p = params or CoronaParams()
    B = len(uv)
    if B == 0:
        e = np.zeros(0)
        return Corona(e, np.zeros(0, int), e, np.zeros(0, int))
    H, W = depth.shape
    r_in = np.asarray(radius_px, float) + p.gap_px
    r_out = r_in + p.width_px
    half = int(np.ceil(r_out.max())) + 1
    off = np.arange(-half, half + 1)
    cu = np.round(uv[:, 0]).astype(int)
    cv = np.round(uv[:, 1]).astype(int)
    xs = cu[:, None] + off[None, :]  # (B, K)
    ys = cv[:, None] + off[None, :]
    inside = ((xs >= 0) & (xs < W))[:, None, :] & ((ys >= 0) & (ys < H))[:, :, None]
    win = depth[np.clip(ys, 0, H - 1)[:, :, None], np.clip(xs, 0, W - 1)[:, None, :]]
    dx = xs[:, None, :] - uv[:, 0, None, None]
    dy = ys[:, :, None] - uv[:, 1, None, None]
    r2 = dx * dx + dy * dy
    ring = (r2 >= (r_in**2)[:, None, None]) & (r2 <= (r_out**2)[:, None, None]) & inside & (win > 0)
    s = np.where(ring, win, np.nan).reshape(B, -1)
    taken = ring.reshape(B, -1).sum(axis=1)
    enough = taken >= p.min_samples
    z, count = np.full(B, np.nan), np.zeros(B, int)
    spread = np.full(B, np.nan)
    if not enough.any():
        return Corona(z, count, spread, taken)
    s = s[enough]
    med = _row_median(s)
    # |s - median| <= clip(k * 1.4826 * MAD, floor, cap): 1.4826 MAD is one Gaussian SD
    mad = _row_median(np.abs(s - med))
    lim = np.clip(p.mad_k * 1.4826 * mad, p.floor_mm, p.cap_mm)
    inl = np.abs(s - med) <= lim  # NaN compares False
    n = inl.sum(axis=1)
    vals = np.where(inl, s, 0.0)
    mean = vals.sum(axis=1) / np.maximum(n, 1)
    var = np.where(inl, (s - mean[:, None]) ** 2, 0.0).sum(axis=1) / np.maximum(n, 1)
    # a corona split between surfaces (a body over part of it, the room behind a small blob)
    # has no one depth: too few of its samples agree with the median
    ok = (n >= p.min_samples) & (n >= p.min_inlier_share * taken[enough])
    idx = np.flatnonzero(enough)
    count[idx] = n
    z[idx[ok]] = mean[ok] / 1000.0
    spread[idx[ok]] = np.sqrt(var[ok]) / 1000.0
    return Corona(z, count, spread, taken)


def _row_median(a: np.ndarray) -> np.ndarray:
    """(B, 1) medians of the rows of ``a`` (B, N), ignoring NaN (each row has a number)."""
    srt = np.sort(a, axis=1)  # NaN sorts last
    n = np.sum(~np.isnan(a), axis=1)
    lo = np.take_along_axis(srt, ((n - 1) // 2)[:, None], axis=1)
    hi = np.take_along_axis(srt, (n // 2)[:, None], axis=1)
    return 0.5 * (lo + hi)


def back_project(intr: Intrinsics, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Step 3: camera points (B, 3) m of pixels uv (B, 2) at z-depths z (B,) m."""
    if len(uv) == 0:
        return np.zeros((0, 3))
    xy = cv2.undistortPoints(
        np.asarray(uv, np.float64).reshape(-1, 1, 2),
        intr.camera_matrix(),
        np.asarray(intr.dist, np.float64),
    ).reshape(-1, 2)
    # OpenCV (x z, y z, z) -> Kinect camera space (x z, -y z, z)
    return np.column_stack([xy[:, 0] * z, -xy[:, 1] * z, z])


def marker_centres(surface: np.ndarray, radius_m: np.ndarray) -> np.ndarray:
    """Step 4: p = s + r s / |s|, for surface points (B, 3) and radii (B,) m."""
    rng = np.linalg.norm(surface, axis=1, keepdims=True)
    return surface + np.asarray(radius_m).reshape(-1, 1) * surface / np.maximum(rng, 1e-9)


def bloom_px(z: np.ndarray, params: CoronaParams) -> np.ndarray:
    """How much wider (px, on the diameter) a blob is than its marker at z-depth z (m): the
    saturated halo, wider the brighter (the nearer) the marker, ``b0 + b1 / z^2``."""
    b0, b1 = params.bloom_px
    return b0 + b1 / np.maximum(np.asarray(z, float), 0.1) ** 2


def blob_diameters_m(
    intr: Intrinsics, radius_px: np.ndarray, z: np.ndarray, params: CoronaParams
) -> np.ndarray:
    """The markers' diameters (m) their blobs say at z-depth z: ``(2 r_b - bloom(z)) z / f``
    (f the mean focal length)."""
    f = 0.5 * (intr.fx + intr.fy)
    return (2.0 * radius_px - bloom_px(z, params)) * z / f


def sizes_ok(
    intr: Intrinsics, radius_px: np.ndarray, z: np.ndarray, params: CoronaParams | None = None
) -> np.ndarray:
    """Step 5: (B,) bool, the blob's diameter fits a marker at its distance: between
    ``2 f r_min / z + bloom(z) - tol`` and ``2 f r_max / z + bloom(z) + tol`` pixels."""
    p = params or CoronaParams()
    f = 0.5 * (intr.fx + intr.fy)
    lo, hi = p.marker_diameters_m
    diameter_px = 2.0 * radius_px
    expected = bloom_px(z, p)
    z = np.maximum(np.asarray(z, float), 1e-3)
    return (diameter_px >= f * lo / z + expected - p.size_tolerance_px) & (
        diameter_px <= f * hi / z + expected + p.size_tolerance_px
    )


def marker_radii(intr: Intrinsics, radius_px: np.ndarray, z: np.ndarray, params: CoronaParams):
    """The radius for step 4: the configured one, or the blob's own clamped to the markers'."""
    if params.marker_radius_m is not None:
        return np.full(len(z), params.marker_radius_m)
    lo, hi = params.marker_diameters_m
    return np.clip(blob_diameters_m(intr, radius_px, z, params) / 2, lo / 2, hi / 2)
