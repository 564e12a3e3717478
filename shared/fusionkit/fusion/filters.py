"""Filters and kinematic corrections (paper, "Filtering and Optimization").

* :class:`ConstantVelocityKalman` — a Kalman filter per joint coordinate with a constant-velocity
  model (state: position and velocity; white-acceleration process noise), vectorised over joints;
  used on the input skeletons and on the fused output.
* :class:`RandomWalkKalman` — a scalar Kalman filter per value (a random-walk model) for the
  predicted errors used as weights: it keeps weights from jumping between frames.
* :class:`BoneLengths` — the user's bone lengths as a robust running estimate (the median of the
  recent fused lengths, each frame weighted in by its predicted error), after Yeung et al.
* :func:`align_shoulders`, :func:`limit_velocity` — kinematic corrections.
* :func:`facing` — the user's facing direction (for mirroring and back-facing skeletons).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fusionkit.skeleton import BONES, JOINT_COUNT, MIRROR, PARENTS, TOPOLOGICAL_ORDER
from fusionkit.skeleton import JointType as J

__all__ = [
    "BoneLengths",
    "ConstantVelocityKalman",
    "RandomWalkKalman",
    "align_shoulders",
    "facing",
    "limit_velocity",
]

#: Joints that change place when left and right labels are swapped (all but the spine and head).
LATERAL = np.flatnonzero(np.arange(JOINT_COUNT) != MIRROR)
#: The joints that take the lateral joints' places when left and right are swapped.
MIRRORED_LATERAL = MIRROR[LATERAL]


def _subtree(root: int) -> list[int]:
    """A joint and every joint below it in the kinematic tree (an arm from its shoulder)."""
    out = [root]
    for j in TOPOLOGICAL_ORDER:
        if PARENTS[j] in out:
            out.append(j)
    return out


_LEFT_ARM = _subtree(J.ShoulderLeft)
_RIGHT_ARM = _subtree(J.ShoulderRight)


class ConstantVelocityKalman:
    """x' = x + v dt, v' = v + a dt with white acceleration of spectral density ``q``
    (m^2/s^3); measurements of position with standard deviation r (m), per joint.

    Per joint and axis the state is s = [x, v]^T (m, m/s) and, over a step dt,

        F = [[1, dt],       Q = q [[dt^3/3, dt^2/2],       H = [1, 0],   R = r^2
             [0,  1]]              [dt^2/2, dt    ]]

    Shapes: positions (K, 3); the covariance (K, 2, 2) is shared by the three axes (F, Q, H
    and R are the same for x, y and z, so P evolves the same way for each).
    """

    def __init__(self, q: float = 50.0):
        self.q = q
        self.x: np.ndarray | None = None  # (K, 3) positions, m
        self.v: np.ndarray | None = None  # (K, 3) velocities, m/s
        self.P: np.ndarray | None = None  # (K, 2, 2) covariance of [x, v] per joint

    def reset(self) -> None:
        """Forget the state: the next update starts from its measurement."""
        self.x = self.v = self.P = None

    def predict(self, dt: float) -> np.ndarray:
        """The predicted positions (K, 3) m dt s after the last update (no state change):
        x = x + v dt, the position row of F s."""
        if self.x is None or self.v is None:
            raise RuntimeError("ConstantVelocityKalman.predict before the first update")
        return self.x + self.v * dt

    def update(self, z: np.ndarray, r: np.ndarray, dt: float) -> np.ndarray:
        """One predict + update with measurements z (K, 3), sd r (K,) m; returns positions."""
        return ConstantVelocityKalman.update_many([self], z[None], np.asarray(r)[None], [dt])[0]

    @staticmethod
    def update_many(
        filters: Sequence[ConstantVelocityKalman],
        z: np.ndarray,
        r: np.ndarray,
        dt: Sequence[float] | np.ndarray,
    ) -> np.ndarray:
        """``update`` of several filters at once: z (U, K, 3) m, r (U, K) m, dt (U,) s ->
        (U, K, 3) m (one vectorised step over all of them; each keeps its own state and ``q``).

        A joint not measured (z not finite) is only predicted. A filter's first measurement
        (or one of another K) becomes its state: x = z, v = 0, P = diag(r^2, 1 m^2/s^2)."""
        z = np.asarray(z, dtype=np.float64)
        r2 = np.asarray(r, dtype=np.float64) ** 2
        ok = np.all(np.isfinite(z), axis=-1)  # (U, K)
        out = np.empty_like(z)
        live = []
        states: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (x, v, P) of the live
        for u, f in enumerate(filters):
            # x, v and P are set (and reset) together: one None means all are
            if f.x is None or f.v is None or f.P is None or f.x.shape != z[u].shape:
                # first measurement: the state is it
                f.x, f.v = np.where(ok[u][:, None], z[u], 0.0), np.zeros_like(z[u])
                f.P = np.zeros((z.shape[1], 2, 2))
                f.P[:, 0, 0], f.P[:, 1, 1] = r2[u], 1.0
                out[u] = np.where(ok[u][:, None], f.x, np.nan)
            else:
                live.append(u)
                states.append((f.x, f.v, f.P))
        if not live:
            return out
        fl = [filters[u] for u in live]
        x = np.stack([sx for sx, _, _ in states])
        v = np.stack([sv for _, sv, _ in states])
        P = np.stack([sP for _, _, sP in states])
        q = np.array([f.q for f in fl])[:, None]
        t = np.maximum(np.asarray(dt, dtype=np.float64)[live], 1e-4)[:, None]  # (M, 1)
        # Predict, element by element of the symmetric P (p01 = p10):
        #   P = F P F^T + Q
        #   p00 = P00 + 2 dt P01 + dt^2 P11 + q dt^3/3
        #   p01 = P01 + dt P11 + q dt^2/2
        #   p11 = P11 + q dt
        p00 = P[..., 0, 0] + 2 * t * P[..., 0, 1] + t * t * P[..., 1, 1] + q * t**3 / 3
        p01 = P[..., 0, 1] + t * P[..., 1, 1] + q * t**2 / 2
        p11 = P[..., 1, 1] + q * t
        #   x = F x:  x = x + v dt  (v unchanged)
        x = x + v * t[..., None]
        # Update where measured (K = 0 elsewhere, which leaves the prediction):
        #   y = z - H x                  (innovation)
        #   S = H P H^T + R = p00 + r^2  (innovation variance)
        #   K = P H^T S^-1 = [p00, p01]^T / S
        m = ok[live]
        s = p00 + r2[live]
        k0 = np.where(m, p00 / s, 0.0)
        k1 = np.where(m, p01 / s, 0.0)
        innov = np.where(m[..., None], z[live] - x, 0.0)
        #   x = x + K y
        x = x + k0[..., None] * innov
        v = v + k1[..., None] * innov
        #   P = (I - K H) P,  I - K H = [[1 - k0, 0], [-k1, 1]]
        P = np.empty(p00.shape + (2, 2))
        P[..., 0, 0] = (1 - k0) * p00
        P[..., 0, 1] = (1 - k0) * p01
        P[..., 1, 0] = p01 - k1 * p00
        P[..., 1, 1] = p11 - k1 * p01
        for n, f in enumerate(fl):
            f.x, f.v, f.P = x[n], v[n], P[n]
        out[live] = x
        return out


class RandomWalkKalman:
    """x' = x + w, w ~ N(0, q dt); z = x + n, n ~ N(0, r^2): per value, vectorised.

    The Kalman filter with F = H = 1, Q = q dt and R = r^2, on predicted errors: q in cm^2/s,
    r in cm (the values themselves are in cm).
    """

    def __init__(self, q: float = 400.0, r: float = 2.0):
        self.q, self.r = q, r
        self.x: np.ndarray | None = None  # the filtered values, any shape
        self.P: np.ndarray | None = None  # their variances, the same shape

    def update(self, z: np.ndarray, dt: float) -> np.ndarray:
        """One predict + update with values z (any shape; cm) dt s after the last; returns
        the filtered values (a copy). The first z (or one of another shape) becomes the
        state, with variance r^2."""
        z = np.asarray(z, dtype=np.float64)
        # P is None exactly when x is (both are set together)
        if self.x is None or self.P is None or self.x.shape != z.shape:
            self.x, self.P = z.copy(), np.full(z.shape, self.r**2)
            return self.x.copy()
        # predict: x = x, P = P + q dt
        P = self.P + self.q * max(dt, 0.0)
        # update: K = P / (P + r^2), x = x + K (z - x), P = (1 - K) P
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
        """One fused skeleton X (25, 3) with its predicted errors (25,) cm."""
        L, w = BoneLengths.samples(X[None], errors_cm[None])
        self.add_sample(L[0], w[0])

    @staticmethod
    def samples(X: np.ndarray, errors_cm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bone lengths (U, 24) and their weights of skeletons X (U, 25, 3) with errors (U, 25)."""
        P, C = BoneLengths._PARENT, BoneLengths._CHILD
        # L_b = |X_child - X_parent|, rated by the worse of its two joints' predicted errors
        L = np.sqrt(((X[:, C] - X[:, P]) ** 2).sum(-1))
        e = np.maximum(errors_cm[:, C], errors_cm[:, P])
        ok = np.isfinite(L) & np.isfinite(e)
        # w_b = 1 / max(e_b, 0.5 cm)^2, and 0 where L_b or e_b is unknown
        w = np.where(ok, 1.0 / np.maximum(np.where(ok, e, 1.0), 0.5) ** 2, 0.0)
        return np.where(ok, L, 0.0), w

    def add_sample(self, L: np.ndarray, w: np.ndarray) -> None:
        """One frame's bone lengths (24,) m and weights (24,) (see :meth:`samples`)."""
        k = self._n % self.window
        self._L[k], self._W[k] = L, w
        self._n += 1
        if self._n <= self.refresh or self._n % self.refresh == 0:
            self._cache = None

    @property
    def frames(self) -> int:
        """How many frames the estimate holds (at most ``window``)."""
        return min(self._n, self.window)

    def lengths(self) -> np.ndarray:
        """(25,) m: the length of the bone into each joint (see the class docstring).

        Per bone, the weighted median of its n lengths: with the lengths sorted,
        L_(1) <= ... <= L_(n), and C_k = sum_{i <= k} w_(i) their cumulative weights,

            median = L_(k*),  k* = min{k : C_k >= C_n / 2}

        (NaN where C_n = 0: no frame measured the bone).
        """
        if self._cache is not None:
            return self._cache
        out = np.full(JOINT_COUNT, np.nan)
        n = self.frames
        if n:
            L, W = self._L[:n], self._W[:n]
            # sort each bone's lengths, carrying their weights along
            order = np.argsort(L, axis=0)
            Ls = np.take_along_axis(L, order, 0)
            Ws = np.take_along_axis(W, order, 0)
            # C_k, and k*: the first k whose C_k reaches half the total C_n
            c = np.cumsum(Ws, axis=0)
            half = c[-1] / 2
            idx = np.argmax(c >= half[None], axis=0)
            med = Ls[idx, np.arange(L.shape[1])]
            out[self._CHILD] = np.where(c[-1] > 0, med, np.nan)
        self._cache = out
        return out


def align_shoulders(X: np.ndarray) -> np.ndarray:
    """Shoulders of skeletons X (..., 25, 3) moved along the shoulder line so that the spine
    shoulder lies midway between them, the arms with them: the spine shoulder is centred
    between the shoulders on a real body (only the left-right placement is corrected; the
    shoulders may sit lower or further back than the spine shoulder)."""
    X = np.array(X, dtype=np.float64)
    line = X[..., J.ShoulderLeft, :] - X[..., J.ShoulderRight, :]
    n = np.linalg.norm(line, axis=-1, keepdims=True)
    ok = np.isfinite(n) & (n > 1e-6)
    u = np.where(ok, line / np.where(ok, n, 1.0), 0.0)
    mid = 0.5 * (X[..., J.ShoulderLeft, :] + X[..., J.ShoulderRight, :])
    along = np.nan_to_num(((X[..., J.SpineShoulder, :] - mid) * u).sum(-1, keepdims=True))
    shift = u * along
    X[..., _LEFT_ARM, :] += shift[..., None, :]
    X[..., _RIGHT_ARM, :] += shift[..., None, :]
    return X


def limit_velocity(
    X: np.ndarray, X_prev: np.ndarray | None, dt: float | np.ndarray, max_speed: float
) -> np.ndarray:
    """X (..., 25, 3) m with every joint's step from X_prev clamped to max_speed (m/s) * dt
    (dt: s, a number or an array broadcasting against X); X itself without X_prev."""
    if X_prev is None:
        return X
    dt = np.asarray(dt, dtype=np.float64)
    step = X - X_prev
    d = np.linalg.norm(step, axis=-1, keepdims=True)
    lim = max_speed * dt
    scale = np.where((d > lim) & (dt > 0), lim / np.maximum(d, 1e-12), 1.0)
    out = X_prev + step * scale
    return np.where(np.isfinite(out), out, X)


_FACING = np.array([J.ShoulderLeft, J.ShoulderRight, J.HipLeft, J.HipRight])


def facing(X: np.ndarray, nan_as_zero: bool = False) -> np.ndarray:
    """Horizontal unit facing direction (..., 3) of skeletons X (..., 25, 3), world y up: the
    normal of the left-to-right line of shoulders and hips (zero if undefined). nan_as_zero:
    as ``facing(np.nan_to_num(X))``, converting only the four joints it reads."""
    Y = X[..., _FACING, :]
    if nan_as_zero:
        Y = np.nan_to_num(Y)
    lr = (Y[..., 0, :] - Y[..., 1, :]) + (Y[..., 2, :] - Y[..., 3, :])
    # f = lr x up with up = (0, 1, 0): (lr_y 0 - lr_z, 0, lr_x - lr_y 0), written out (np.cross
    # was a tenth of the mirror checks); the lr_y terms, times 0, keep a NaN as the cross did
    zero_y = 0.0 * lr[..., 1]
    f = np.zeros_like(lr)
    f[..., 0] = zero_y - lr[..., 2]
    f[..., 2] = lr[..., 0] - zero_y
    n = np.linalg.norm(f, axis=-1, keepdims=True)
    return np.where(n > 1e-9, f / np.maximum(n, 1e-9), 0.0)
