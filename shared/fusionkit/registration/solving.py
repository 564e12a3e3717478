"""The periodic solve in three steps, so a service can run the middle one off its event loop.

1. :func:`snapshot` (on the owner's thread): copies of the clouds of every pair with enough
   samples, with each pair's previous transform as the starting point;
2. :meth:`SolveJob.compute` (any thread; pure, touches no registrar state): each pair solved
   (simplified ICP with known correspondences, :func:`~fusionkit.registration.solve.solve_pair`),
   the depth bias pooled over the pairs if so configured, and each pair's depth-corrected
   inliers for the joint refinement;
3. :func:`apply` (on the owner's thread): the solutions into the pairs (a pair reset or
   restarted since the snapshot is left alone), the settled rule, then the transform graph.

Run one after the other they are exactly the former in-place solve.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusionkit.geometry import RigidTransform
from fusionkit.registration.graph import recompose
from fusionkit.registration.solve import (
    PairSolution,
    correct_depth,
    inliers,
    residuals,
    solve_pair,
)
from fusionkit.registration.state import (
    PairState,
    RegistrarSettings,
    RegistrarState,
    quat_delta,
)

__all__ = ["PairInput", "SolveJob", "SolveResult", "snapshot", "apply"]


@dataclass(frozen=True)
class PairInput:
    """One pair's cloud as copied at the snapshot: P, Q (n, 3) m, w (n,), joints (n,),
    t_ns (n,); ``initial`` the pair's previous b2a transform (None: solve from scratch).
    ``pair`` and ``epoch`` say which pair it was: only :func:`apply` reads them, on the
    owner's thread."""

    key: tuple[str, str]
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    t_ns: np.ndarray
    initial: RigidTransform | None
    pair: PairState = field(compare=False, repr=False)
    epoch: int = 0


@dataclass(frozen=True)
class SolveResult:
    """What :meth:`SolveJob.compute` found: per pair key its solution and inlier link
    (P, Q, w depth-corrected), and the depth bias (m, per joint group) in use, or None to keep
    the current one."""

    t_ns: int
    inputs: tuple[PairInput, ...]
    solutions: dict[tuple[str, str], PairSolution]
    links: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]
    depth_bias_m: tuple[float, float, float] | None


@dataclass(frozen=True)
class SolveJob:
    """A snapshot of the pairs to solve at ``t_ns``; :meth:`compute` is pure."""

    t_ns: int
    settings: RegistrarSettings
    pairs: tuple[PairInput, ...]

    def compute(self) -> SolveResult:
        st = self.settings
        mode = {
            "prior": tuple(st.depth_bias_prior_m),
            "pooled": "estimate",
            "per-pair": "estimate",
            "off": "off",
        }[st.depth_bias]
        bias = tuple(st.depth_bias_prior_m) if st.depth_bias == "prior" else None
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
        return SolveResult(self.t_ns, self.pairs, estimates, links, bias)


def pool_depth_bias(st: RegistrarSettings, solutions) -> tuple[float, float, float]:
    """Inverse-variance mean of the pairs' depth-bias estimates and the prior, per group."""
    beta = np.array([st.depth_bias_prior_m, *[s.depth_bias_m for s in solutions]])
    var = np.array([np.square(st.depth_bias_prior_sd_m), *[s.depth_bias_var for s in solutions]])
    w = np.where(np.isfinite(var), 1.0 / var, 0.0)
    pooled = (w * beta).sum(axis=0) / w.sum(axis=0)
    return tuple(float(b) for b in pooled)


def snapshot(state: RegistrarState, t_ns: int) -> SolveJob:
    """Copy what a solve at ``t_ns`` needs: every pair with ``min_samples`` or more."""
    st = state.settings
    ready = [(k, p) for k, p in state.pairs.items() if len(p.cloud) >= st.min_samples]
    pairs = tuple(
        PairInput(
            key,
            pair.cloud.arrays(),
            pair.cloud.times(),
            None if pair.stale else (pair.solution.transform if pair.solution else None),
            pair,
            pair.epoch,
        )
        for key, pair in ready
    )
    return SolveJob(int(t_ns), st, pairs)


def apply(state: RegistrarState, result: SolveResult) -> list[str]:
    """Take a solve's result in and recompose; the sensors whose registration changed."""
    st = state.settings
    if result.depth_bias_m is not None:
        state.depth_bias_m = result.depth_bias_m
    for inp in result.inputs:
        sol, pair = result.solutions.get(inp.key), inp.pair
        if sol is None:
            continue
        if state.pairs.get(inp.key) is not pair or pair.epoch != inp.epoch:
            continue  # reset or restarted (stale) while it was solved: its data are gone
        pair.link = result.links[inp.key]
        pair.stats.solves += 1
        _settle(st, pair, sol)
    return recompose(state, result.t_ns)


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
