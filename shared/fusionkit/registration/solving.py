"""The periodic solve in three steps, so a service can run the middle one off its event loop.

1. :func:`snapshot` (on the owner's thread): copies of the clouds of every pair with enough
   samples, with each pair's previous transform as the starting point;
2. :meth:`SolveJob.compute` (any thread; pure, touches no registrar state): each pair solved
   (simplified ICP with known correspondences, :func:`~fusionkit.registration.solve.solve_pair`),
   the depth bias pooled over the pairs if so configured, and each pair's depth-corrected
   inliers for the joint refinement;
3. :func:`apply` (on the owner's thread): the solutions into the pairs (a pair reset or
   restarted since the snapshot is left alone), the settled rule, then the transform graph.

The joint refinement of the graph (over every registered pair's inliers: the costly part) is
done in step 2 on a shadow copy of the state and reused in step 3 when its inputs are the same
(nothing changed meanwhile), else done again there. Run one after the other the steps compute
exactly what the former in-place solve did.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import cast

import numpy as np

from fusionkit.geometry import RigidTransform
from fusionkit.registration.cloud import PairCloud
from fusionkit.registration.graph import Refinement, recompose
from fusionkit.registration.solve import (
    PairSolution,
    correct_depth,
    float3,
    inliers,
    residuals,
    solve_pair,
)
from fusionkit.registration.state import (
    PairState,
    PairStats,
    RegistrarSettings,
    RegistrarState,
    quat_delta,
)

__all__ = ["PairInput", "SolveJob", "SolveResult", "snapshot", "apply"]


@dataclass(frozen=True)
class PairInput:
    """One pair's cloud as copied at the snapshot: P, Q (n, 3) m, w (n,), joints (n,),
    t_ns (n,); ``initial`` the pair's previous b2a transform (None: solve from scratch).
    ``generation`` and ``epoch`` say which pair's data they were."""

    key: tuple[str, str]
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    t_ns: np.ndarray
    initial: RigidTransform | None
    generation: int
    epoch: int


@dataclass(frozen=True)
class SolveResult:
    """What :meth:`SolveJob.compute` found: per pair key its solution and inlier link
    (P, Q, w depth-corrected), the depth bias (m, per joint group) in use, or None to keep
    the current one, and the joint refinement that applying them will need (if it fits)."""

    t_ns: int
    inputs: tuple[PairInput, ...]
    solutions: dict[tuple[str, str], PairSolution]
    links: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]
    depth_bias_m: tuple[float, float, float] | None
    refinement: Refinement | None = None


@dataclass(frozen=True)
class SolveJob:
    """A snapshot of the pairs to solve at ``t_ns``; :meth:`compute` is pure. ``shadow``: a
    copy of the registrar's state without the clouds, on which compute applies its result to
    do the joint refinement (the costly part of recomposing) off the owner's thread. A job is
    computed once."""

    t_ns: int
    settings: RegistrarSettings
    pairs: tuple[PairInput, ...]
    shadow: RegistrarState | None = field(default=None, compare=False, repr=False)

    def compute(self) -> SolveResult:
        st = self.settings
        # The settings type promises three numbers; tuple() keeps a caller's list a tuple.
        prior = cast("tuple[float, float, float]", tuple(st.depth_bias_prior_m))
        modes: dict[str, str | tuple[float, float, float]] = {
            "prior": prior,
            "pooled": "estimate",
            "per-pair": "estimate",
            "off": "off",
        }
        mode = modes[st.depth_bias]
        bias = prior if st.depth_bias == "prior" else None
        estimates: dict[tuple[str, str], PairSolution] = {}
        for p in self.pairs:
            try:
                estimates[p.key] = solve_pair(
                    *p.arrays,
                    initial=p.initial,
                    source=p.key[1],
                    target=p.key[0],
                    depth_bias=mode,
                    t_ns=p.t_ns,
                )
            except ValueError:
                continue
        if st.depth_bias == "pooled" and estimates:
            bias = pool_depth_bias(st, estimates.values())
            for p in self.pairs:
                if p.key in estimates:
                    estimates[p.key] = solve_pair(
                        *p.arrays,
                        initial=estimates[p.key].transform,
                        source=p.key[1],
                        target=p.key[0],
                        depth_bias=bias,
                    )
        links = {}
        for p in self.pairs:
            sol = estimates.get(p.key)
            if sol is None:
                continue
            P, Q, w, joints = p.arrays
            P, Q = (
                correct_depth(P, joints, sol.depth_bias_m),
                correct_depth(Q, joints, sol.depth_bias_m),
            )
            keep = inliers(residuals(sol.transform.rotation, sol.transform.translation, P, Q), w)
            links[p.key] = (P[keep], Q[keep], w[keep])
        result = SolveResult(self.t_ns, self.pairs, estimates, links, bias)
        if self.shadow is None or not st.joint_refinement:
            return result
        done: list[Refinement] = []
        apply(self.shadow, result, record=done)
        return replace(result, refinement=done[0] if done else None)


def pool_depth_bias(
    st: RegistrarSettings, solutions: Iterable[PairSolution]
) -> tuple[float, float, float]:
    """Inverse-variance mean of the pairs' depth-bias estimates and the prior, per group."""
    beta = np.array([st.depth_bias_prior_m, *[s.depth_bias_m for s in solutions]])
    var = np.array([np.square(st.depth_bias_prior_sd_m), *[s.depth_bias_var for s in solutions]])
    w = np.where(np.isfinite(var), 1.0 / var, 0.0)
    pooled = (w * beta).sum(axis=0) / w.sum(axis=0)
    return float3(pooled)


def snapshot(state: RegistrarState, t_ns: int) -> SolveJob:
    """Copy what a solve at ``t_ns`` needs: every pair with ``min_samples`` or more (at most
    ``solve_samples`` of its pairs, a uniform sample)."""
    st = state.settings
    ready = [(k, p) for k, p in state.pairs.items() if len(p.cloud) >= st.min_samples]
    pairs = tuple(
        PairInput(
            key,
            *pair.cloud.sample(st.solve_samples),  # a fuller cloud: a uniform sample of it
            None if pair.stale else (pair.solution.transform if pair.solution else None),
            pair.generation,
            pair.epoch,
        )
        for key, pair in ready
    )
    return SolveJob(int(t_ns), st, pairs, _shadow(state))


class _Count:
    """Stands in for a cloud in a shadow state: only its size is read there."""

    def __init__(self, n: int) -> None:
        self._n = n

    def __len__(self) -> int:
        return self._n


def _shadow(state: RegistrarState) -> RegistrarState:
    """A copy of what solving and recomposing read (not the clouds, histories or counters)."""
    shadow = RegistrarState(state.settings)
    shadow.main_sensor, shadow.user_mode, shadow.frozen = (
        state.main_sensor,
        state.user_mode,
        state.frozen,
    )
    shadow.pairs = {
        # A stand-in, typed as the cloud it replaces: the shadow only reads len(cloud).
        k: replace(
            p, cloud=cast(PairCloud, _Count(len(p.cloud))), recent=deque(), stats=PairStats()
        )
        for k, p in state.pairs.items()
    }
    shadow.fixed, shadow.restored = dict(state.fixed), dict(state.restored)
    shadow.current = dict(state.current)
    return shadow


def apply(
    state: RegistrarState, result: SolveResult, record: list[Refinement] | None = None
) -> list[str]:
    """Take a solve's result in and recompose; the sensors whose registration changed.
    record: gets the joint refinement done (see :class:`~.graph.Refinement`)."""
    st = state.settings
    if result.depth_bias_m is not None:
        state.depth_bias_m = result.depth_bias_m
    for inp in result.inputs:
        sol, pair = result.solutions.get(inp.key), state.pairs.get(inp.key)
        if (
            sol is None
            or pair is None
            or (pair.generation, pair.epoch) != (inp.generation, inp.epoch)
        ):
            continue  # reset or restarted (stale) while it was solved: its data are gone
        pair.link = result.links[inp.key]
        pair.stats.solves += 1
        _settle(st, pair, sol)
    return recompose(state, result.t_ns, result.refinement, record)


def _settle(st: RegistrarSettings, pair: PairState, sol: PairSolution) -> None:
    """A pair counts as settled when two solves in a row agree and the cloud is good enough;
    once settled it stays so until stale or reset."""
    prev, pair.solution = pair.solution, sol
    if prev is None:
        pair.settled = False
    elif not pair.settled:
        d_deg, d_m = quat_delta(prev.transform, sol.transform)
        pair.settled = (
            d_deg < st.stable_deg
            and d_m < st.stable_m
            and sol.inliers >= st.registered_samples
            and sol.rms_m <= st.max_rms_m
            and not sol.diversity.poor
        )
    if pair.settled:
        pair.stale = False
