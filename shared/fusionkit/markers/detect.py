"""One sensor's marker candidates from one IR + depth frame: the whole extraction in order.

blobs (:mod:`~fusionkit.markers.extract`) -> corona z (:mod:`~fusionkit.markers.corona`) ->
back-projection -> centre correction -> size check -> predicted error
(:mod:`~fusionkit.markers.error_model`). What each step refused is counted in ``rejected``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusionkit.frames import Intrinsics
from fusionkit.markers import corona as cor
from fusionkit.markers.error_model import MarkerErrorModel, marker_features
from fusionkit.markers.extract import Blobs, ExtractParams, extract_blobs

__all__ = ["DetectParams", "MarkerCandidates", "detect_markers"]


@dataclass(frozen=True)
class DetectParams:
    extract: ExtractParams = field(default_factory=ExtractParams)
    corona: cor.CoronaParams = field(default_factory=cor.CoronaParams)


@dataclass(frozen=True)
class MarkerCandidates:
    """M candidates of one frame. positions: (M, 3) marker centres, camera space (m);
    errors_cm: (M,) predicted error; uv: (M, 2) blob centres (px); area: (M,) px;
    samples: (M,) corona inliers; spread_m: (M,) corona SD; features: (M, F) of the error model.
    rejected: counts per reason (area, circularity, count, no_depth, range, size)."""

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
