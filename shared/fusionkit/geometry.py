"""Rigid transforms between named frames, quaternions, and the weighted Kabsch solve.

Naming follows pytransform3d / tf2: a transform ``cam2world`` maps coordinates expressed in the
``cam`` frame to the ``world`` frame, ``p_world = R @ p_cam + t``. Quaternions are scalar-first
``(w, x, y, z)``, the Kinect SDK's order. The quaternion conversions are written out here in
numpy (the textbook formulas, checked against :mod:`scipy.spatial.transform` in the tests)
rather than taken from scipy: importing ``scipy.spatial`` costs 0.6-0.7 s, a third of a
restarted capture process's start (issue 17).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

__all__ = [
    "RigidTransform",
    "kabsch",
    "kabsch_many",
    "quat_to_matrix",
    "matrix_to_quat",
    "rotation_about_y",
    "look_at",
    "rotation_angle_deg",
]


def _check_rotation(R: npt.ArrayLike) -> np.ndarray:
    """R as a (3, 3) float64 proper rotation; ValueError otherwise."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"rotation: expected shape (3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError("rotation: contains non-finite values")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("rotation: not a proper rotation matrix (R R^T != I or det(R) < 0)")
    return R


@dataclass(frozen=True)
class RigidTransform:
    """A proper rigid transform ``source2target``: ``p_target = rotation @ p_source + translation``.

    rotation: (3, 3) orthonormal, det +1. translation: (3,) metres.
    """

    rotation: np.ndarray
    translation: np.ndarray
    source: str = "source"
    target: str = "target"
    _matrix: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        R = _check_rotation(self.rotation)
        t = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"translation: expected 3 finite values, got {self.translation!r}")
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, t
        M.setflags(write=False)
        object.__setattr__(self, "rotation", M[:3, :3])
        object.__setattr__(self, "translation", M[:3, 3])
        object.__setattr__(self, "_matrix", M)

    @classmethod
    def identity(cls, source: str = "source", target: str = "target") -> RigidTransform:
        """The transform that leaves every point where it is."""
        return cls(np.eye(3), np.zeros(3), source, target)

    @classmethod
    def from_matrix(
        cls, M: npt.ArrayLike, source: str = "source", target: str = "target"
    ) -> RigidTransform:
        """From a (4, 4) homogeneous matrix [[R, t], [0, 0, 0, 1]] (t in metres)."""
        M = np.asarray(M, dtype=np.float64)
        if M.shape != (4, 4) or not np.allclose(M[3], [0, 0, 0, 1]):
            raise ValueError(f"matrix: expected a 4x4 homogeneous transform, got shape {M.shape}")
        return cls(M[:3, :3], M[:3, 3], source, target)

    @classmethod
    def from_quat(
        cls,
        quat_wxyz: npt.ArrayLike,
        translation: npt.ArrayLike,
        source: str = "source",
        target: str = "target",
    ) -> RigidTransform:
        """From a unit quaternion (4,) (w, x, y, z) and a translation (3,) m."""
        t = np.asarray(translation, dtype=np.float64)  # as __post_init__ reads it
        return cls(quat_to_matrix(quat_wxyz), t, source, target)

    @property
    def matrix(self) -> np.ndarray:
        """The (4, 4) homogeneous matrix (read-only)."""
        return self._matrix

    @property
    def quat(self) -> np.ndarray:
        """Rotation as a unit quaternion (w, x, y, z)."""
        return matrix_to_quat(self.rotation)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points (..., 3) from ``source`` to ``target``."""
        points = np.asarray(points, dtype=np.float64)
        return points @ self.rotation.T + self.translation

    def apply_vectors(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate direction vectors (..., 3) (no translation), e.g. bone vectors."""
        return np.asarray(vectors, dtype=np.float64) @ self.rotation.T

    def inverse(self) -> RigidTransform:
        """``target2source``: p_source = R^T p_target - R^T t."""
        R_inv = self.rotation.T
        return RigidTransform(R_inv, -R_inv @ self.translation, self.target, self.source)

    def compose(self, first: RigidTransform) -> RigidTransform:
        """``self ∘ first``: apply ``first`` (a2b), then ``self`` (b2c), giving a2c."""
        if first.target != self.source:
            raise ValueError(
                f"cannot compose {first.source}2{first.target} then {self.source}2{self.target}"
            )
        return RigidTransform(
            self.rotation @ first.rotation,
            self.rotation @ first.translation + self.translation,
            first.source,
            self.target,
        )

    def to_dict(self) -> dict:
        """A JSON-ready dict: source, target, rotation (3 x 3 lists), translation (3,) m."""
        return {
            "source": self.source,
            "target": self.target,
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> RigidTransform:
        """The inverse of :meth:`to_dict`; ValueError naming a missing or bad field."""
        try:
            return cls(d["rotation"], d["translation"], d["source"], d["target"])
        except KeyError as e:
            raise ValueError(f"transform: missing field {e.args[0]!r}") from None


def quat_to_matrix(quat_wxyz: npt.ArrayLike) -> np.ndarray:
    """Quaternion(s) (..., 4) scalar-first -> rotation matrices (..., 3, 3); each quaternion
    is normalised first (ValueError for one of zero norm)."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("quat_to_matrix: a quaternion of zero norm is no rotation")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    # R = I + 2w[v]x + 2[v]x^2 for the unit quaternion (w, v), written out
    R = np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return np.moveaxis(R, (0, 1), (-2, -1))


def matrix_to_quat(R: npt.ArrayLike) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) scalar-first, w >= 0.

    Shepperd's method (Markley 2008, "Unit quaternion from rotation matrix"): of the four
    quaternion components the largest in magnitude is computed from the diagonal and the
    others from sums and differences of the off-diagonal terms, which is well conditioned for
    every rotation; the result is normalised, so a matrix slightly off orthogonal still gives
    the nearest rotation's quaternion to first order.
    """
    M = np.asarray(R, dtype=np.float64)
    if M.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_quat: expected (..., 3, 3) matrices, got shape {M.shape}")
    r = {(i, j): M[..., i, j] for i in range(3) for j in range(3)}
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    # one candidate (w, x, y, z) per choice of the largest component, 4 times that component
    candidates = np.stack(
        [
            # w largest: 4w^2 = 1 + tr
            [1 + trace, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]],
            # x largest: 4x^2 = 1 - tr + 2 R00
            [r[2, 1] - r[1, 2], 1 - trace + 2 * r[0, 0], r[1, 0] + r[0, 1], r[2, 0] + r[0, 2]],
            [r[0, 2] - r[2, 0], r[1, 0] + r[0, 1], 1 - trace + 2 * r[1, 1], r[2, 1] + r[1, 2]],
            [r[1, 0] - r[0, 1], r[2, 0] + r[0, 2], r[2, 1] + r[1, 2], 1 - trace + 2 * r[2, 2]],
        ]
    )  # (4 choices, 4 components, ...)
    choice = np.argmax(np.stack([trace, r[0, 0], r[1, 1], r[2, 2]]), axis=0)
    q = np.take_along_axis(candidates, choice[None, None, ...], axis=0)[0]
    q = np.moveaxis(q, 0, -1)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def rotation_about_y(angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) about +Y (up) by a right-handed angle."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def look_at(
    position: npt.ArrayLike,
    target: npt.ArrayLike,
    up: npt.ArrayLike = (0.0, 1.0, 0.0),
) -> np.ndarray:
    """Rotation cam2world of a Kinect at ``position`` looking at ``target``.

    Kinect camera axes: +Z forward, +Y up, +X to the sensor's left. Returns the (3, 3) matrix
    whose columns are the camera axes expressed in world coordinates. position, target: (3,)
    m in the world; up: (3,) the world's up direction.
    """
    z = np.asarray(target, float) - np.asarray(position, float)
    if np.linalg.norm(z) < 1e-12:
        raise ValueError("look_at: position and target are the same point")
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)  # up x forward = left (right-handed)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to 'up'; give another up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle in degrees of the rotation that takes R_a to R_b (geodesic distance), both (3, 3).

    theta = arccos((trace(R_a^T R_b) - 1) / 2), the cosine clipped to [-1, 1] against rounding.
    """
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def kabsch(
    P: npt.ArrayLike, Q: npt.ArrayLike, weights: npt.ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid fit: R, t minimising ``sum w_i |R p_i + t - q_i|^2``.

    The paper's equation (1): the covariance ``H = sum w (p - c_P)(q - c_Q)^T`` is decomposed by
    SVD, ``H = U S V^T``, and ``R = V diag(1, 1, d) U^T`` with ``d = sign(det(V U^T))`` so that a
    reflection is never returned; ``t = c_Q - R c_P``.

    P, Q: (N, 3) corresponding points (m), N >= 3 not collinear. weights: (N,) >= 0 or None
    (all equal). Returns (R (3, 3), t (3,) m), the transform P's frame -> Q's frame:
    q ~ R p + t.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise ValueError(f"kabsch: P and Q must both be (N, 3), got {P.shape} and {Q.shape}")
    if P.shape[0] < 3:
        raise ValueError(f"kabsch: need at least 3 point pairs, got {P.shape[0]}")
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (len(P),) or np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
        raise ValueError("kabsch: weights must be N finite non-negative values with a positive sum")
    # weights normalised, sum w_i = 1, so the centroids are plain weighted sums (c_P here
    # for the check; both in kabsch_many)
    w = w / w.sum()
    # centroids c_P = sum w_i p_i, c_Q = sum w_i q_i
    c_P, c_Q = w @ P, w @ Q
    P_c = P - c_P
    # rank of the used points about c_P (np.linalg.matrix_rank's test, tol 1e-9, inlined: one
    # frame's registration filter fits ~3 times per pair, and the call's overhead was a third)
    if (np.linalg.svd(P_c[w > 0], compute_uv=False) > 1e-9).sum() < 2:
        raise ValueError("kabsch: the weighted points of P are collinear; rotation is undefined")
    # one set: the steps of kabsch_many with plain 3 x 3 products (the same numbers, faster)
    # H = sum w_i (p_i - c_P)(q_i - c_Q)^T = U S V^T
    U, _, Vt = np.linalg.svd(P_c.T @ ((Q - c_Q) * w[:, None]))
    # d = sign(det(V U^T)) (1 where exactly 0); R = V diag(1, 1, d) U^T
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = (Vt.T * np.array([1.0, 1.0, d])) @ U.T
    # t = c_Q - R c_P
    return R, c_Q - R @ c_P


def kabsch_many(P: np.ndarray, Q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`kabsch` for B point sets at once, unchecked: P, Q (B, M, 3) m, w (B, M)
    weights summing to 1 per set (0 for a padded point). Returns (R (B, 3, 3), t (B, 3))."""
    # centroids c_P = sum w_i p_i, c_Q = sum w_i q_i
    c_P, c_Q = np.einsum("bm,bmc->bc", w, P), np.einsum("bm,bmc->bc", w, Q)
    # cross-covariance (B, 3, 3): H = sum w_i (p_i - c_P)(q_i - c_Q)^T
    H = np.einsum("bmi,bmj->bij", P - c_P[:, None], (Q - c_Q[:, None]) * w[..., None])
    # H = U S V^T (numpy returns V^T)
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, 1, 2), np.swapaxes(U, 1, 2)
    # reflection guard: d = sign(det(V U^T)), and d = 1 where the determinant is exactly 0
    d = np.sign(np.linalg.det(V @ Ut))
    d[d == 0] = 1.0
    # R = V diag(1, 1, d) U^T
    S = np.tile(np.eye(3), (len(H), 1, 1))
    S[:, 2, 2] = d
    R = V @ S @ Ut
    # t = c_Q - R c_P
    return R, c_Q - np.einsum("bij,bj->bi", R, c_P)
