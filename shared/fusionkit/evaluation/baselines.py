"""The evaluation's comparisons: how others fuse skeletons, from the sensors' raw bodies.

Each takes the sensors' skeletons of one person at one time (world frame, tracking states) and
returns the fused joints (25, 3), or None when it has nothing to say (NaN joints are excluded
from scoring).

* ``tracked_mean`` — the paper's baseline: the mean of the joints in the *tracked* state.
* ``caon`` — Caon et al. (2011): a weighted average with weights from the tracking state per
  joint (tracked 1, inferred 0.5), times the share of the skeleton's joints tracked.
* ``kitsikidis`` — Kitsikidis et al. (2014): the skeleton with the most tracked joints, its
  untracked joints replaced by the average of the other sensors' tracked samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionkit.skeleton import TrackingState

__all__ = ["BASELINES", "RawObservation", "caon", "kitsikidis", "tracked_mean"]

_TRACKED = int(TrackingState.Tracked)
_INFERRED = int(TrackingState.Inferred)


@dataclass(frozen=True)
class RawObservation:
    sensor_id: str
    positions: np.ndarray  # (25, 3) world
    states: np.ndarray  # (25,)
    errors_cm: np.ndarray  # (25,)


def tracked_mean(obs: list[RawObservation]) -> np.ndarray | None:
    if not obs:
        return None
    P = np.stack([o.positions for o in obs])
    t = np.stack([o.states == _TRACKED for o in obs])
    n = t.sum(0)
    X = np.einsum("sk,skc->kc", t.astype(float), P) / np.maximum(n, 1)[:, None]
    return np.where((n > 0)[:, None], X, np.nan)


def caon(obs: list[RawObservation]) -> np.ndarray | None:
    if not obs:
        return None
    P = np.stack([o.positions for o in obs])
    S = np.stack([o.states for o in obs])
    w = np.where(S == _TRACKED, 1.0, np.where(S == _INFERRED, 0.5, 0.0))
    w = w * (S == _TRACKED).mean(1, keepdims=True)
    tot = w.sum(0)
    X = np.einsum("sk,skc->kc", w, P) / np.maximum(tot, 1e-12)[:, None]
    return np.where((tot > 0)[:, None], X, np.nan)


def kitsikidis(obs: list[RawObservation]) -> np.ndarray | None:
    if not obs:
        return None
    t = np.stack([o.states == _TRACKED for o in obs])
    base = int(np.argmax(t.sum(1)))
    X = obs[base].positions.copy()
    others = [k for k in range(len(obs)) if k != base]
    if others:
        P = np.stack([obs[k].positions for k in others])
        to = t[others]
        n = to.sum(0)
        avg = np.einsum("sk,skc->kc", to.astype(float), P) / np.maximum(n, 1)[:, None]
        replace = ~t[base] & (n > 0)
        X[replace] = avg[replace]
    return X


BASELINES = {"tracked_mean": tracked_mean, "caon": caon, "kitsikidis": kitsikidis}
