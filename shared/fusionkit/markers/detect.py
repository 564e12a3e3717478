"""One sensor's marker candidates from one IR + depth frame: the whole extraction in order.

blobs (:mod:`~fusionkit.markers.extract`) -> corona z (:mod:`~fusionkit.markers.corona`) ->
back-projection -> centre correction -> size check -> predicted error
(:mod:`~fusionkit.markers.error_model`) -> split blobs merged (:func:`split_blobs`). What each
step refused is counted in ``rejected``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusionkit.frames import Intrinsics
from fusionkit.markers import corona as cor
from fusionkit.markers.error_model import MarkerErrorModel, marker_features
from fusionkit.markers.extract import Blobs, ExtractParams, extract_blobs

__all__ = ["DetectParams", "MarkerCandidates", "detect_markers", "split_blobs"]


@dataclass(frozen=True)
class DetectParams:
    extract: ExtractParams = field(default_factory=ExtractParams)
    corona: cor.CoronaParams = field(default_factory=cor.CoronaParams)


@dataclass(frozen=True)
class MarkerCandidates:
    """M candidates of one frame. positions: (M, 3) marker centres, camera space (m);
    errors_cm: (M,) predicted error; uv: (M, 2) blob centres (px); area: (M,) px;
    samples: (M,) corona inliers; spread_m: (M,) corona SD; features: (M, F) of the error model.
    rejected: counts per reason (area, circularity, count, no_depth, range, size, split)."""

    positions: np.ndarray
    errors_cm: np.ndarray
    uv: np.ndarray
    area: np.ndarray
    samples: np.ndarray
    spread_m: np.ndarray
    features: np.ndarray
    rejected: dict[str, int]

    def __len__(self) -> int:
        return len(self.positions)


def detect_markers(
    ir: np.ndarray,
    depth: np.ndarray,
    intr: Intrinsics,
    params: DetectParams | None = None,
    keep: np.ndarray | None = None,
    model: MarkerErrorModel | None = None,
) -> MarkerCandidates:
    """ir: (H, W) uint16 IR (13 bits); depth: (H, W) uint16 mm, same exposure; keep: the mask
    (uint8, 0 = masked) or None. Raises ValueError for images of another size or type."""
    p = params or DetectParams()
    shape = (intr.height, intr.width)
    for name, img in (("ir", ir), ("depth", depth)):
        if img.shape != shape or img.dtype != np.uint16:
            raise ValueError(f"{name}: expected uint16 {shape}, got {img.dtype} {img.shape}")
    blobs: Blobs = extract_blobs(ir, p.extract, keep)
    rejected = dict(blobs.rejected)
    r_px = blobs.radius_px
    c = cor.corona_depths(depth, blobs.uv, r_px, p.corona)
    has_z = np.isfinite(c.z)
    rejected["no_depth"] = int((~has_z).sum())
    z = np.where(has_z, c.z, 1.0)
    in_range = has_z & (z >= p.corona.min_depth_m) & (z <= p.corona.max_depth_m)
    rejected["range"] = int((has_z & ~in_range).sum())
    size = in_range & cor.sizes_ok(intr, r_px, z, p.corona)
    rejected["size"] = int((in_range & ~size).sum())
    k = np.flatnonzero(size)
    surface = cor.back_project(intr, blobs.uv[k], z[k])
    radius = cor.marker_radii(intr, r_px[k], z[k], p.corona)
    centres = cor.marker_centres(surface, radius)
    feats = marker_features(z[k], blobs.area[k], c.count[k], c.spread[k], blobs.border_px[k], intr)
    errors = (model or MarkerErrorModel()).predict_cm(feats)
    # one marker split into two blobs by an occluder's edge: the larger kept, rated the worse
    one, errors = split_blobs(centres, blobs.area[k], errors, 2.0 * p.corona.marker_diameters_m[1])
    rejected["split"] = int(len(k) - len(one))
    k, centres, feats = k[one], centres[one], feats[one]
    return MarkerCandidates(
        positions=centres,
        errors_cm=errors,
        uv=blobs.uv[k],
        area=blobs.area[k],
        samples=c.count[k],
        spread_m=c.spread[k],
        features=feats,
        rejected=rejected,
    )


def split_blobs(
    centres: np.ndarray, area: np.ndarray, errors_cm: np.ndarray, merge_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Candidates that are one marker seen as two blobs: centres (M, 3) m, blob areas (M,)
    px, predicted errors (M,) cm -> (the indices kept, ascending; their errors).

    A thin occluder (a finger, an arm's edge) across a marker cuts its blob in two; each half
    is a candidate 1-5 cm from the marker, beside the other half (the simulated rig: 118 such
    pairs in 4 s of one seed, 2.7-4.6 px apart in the image). Two markers' centres cannot be
    nearer than ``merge_m`` (two diameters of the largest marker; real and simulated props
    keep theirs 6 cm and more apart, and nearer ones merge into one blob anyway), so of two
    candidates nearer than that the larger blob is kept, rated the worse of the two (a
    partly covered marker), and the smaller is dropped."""
    M = len(centres)
    keep = np.ones(M, dtype=bool)
    errors = np.array(errors_cm, dtype=np.float64, copy=True)
    if M < 2:
        return np.flatnonzero(keep), errors
    D = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    a, b = np.nonzero(np.triu(merge_m > D, 1))
    for i, j in sorted(zip(a.tolist(), b.tolist(), strict=True), key=lambda p: D[p]):
        if not (keep[i] and keep[j]):
            continue
        big, small = (i, j) if area[i] >= area[j] else (j, i)
        keep[small] = False
        errors[big] = max(errors[big], errors[small])
    idx = np.flatnonzero(keep)
    return idx, errors[idx]
