"""Putting two sensors' observations side by side at one instant, and deciding who is who.

Sensors capture out of phase, so a frame of one sensor is compared with the other sensor's
skeletons linearly interpolated to that frame's capture time (mesh ns) between the frames
before and after it, matched by tracking id. Who is who across the pair is decided by
:func:`match_single` (single-user mode: one skeleton per sensor, or of several the one
clearly tracked best, :func:`performer`),
:func:`match_pose` (bone lengths and the relative-skeleton translation; multi-user) or
:func:`match_position` (once the pair is registered: by root position).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from fusionkit.geometry import RigidTransform
from fusionkit.skeleton import PARENTS, ROOT

__all__ = [
    "Observation",
    "interpolate",
    "match_single",
    "match_pose",
    "match_position",
    "performer",
]

_CHILD = np.flatnonzero(PARENTS >= 0)


@dataclass(frozen=True)
class Observation:
    """What one sensor saw at ``t_ns`` (mesh ns), in its camera frame.

    ids: (B,) tracking ids; positions: (B, 25, 3) m; states: (B, 25) tracking states;
    errors_cm: (B, 25) predicted errors. A marker is an observation of one "joint": (1, 1, 3).
    """

    t_ns: int
    ids: np.ndarray
    positions: np.ndarray
    states: np.ndarray
    errors_cm: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


def interpolate(before: Observation, after: Observation, t_ns: int) -> Observation:
    """The skeletons seen both ``before`` and ``after`` (same tracking id), linearly
    interpolated to ``t_ns`` in [before.t_ns, after.t_ns]; states are the worse of the two and
    errors the larger."""
    span = after.t_ns - before.t_ns
    a = 0.0 if span <= 0 else (t_ns - before.t_ns) / span
    index = {int(i): k for k, i in enumerate(after.ids)}
    pairs = [(k, index[int(i)]) for k, i in enumerate(before.ids) if int(i) in index]
    kb = np.array([p[0] for p in pairs], dtype=np.int64)
    ka = np.array([p[1] for p in pairs], dtype=np.int64)
    return Observation(
        t_ns,
        before.ids[kb],
        (1 - a) * before.positions[kb] + a * after.positions[ka],
        np.minimum(before.states[kb], after.states[ka]),
        np.maximum(before.errors_cm[kb], after.errors_cm[ka]),
    )


#: A skeleton is the performer among several a sensor sees when it has at least this many
#: joints tracked ...
PERFORMER_MIN_TRACKED = 20
#: ... and this many more than every other: the SDK's "ghost" bodies (a reflection or a chair
#: far off, about half their joints inferred) beside a person it tracks whole.
PERFORMER_MARGIN = 6


def performer(obs: Observation) -> int | None:
    """The one skeleton of ``obs``, or among several the one clearly tracked best (see
    :data:`PERFORMER_MIN_TRACKED`, :data:`PERFORMER_MARGIN`); None when none stands out."""
    if len(obs) == 1:
        return 0
    if len(obs) == 0:
        return None
    tracked = (np.asarray(obs.states) >= 2).sum(axis=1)  # TrackingState.Tracked
    order = np.argsort(tracked)[::-1]
    best, second = int(tracked[order[0]]), int(tracked[order[1]])
    if best >= PERFORMER_MIN_TRACKED and best - second >= PERFORMER_MARGIN:
        return int(order[0])
    return None


def match_single(src: Observation, dst: Observation) -> list[tuple[int, int]]:
    """Single-user mode: the one skeleton of each (of a sensor that sees several, the one
    tracked clearly best: :func:`performer`), or no match (the frame is ignored) when a
    sensor sees several of which none stands out."""
    i, j = performer(src), performer(dst)
    return [] if i is None or j is None else [(i, j)]


def _bone_lengths(positions: np.ndarray) -> np.ndarray:
    return np.linalg.norm(positions[..., _CHILD, :] - positions[..., PARENTS[_CHILD], :], axis=-1)


def match_pose(
    src: Observation,
    dst: Observation,
    translation_m,
    *,
    bone_tolerance_m: float = 0.03,
    max_translation_m: float = 0.02,
) -> list[tuple[int, int]]:
    """Multi-user matching without a registration (paper, "User and Marker Handling").

    Two skeletons are the same user when their bone lengths agree (mean absolute difference
    at most ``bone_tolerance_m``) and their relative skeletons fit with a translation of at
    most ``max_translation_m``; ``translation_m(i, j)`` computes the latter (the filter's).
    Each skeleton joins at most one pair (an assignment on the translation).
    """
    if not len(src) or not len(dst):
        return []
    diff = np.abs(_bone_lengths(src.positions)[:, None] - _bone_lengths(dst.positions)[None])
    cost = np.full((len(src), len(dst)), np.inf)
    for i, j in zip(*np.nonzero(diff.mean(axis=-1) <= bone_tolerance_m), strict=True):
        t = translation_m(int(i), int(j))
        if t <= max_translation_m:
            cost[i, j] = t
    return _assign(cost)


def match_position(
    src: Observation, dst: Observation, src2dst: RigidTransform, *, max_distance_m: float = 0.3
) -> list[tuple[int, int]]:
    """Registered pair: the same user when the roots lie within ``max_distance_m`` under the
    registration (an assignment on the distance)."""
    if not len(src) or not len(dst):
        return []
    roots = src2dst.apply(src.positions[:, ROOT])
    d = np.linalg.norm(roots[:, None] - dst.positions[None, :, ROOT], axis=-1)
    return _assign(np.where(d <= max_distance_m, d, np.inf))


def _assign(cost: np.ndarray) -> list[tuple[int, int]]:
    finite = np.isfinite(cost)
    if not finite.any():
        return []
    rows, cols = linear_sum_assignment(np.where(finite, cost, 1e9))
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if finite[i, j]]
