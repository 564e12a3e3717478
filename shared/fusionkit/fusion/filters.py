"""Filters and kinematic corrections (paper, "Filtering and Optimization").

* :class:`ConstantVelocityKalman` — a Kalman filter per joint coordinate with a constant-velocity
  model (state: position and velocity; white-acceleration process noise), vectorised over joints;
  used on the input skeletons and on the fused output.
* :class:`RandomWalkKalman` — a scalar Kalman filter per value (a random-walk model) for the
  predicted errors used as weights: it keeps weights from jumping between frames.
* :class:`BoneLengths` — the user's bone lengths as a robust running estimate (the median of the
  recent fused lengths, each frame weighted in by its predicted error), after Yeung et al.
* :func:`align_shoulders`, :func:`limit_velocity` — kinematic corrections.
* :func:`facing`, :func:`mirrored_better` — the user's facing direction, and whether a sensor's
  skeleton fits a reference better with its left and right labels swapped.
"""

from __future__ import annotations

import numpy as np

from fusionkit.skeleton import BONES, JOINT_COUNT, MIRROR
from fusionkit.skeleton import JointType as J

__all__ = [
    "BoneLengths",
    "ConstantVelocityKalman",
    "RandomWalkKalman",
    "align_shoulders",
    "facing",
    "limit_velocity",
    "mirrored_better",
]

_UP = np.array([0.0, 1.0, 0.0])
#: Joints that change place when left and right labels are swapped (all but the spine and head).
LATERAL = np.flatnonzero(np.arange(JOINT_COUNT) != MIRROR)
_MIRRORED_LATERAL = MIRROR[LATERAL]


class ConstantVelocityKalman:
    """x' = x + v dt, v' = v + a dt with white acceleration of spectral density ``q``
    (m^2/s^3); measurements of position with standard deviation r (m), per joint.

    Shapes: positions (K, 3); the covariance (K, 2, 2) is shared by the three axes.
    """

    def __init__(self, q: float = 50.0):
        self.q = q
        self.x: np.ndarray | None = None
        self.v: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def reset(self) -> None:
        self.x = self.v = self.P = None

    def predict(self, dt: float) -> np.ndarray:
        """The predicted positions dt after the last update (no state change)."""
        return self.x + self.v * dt

    def update(self, z: np.ndarray, r: np.ndarray, dt: float) -> np.ndarray:
        """One predict + update with measurements z (K, 3), sd r (K,) m; returns positions."""
        z = np.asarray(z, dtype=np.float64)
        r2 = np.asarray(r, dtype=np.float64) ** 2
        ok = np.all(np.isfinite(z), axis=-1)
        if self.x is None:
            self.x, self.v = np.where(ok[:, None], z, 0.0), np.zeros_like(z)
            self.P = np.zeros((len(z), 2, 2))
            self.P[:, 0, 0], self.P[:, 1, 1] = r2, 1.0
            return np.where(ok[:, None], self.x, np.nan)
        dt = max(dt, 1e-4)
        q = self.q
        P = self.P
        # predict: F P F^T + Q
        p00 = P[:, 0, 0] + 2 * dt * P[:, 0, 1] + dt * dt * P[:, 1, 1] + q * dt**3 / 3
        p01 = P[:, 0, 1] + dt * P[:, 1, 1] + q * dt**2 / 2
        p11 = P[:, 1, 1] + q * dt
        x = self.x + self.v * dt
        v = self.v
        # update where measured
        s = p00 + r2
        k0, k1 = p00 / s, p01 / s
        innov = np.where(ok[:, None], z - x, 0.0)
        k0m, k1m = np.where(ok, k0, 0.0)[:, None], np.where(ok, k1, 0.0)[:, None]
        self.x = x + k0m * innov
        self.v = v + k1m * innov
        k0u, k1u = np.where(ok, k0, 0.0), np.where(ok, k1, 0.0)
        self.P = np.stack(
            [
                np.stack([(1 - k0u) * p00, (1 - k0u) * p01], -1),
                np.stack([p01 - k1u * p00, p11 - k1u * p01], -1),
            ],
            -2,
        )
        return self.x.copy()


class RandomWalkKalman:
    """x' = x + w, w ~ N(0, q dt); z = x + n, n ~ N(0, r^2): per value, vectorised."""

    def __init__(self, q: float = 400.0, r: float = 2.0):
        self.q, self.r = q, r
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def update(self, z: np.ndarray, dt: float) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if self.x is None or self.x.shape != z.shape:
            self.x, self.P = z.copy(), np.full(z.shape, self.r**2)
            return self.x.copy()
        P = self.P + self.q * max(dt, 0.0)
        k = P / (P + self.r**2)
        self.x = self.x + k * (z - self.x)
        self.P = (1 - k) * P
        return self.x.copy()


class BoneLengths:
    """The user's bone lengths: the weighted median of the last ``window`` fused frames'
    lengths, each weighted by the inverse square of its bones' predicted error.

    lengths() -> (25,) the length of the bone into each joint (NaN for the root and until the
    first frame).
    """

    _PARENT = np.array([p for p, _ in BONES])
    _CHILD = np.array([c for _, c in BONES])

    def __init__(self, window: int = 300, refresh: int = 10):
        self.window = window
        self.refresh = refresh  # the median is recomputed every this many frames
        self._L = np.full((window, len(BONES)), np.nan)
        self._W = np.zeros((window, len(BONES)))
        self._n = 0
        self._cache: np.ndarray | None = None

    def add(self, X: np.ndarray, errors_cm: np.ndarray) -> None:
        L = np.linalg.norm(X[self._CHILD] - X[self._PARENT], axis=-1)
        e = np.maximum(errors_cm[self._CHILD], errors_cm[self._PARENT])
        w = np.where(np.isfinite(L) & np.isfinite(e), 1.0 / np.maximum(e, 0.5) ** 2, 0.0)
        k = self._n % self.window
        self._L[k], self._W[k] = np.nan_to_num(L), w
        self._n += 1
        if self._n <= self.refresh or self._n % self.refresh == 0:
            self._cache = None

    @property
    def frames(self) -> int:
        return min(self._n, self.window)

    def lengths(self) -> np.ndarray:
        if self._cache is not None:
            return self._cache
        out = np.full(JOINT_COUNT, np.nan)
        n = self.frames
        if n:
            L, W = self._L[:n], self._W[:n]
            order = np.argsort(L, axis=0)
            Ls = np.take_along_axis(L, order, 0)
            Ws = np.take_along_axis(W, order, 0)
            c = np.cumsum(Ws, axis=0)
            half = c[-1] / 2
            idx = np.argmax(c >= half[None], axis=0)
            med = Ls[idx, np.arange(L.shape[1])]
            out[self._CHILD] = np.where(c[-1] > 0, med, np.nan)
        self._cache = out
        return out


def align_shoulders(X: np.ndarray) -> np.ndarray:
    """Shoulders (25, 3) moved along the shoulder line so that the spine-shoulder joint lies
    midway between them, the arms with them: the spine shoulder is centred between the
    shoulders on a real body (only the left-right placement is corrected; the shoulders may
    sit lower or further back than the spine shoulder)."""
    X = X.copy()
    line = X[J.ShoulderLeft] - X[J.ShoulderRight]
    n = np.linalg.norm(line)
    if not (np.isfinite(n) and n > 1e-6):
        return X
    u = line / n
    mid = 0.5 * (X[J.ShoulderLeft] + X[J.ShoulderRight])
    shift = u * float((X[J.SpineShoulder] - mid) @ u)
    for side in (
        (J.ShoulderLeft, J.ElbowLeft, J.WristLeft, J.HandLeft, J.HandTipLeft, J.ThumbLeft),
        (J.ShoulderRight, J.ElbowRight, J.WristRight, J.HandRight, J.HandTipRight, J.ThumbRight),
    ):
        X[list(side)] += shift
    return X


def limit_velocity(X: np.ndarray, X_prev: np.ndarray | None, dt: float, max_speed: float):
    """X (25, 3) with every joint's step from X_prev clamped to max_speed * dt."""
    if X_prev is None or dt <= 0:
        return X
    step = X - X_prev
    d = np.linalg.norm(step, axis=-1, keepdims=True)
    lim = max_speed * dt
    scale = np.where(d > lim, lim / np.maximum(d, 1e-12), 1.0)
    out = X_prev + step * scale
    return np.where(np.isfinite(out), out, X)


def facing(X: np.ndarray) -> np.ndarray:
    """Horizontal unit facing direction (..., 3) of skeletons X (..., 25, 3), world y up: the
    normal of the left-to-right line of shoulders and hips (zero if undefined)."""
    lr = (X[..., J.ShoulderLeft, :] - X[..., J.ShoulderRight, :]) + (
        X[..., J.HipLeft, :] - X[..., J.HipRight, :]
    )
    f = np.cross(lr, _UP)
    f[..., 1] = 0.0
    n = np.linalg.norm(f, axis=-1, keepdims=True)
    return np.where(n > 1e-9, f / np.maximum(n, 1e-9), 0.0)


def mirrored_better(X: np.ndarray, reference: np.ndarray, margin: float = 0.6) -> bool:
    """Whether X (25, 3) with left and right swapped fits ``reference`` (25, 3) clearly better
    (its mean distance over the lateral joints below ``margin`` times the unswapped one)."""
    ref = reference[LATERAL]
    d_plain = np.sqrt(((X[LATERAL] - ref) ** 2).sum(-1)).mean()
    d_mirror = np.sqrt(((X[_MIRRORED_LATERAL] - ref) ** 2).sum(-1)).mean()
    return bool(d_mirror < margin * d_plain)
