"""Whether two sensors' streams are offset in time: the lag that best aligns their motion.

Two sensors watching one person see the same motion from different places. The speed of a
joint is the same in every camera frame (|R v| = |v| for a rotation R), so, with no
registration at all, the *speed* of the body's trunk seen by sensor a and by sensor b must
rise and fall together, unless their clocks (or files) are offset. :func:`motion_offset`
resamples both speed signals on one grid and finds the lag of the peak of their normalised
cross-correlation::

    rho(k) = sum_t (a_t - mean a)(b_{t+k} - mean b) / (n sd_a sd_b),   over the common t

with positive k meaning b's events come later on its clock than a's. A person who barely moves
gives no clear peak (``correlation`` low): the check then says it cannot tell, rather than
reporting a lag. What a mesh clock guarantees and what this check is for: docs/clock.md.

Pure numpy; (t_ns, positions) per frame from any source: a recording's frames, NTU files.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from fusionkit.frames import BodyFrame
from fusionkit.skeleton import JointType as J

__all__ = ["MotionOffset", "motion_offset", "trunk_point", "trunk_track"]

#: The joints whose mean is the trunk point tracked (stable, rarely occluded).
_TRUNK = np.array([J.SpineBase, J.SpineMid, J.SpineShoulder])
#: The grid the speeds are compared on (s): the Kinect's frame period.
STEP_S = 1 / 30
#: A correlation peak below this says nothing (a still person, or noise: on a 3 s take of a
#: person who barely moved, aligned streams correlated at -0.4 and a spurious lag reached 0.67).
MIN_CORRELATION = 0.8


@dataclass(frozen=True)
class MotionOffset:
    """b's stream against a's: ``offset_s`` (b's events come this much later on its clock;
    negative: earlier), the peak's ``correlation`` (-1..1), ``overlap_s`` (seconds compared
    at the peak) and ``clear`` (a peak to believe: correlation at least
    :data:`MIN_CORRELATION`)."""

    offset_s: float
    correlation: float
    overlap_s: float

    @property
    def clear(self) -> bool:
        return self.correlation >= MIN_CORRELATION


def trunk_point(frame: BodyFrame) -> np.ndarray:
    """(3,) m: the trunk of the body with the most tracked joints in ``frame`` (NaN where the
    frame has none, or its trunk is not tracked)."""
    best = max(frame.bodies, key=lambda b: int((np.asarray(b.states) > 0).sum()), default=None)
    if best is None:
        return np.full(3, np.nan)
    P = np.asarray(best.positions, dtype=np.float64)[_TRUNK]
    return P.mean(axis=0) if np.isfinite(P).all() else np.full(3, np.nan)


def trunk_track(frames: Iterable[BodyFrame]) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns (N,), trunk positions (N, 3) m) of one sensor's frames (:func:`trunk_point`)."""
    frames = list(frames)
    t = np.array([f.t_capture_ns for f in frames], dtype=np.int64)
    return t, np.array([trunk_point(f) for f in frames], dtype=np.float64).reshape(-1, 3)


def _speed_on_grid(t_ns: np.ndarray, X: np.ndarray, grid_ns: np.ndarray) -> np.ndarray:
    """|dX/dt| (m/s) on ``grid_ns``, from a track resampled linearly (NaN outside it and
    across its gaps), smoothed over 5 samples against the tracker's jitter."""
    ok = np.isfinite(X).all(axis=1)
    out = np.full(len(grid_ns), np.nan)
    if ok.sum() < 3:
        return out
    tt, XX = t_ns[ok], X[ok]
    G = np.stack([np.interp(grid_ns, tt, XX[:, k], left=np.nan, right=np.nan) for k in range(3)], 1)
    # a gap of more than 3 frames is not interpolated across
    gap = np.diff(tt) > 3 * STEP_S * 1e9
    for lo, hi in zip(tt[:-1][gap], tt[1:][gap], strict=True):
        G[(grid_ns > lo) & (grid_ns < hi)] = np.nan
    v = np.linalg.norm(np.diff(G, axis=0), axis=1) / STEP_S
    v = np.concatenate([v, [np.nan]])
    kernel = np.ones(5) / 5
    with np.errstate(invalid="ignore"):
        return (
            np.convolve(np.nan_to_num(v, nan=0.0), kernel, "same")
            / np.convolve(np.isfinite(v).astype(float), kernel, "same")
            * np.where(np.isfinite(v), 1.0, np.nan)
        )


def motion_offset(
    a: tuple[np.ndarray, np.ndarray],
    b: tuple[np.ndarray, np.ndarray],
    max_lag_s: float = 2.0,
    min_overlap_s: float | None = None,
) -> MotionOffset | None:
    """The lag of b's stream against a's (see the module doc) from their trunk tracks
    (:func:`trunk_track`), searched within ``max_lag_s``; a lag counts only where the streams
    overlap by ``min_overlap_s`` (None: half the shorter stream, at least 1 s: a short
    overlap correlates by chance); None when no lag does."""
    (ta, Xa), (tb, Xb) = a, b
    if len(ta) < 3 or len(tb) < 3:
        return None
    if min_overlap_s is None:
        shorter_s = min(ta[-1] - ta[0], tb[-1] - tb[0]) / 1e9
        min_overlap_s = max(1.0, 0.5 * shorter_s)
    step = int(round(STEP_S * 1e9))
    lo, hi = min(ta[0], tb[0]), max(ta[-1], tb[-1])
    grid = np.arange(lo, hi + step, step, dtype=np.int64)
    va, vb = _speed_on_grid(ta, Xa, grid), _speed_on_grid(tb, Xb, grid)
    max_k = int(round(max_lag_s / STEP_S))
    best: MotionOffset | None = None
    for k in range(-max_k, max_k + 1):
        # b shifted by k samples: compare a_t with b_{t+k}
        x = va[max(0, -k) : len(va) - max(0, k)]
        y = vb[max(0, k) : len(vb) - max(0, -k)]
        ok = np.isfinite(x) & np.isfinite(y)
        n = int(ok.sum())
        if n * STEP_S < min_overlap_s:
            continue
        x, y = x[ok] - x[ok].mean(), y[ok] - y[ok].mean()
        sd = float(np.sqrt((x * x).mean() * (y * y).mean()))
        rho = float((x * y).mean() / sd) if sd > 1e-12 else 0.0
        if best is None or rho > best.correlation:
            best = MotionOffset(k * STEP_S, rho, n * STEP_S)
    return best
