"""The relative-skeleton filter (paper, "Extrinsic Registration", Figure 7).

Two sensors see the same user at the same instant. Their *relative* skeletons (bone vectors,
root excluded) carry no absolute position, so the optimal rigid fit between them should need
no translation: the fitted translation's magnitude measures how much the two skeletons
disagree (different poses or bone lengths from tracking errors, or two different people).
While it exceeds a threshold, the bone with the largest residual after the rotation alone is
dropped and the fit repeated. The joints whose bones survive are what the pair adds to its
registration point cloud.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionkit.geometry import kabsch
from fusionkit.skeleton import JOINT_COUNT, PARENTS, ROOT

__all__ = ["FilterResult", "relative_skeleton_filter", "bone_weights"]

#: Child joint of each of the 24 bones (every joint but the root), in joint-id order.
BONE_CHILDREN = np.flatnonzero(np.arange(JOINT_COUNT) != ROOT)
_BONE_PARENTS = PARENTS[BONE_CHILDREN]
_ROOT_BONES = np.flatnonzero(_BONE_PARENTS == ROOT)


@dataclass(frozen=True)
class FilterResult:
    """Outcome of one filtered comparison of two skeletons.

    passed: the translation fell to ``max_translation_m`` with enough bones left.
    joints: (25,) bool, the joints whose bone survived (the root: all of its bones did).
    rotation: (3, 3) the last fit's rotation, source camera -> target camera.
    translation_m: magnitude of the last fit's translation (m).
    dropped: how many bones the filter removed.
    """

    passed: bool
    joints: np.ndarray
    rotation: np.ndarray
    translation_m: float
    dropped: int


def bone_weights(errors_src_cm: np.ndarray, errors_dst_cm: np.ndarray, floor_cm: float = 0.5):
    """Weights (24,) of the bones from the predicted joint errors (25,) of both skeletons:
    the inverse variance of a bone vector difference, 1 / sum of its four joints' error^2."""
    e_s = np.maximum(errors_src_cm, floor_cm) ** 2
    e_d = np.maximum(errors_dst_cm, floor_cm) ** 2
    c, p = BONE_CHILDREN, _BONE_PARENTS
    return 1.0 / (e_s[c] + e_s[p] + e_d[c] + e_d[p])


def relative_skeleton_filter(
    src: np.ndarray,
    dst: np.ndarray,
    usable: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    max_translation_m: float = 0.02,
    min_bones: int = 6,
    max_bone_residual_m: float | None = 0.08,
) -> FilterResult:
    """Filter one frame of a sensor pair by their relative skeletons.

    src, dst: (25, 3) absolute joint positions of the same user in the source and the target
    sensor's camera frames (m). usable: (25,) bool, joints trusted in both (e.g. Tracked by
    both); a bone is a candidate when its child and parent are usable. weights: (24,) bone
    weights (see :func:`bone_weights`) or None for equal weights.

    ``max_bone_residual_m`` goes beyond the paper: after the translation test passes, bones
    still farther apart than this after the rotation are dropped too, since a single grossly
    wrong bone moves the centroid of ~20 bones by only 1/20 of its error. None disables it.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    usable = np.asarray(usable, dtype=bool)
    p = src[BONE_CHILDREN] - src[_BONE_PARENTS]
    q = dst[BONE_CHILDREN] - dst[_BONE_PARENTS]
    keep = usable[BONE_CHILDREN] & usable[_BONE_PARENTS]
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    candidates = int(keep.sum())
    R, t_norm = np.eye(3), np.inf
    while keep.sum() >= max(min_bones, 3):
        try:
            R, t = kabsch(p[keep], q[keep], w[keep])
        except ValueError:  # the remaining bones are collinear
            break
        t_norm = float(np.linalg.norm(t))
        residual = np.linalg.norm(p @ R.T - q, axis=1)
        if t_norm <= max_translation_m:
            if max_bone_residual_m is not None:
                keep &= residual <= max_bone_residual_m
            if keep.sum() < min_bones:
                break
            joints = np.zeros(JOINT_COUNT, dtype=bool)
            joints[BONE_CHILDREN[keep]] = True
            # The root has no bone; it is kept when all the bones leaving it are.
            joints[ROOT] = bool(keep[_ROOT_BONES].all())
            return FilterResult(True, joints, R, t_norm, candidates - int(keep.sum()))
        residual[~keep] = -np.inf
        keep[int(np.argmax(residual))] = False
    return FilterResult(False, np.zeros(JOINT_COUNT, dtype=bool), R, t_norm, candidates)
