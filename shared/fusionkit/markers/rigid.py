"""Rigid bodies from fused markers (paper, "Rigid Body Tracking").

A rigid body is n > 2 markers; each marker has n - 1 connections to the others, and every
connection's length differs from every other one's by at least the matching threshold, so a
marker is known by its connections alone (:func:`check_definition` refuses a definition that
breaks this, naming the two connections). Bodies must also tell apart from each other: no
three markers of one body may form the triangle of three markers of another.

Per frame (:meth:`RigidBodyTracker.solve`) for every body, with D the fused markers' distances:

1. every fused pair (a, c) with |D[a, c] - d_ij| < threshold is a candidate for connection
   (i, j), its deviation kept (the paper's confidence);
2. hypotheses: the body's markers of the last frame where they still agree (fused marker ids
   are stable), and every triangle of the definition matched by three fused markers whose
   three distances all match; each extended to the body's other markers by the fused marker
   with all its connections to the assigned ones. The best hypothesis has the most markers,
   then is the last frame's, then has the least deviation; at least three markers;
3. bodies claim markers in order of confidence; a body whose markers another body claimed is
   solved again without them, so two bodies never share (or swap) a marker;
4. the pose by weighted Kabsch (as :func:`fusionkit.geometry.kabsch`, weights 1 / e^2 of the
   markers' predicted errors) of the definition onto the fused markers, batched over bodies.

A body of n >= 4 markers keeps its identity and pose through the loss of any one marker (three
markers still have two connections each); a body of 3 needs all three.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from itertools import combinations

import numpy as np
import numpy.typing as npt

from fusionkit.geometry import kabsch_many, matrix_to_quat

__all__ = [
    "MAX_BODY_MARKERS",
    "NAME_RE",
    "RigidBodyDefinition",
    "RigidBodyPose",
    "RigidBodyTracker",
    "check_definition",
    "check_distinct_bodies",
    "off_line_m",
    "random_definition",
]

#: A body has at most this many markers.
MAX_BODY_MARKERS = 16
#: A body's name: a single key chunk (``{p}/fused/rigid/{name}``), the mesh's id rule.
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
#: Predicted errors are floored here before they weight a marker (cm): as the marker fusion's
#: (0.5 cm, the skeletons', weighed a marker rated 0.2 cm like one rated 0.5; simulated rig,
#: seeds 0-2: orientation 1.28 / 2.20 / 2.55 -> 1.17 / 2.15 / 2.51 degrees).
_ERROR_FLOOR_CM = 0.1


@dataclass(frozen=True, eq=False)
class RigidBodyDefinition:
    """A rigid body: ``name`` (the mesh's id rule) and ``points`` (n, 3) m, its markers in
    the body frame with their centroid at the origin (the body's position is that point; its
    orientation is the identity in the pose it was defined in)."""

    name: str
    points: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or NAME_RE.fullmatch(self.name) is None:
            raise ValueError(
                f"name: invalid body name {self.name!r}; a name is 1-64 characters of "
                "A-Z a-z 0-9 _ . - starting with a letter or digit"
            )
        P = np.array(self.points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ValueError(f"{self.name}: markers: expected shape (n, 3), got {P.shape}")
        if not 3 <= len(P) <= MAX_BODY_MARKERS:
            raise ValueError(
                f"{self.name}: a rigid body has 3..{MAX_BODY_MARKERS} markers, got {len(P)}"
            )
        if not np.all(np.isfinite(P)) or np.abs(P).max() > 10.0:
            raise ValueError(f"{self.name}: markers: expected finite metres within 10 m")
        P = P - P.mean(0)
        P.setflags(write=False)
        object.__setattr__(self, "points", P)

    @classmethod
    def from_markers(cls, name: str, positions: npt.ArrayLike) -> RigidBodyDefinition:
        """A body from markers seen now (n, 3) m in the world: centred, orientation as held."""
        return cls(name, np.asarray(positions, dtype=np.float64))

    @property
    def n(self) -> int:
        return len(self.points)

    def distances(self) -> np.ndarray:
        """(n, n) the connections' lengths (m), 0 on the diagonal."""
        P = self.points
        return np.linalg.norm(P[:, None] - P[None], axis=-1)

    def connections(self) -> list[tuple[int, int, float]]:
        """Every connection (i, j, length m), i < j, shortest first."""
        d = self.distances()
        return sorted(
            ((i, j, float(d[i, j])) for i, j in combinations(range(self.n), 2)), key=lambda c: c[2]
        )


def check_definition(defn: RigidBodyDefinition, threshold_m: float) -> None:
    """ValueError naming the two connections when any two of ``defn``'s differ by less than
    ``threshold_m`` (or a connection is shorter than it: two markers in one place)."""
    conns = defn.connections()
    if conns[0][2] < threshold_m:
        i, j, d = conns[0]
        raise ValueError(
            f"{defn.name}: markers {i} and {j} are {d * 100:.1f} cm apart, closer than the "
            f"matching threshold {threshold_m * 100:.1f} cm"
        )
    for (i, j, a), (k, m, b) in zip(conns, conns[1:], strict=False):
        if b - a < threshold_m:
            raise ValueError(
                f"{defn.name}: ambiguous distances: connection {i}-{j} ({a * 100:.2f} cm) and "
                f"{k}-{m} ({b * 100:.2f} cm) differ by {(b - a) * 100:.2f} cm, less than the "
                f"matching threshold {threshold_m * 100:.1f} cm; move a marker"
            )
    # the orientation needs markers off a line: all of them, and for n >= 4 every n - 1 (the
    # body is meant to keep its pose through the loss of any one marker)
    subsets = [tuple(range(defn.n))]
    if defn.n >= 4:
        subsets += [tuple(k for k in range(defn.n) if k != gone) for gone in range(defn.n)]
    for sub in subsets:
        off = off_line_m(defn.points[list(sub)])
        if off < threshold_m:
            which = "its markers" if len(sub) == defn.n else f"markers {list(sub)}"
            raise ValueError(
                f"{defn.name}: {which} lie within {off * 100:.2f} cm (rms) of a line, less "
                f"than the matching threshold {threshold_m * 100:.1f} cm: the turn about that "
                "line is ill-determined; move a marker off the line"
            )


def off_line_m(points: np.ndarray) -> float:
    """How far (m, rms) the points (k, 3) lie from their best line: sqrt((s_2^2 + s_3^2) / k)
    with s the singular values of the centred points (0 for collinear points, whose turn
    about that line no fit can tell)."""
    P = np.asarray(points, dtype=np.float64)
    s = np.linalg.svd(P - P.mean(0), compute_uv=False)
    return math.sqrt(float(np.sum(s[1:] ** 2)) / len(P))


def _triangles(defn: RigidBodyDefinition) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    d = defn.distances()
    return [
        (t, np.sort([d[t[0], t[1]], d[t[0], t[2]], d[t[1], t[2]]]))
        for t in combinations(range(defn.n), 3)
    ]


def check_distinct_bodies(
    defn: RigidBodyDefinition, others: Iterable[RigidBodyDefinition], threshold_m: float
) -> None:
    """ValueError naming both bodies when three markers of ``defn`` form, within the threshold,
    the triangle of three markers of another body (three markers identify a body, so the two
    could be taken for each other)."""
    mine = _triangles(defn)
    for other in others:
        if other.name == defn.name:
            continue
        for t, s in mine:
            for u, r in _triangles(other):
                if np.all(np.abs(s - r) < threshold_m):
                    raise ValueError(
                        f"{defn.name}: markers {t} form the triangle of {other.name}'s markers "
                        f"{u} (sides {', '.join(f'{x * 100:.1f}' for x in s)} cm): the bodies "
                        "could be taken for each other; move a marker"
                    )


@dataclass(frozen=True)
class RigidBodyPose:
    """One body in one frame.

    position (3,) m: the body's origin in the world; orientation (4,) unit quaternion (w, x,
    y, z), body -> world; error_cm: fused predicted error; marker_ids (n,) the fused marker id
    of each definition marker (-1: not seen); confidence: 1 - (the larger of the rms deviation
    of the matched connections and the fit's rms residual) / threshold, in [0, 1];
    residual_cm: rms distance of the used markers from the fitted definition.
    """

    name: str
    position: np.ndarray
    orientation: np.ndarray
    error_cm: float
    marker_ids: np.ndarray
    confidence: float
    residual_cm: float

    @property
    def markers_used(self) -> int:
        return int((self.marker_ids >= 0).sum())


@dataclass(frozen=True)
class _Match:
    body: int
    index: np.ndarray  # (n,) fused marker index per definition marker, -1 not matched
    rms_dev: float
    agree: int = 0  # markers it shares with the body's last frame

    @cached_property
    def used(self) -> int:  # cached: the claims sort the matches by it again and again
        return int((self.index >= 0).sum())


class _Connections:
    """Which fused marker pairs have which connection of a body: for the body's connection
    (i, j), ``edge(i, j)[a, c]`` says |D[a, c] - d_ij| < threshold (a for i, c for j)."""

    def __init__(self, d: np.ndarray, D: np.ndarray, thr: float):
        n = len(d)
        iu, ju = np.triu_indices(n, 1)
        # dev[c, a, b] = |D[a, b] - d_c|: how far fused pair (a, b) is from connection c
        self.dev = np.abs(D[None] - d[iu, ju][:, None, None])
        self.E = self.dev < thr
        self.index = np.zeros((n, n), dtype=np.int64)
        self.index[iu, ju] = self.index[ju, iu] = np.arange(len(iu))

    def edge(self, i: int | np.integer, j: int | np.integer) -> np.ndarray:
        c = self.E[self.index[i, j]]
        return c if i < j else c.T

    def deviation(self, i: int | np.integer, j: int | np.integer) -> np.ndarray:
        c = self.dev[self.index[i, j]]
        return c if i < j else c.T


def _extend(d: np.ndarray, D: np.ndarray, thr: float, index: np.ndarray) -> np.ndarray:
    """The hypothesis ``index`` (n,) (fused marker per definition marker, -1 none) with every
    missing definition marker given the free fused marker that has its connections to all the
    assigned ones (the smallest summed deviation), where there is one."""
    index = index.copy()
    for m in np.flatnonzero(index < 0):
        have = np.flatnonzero(index >= 0)
        # dev[x, i] = |D[x, a_i] - d_mi|: fused marker x as m, against each assigned marker
        dev = np.abs(D[:, index[have]] - d[m, have][None])
        ok = (dev < thr).all(1)
        ok[index[have]] = False
        if ok.any():
            index[m] = int(np.argmin(np.where(ok, dev.sum(1), np.inf)))
    return index


def _rms(d: np.ndarray, D: np.ndarray, index: np.ndarray) -> float:
    """The rms deviation (m) of the assigned markers' distances from their connections."""
    used = np.flatnonzero(index >= 0)
    a = index[used]
    err = D[a[:, None], a[None]] - d[used[:, None], used[None]]
    np.fill_diagonal(err, 0.0)
    k = len(used)
    # each connection is in err twice (symmetric), the k diagonal zeros not at all
    return math.sqrt(float(np.sum(err * err)) / max(k * (k - 1), 1))


def _consistent(
    d: np.ndarray, D: np.ndarray, thr: float | np.ndarray, index: np.ndarray
) -> np.ndarray:
    """``index`` with the marker that breaks most connections dropped until all agree (within
    ``thr``, m, or per fused pair (N, N))."""
    index = index.copy()
    tol = np.broadcast_to(np.asarray(thr, dtype=np.float64), D.shape)
    while True:
        used = np.flatnonzero(index >= 0)
        a = index[used]
        bad = (
            np.abs(D[a[:, None], a[None]] - d[used[:, None], used[None]])
            >= tol[a[:, None], a[None]]
        )
        np.fill_diagonal(bad, False)
        if not bad.any():
            return index
        index[used[int(np.argmax(bad.sum(1)))]] = -1


def _identify(
    d: np.ndarray,
    D: np.ndarray,
    thr: float,
    prior: np.ndarray,
    max_per_triangle: int = 8,
    hold: np.ndarray | None = None,
) -> tuple[np.ndarray, float, int]:
    """Definition distances d (n, n), fused distances D (N, N) (inf on the diagonal and for
    markers not allowed), prior (n,) last frame's fused index per marker (-1: none) ->
    (index (n,) per definition marker, -1 unmatched; rms connection deviation m; how many
    markers it shares with ``prior``).

    Hypotheses: last frame's markers where they still agree (within ``hold`` (N, N) m per
    fused pair where given: the body's identity is known from the stable fused ids, so a marker
    rated poor may be further off than a new body's would be), then every triangle of the
    definition matched by three fused markers (the pairs with connection (i, j), then a third
    with (i, k) and (j, k): ``max_per_triangle`` of them, least deviation first), each extended
    to the body's other markers (:func:`_extend`). The best has the most markers, then shares
    the most with last frame's, then has the least rms deviation. No triangle is tried when last
    frame's markers all still agree; triangles stop once a hypothesis has every marker.
    """
    n, N = len(d), len(D)
    none = np.full(n, -1)
    if N < 3:
        return none, math.inf, 0

    def key(h: np.ndarray) -> tuple[int, int, float]:
        return int((h >= 0).sum()), int(((h == prior) & (h >= 0)).sum()), -_rms(d, D, h)

    best: tuple[int, int, float] = (0, 0, -math.inf)
    best_index = none
    if (prior >= 0).sum() >= 3:
        kept = _consistent(d, D, thr if hold is None else hold, prior)
        if (kept >= 0).sum() >= 3:
            best_index = _extend(d, D, thr, kept)
            best = key(best_index)
            # last frame's markers all still agree (and any back in view are added): the body
            if best[0] == n or best[1] >= int((prior >= 0).sum()):
                return best_index, -best[2], best[1]
    cn = _Connections(d, D, thr)
    for i, j, k in combinations(range(n), 3):
        a, c = np.nonzero(cn.edge(i, j))
        if not len(a):
            continue
        third = cn.edge(i, k)[a] & cn.edge(j, k)[c]  # (P, N)
        p, e = np.nonzero(third)
        if not len(p):
            continue
        dev = (
            cn.deviation(i, j)[a[p], c[p]]
            + cn.deviation(i, k)[a[p], e]
            + cn.deviation(j, k)[c[p], e]
        )
        for q in np.argsort(dev)[:max_per_triangle]:
            h = none.copy()
            h[[i, j, k]] = a[p[q]], c[p[q]], e[q]
            h = _extend(d, D, thr, h)
            k_h = key(h)
            if k_h > best:
                best, best_index = k_h, h
        if best[0] == n:
            break
    if best[0] < 3:
        return none, math.inf, 0
    return best_index, -best[2], best[1]


class RigidBodyTracker:
    """Rigid bodies over time from fused markers (see the module docstring).

    definitions: the bodies (checked with :func:`check_definition` and
    :func:`check_distinct_bodies` against ``threshold_m``). Not thread-safe.
    """

    def __init__(self, definitions: Iterable[RigidBodyDefinition] = (), threshold_m: float = 0.015):
        self.threshold_m = threshold_m
        self._defs: tuple[RigidBodyDefinition, ...] = ()
        self._d: list[np.ndarray] = []
        self._last: dict[str, np.ndarray] = {}  # name -> fused marker id per definition marker
        # (body, markers seen) -> off_line_m of those definition markers: a property of the
        # definition, not of the frame
        self._off: dict[tuple[int, bytes], float] = {}
        self.set_definitions(definitions, threshold_m)

    @property
    def definitions(self) -> tuple[RigidBodyDefinition, ...]:
        return self._defs

    def set_definitions(
        self, definitions: Iterable[RigidBodyDefinition], threshold_m: float | None = None
    ) -> None:
        """New bodies and/or threshold (ValueError naming the body that breaks a rule; the old
        ones stay then). A body kept by name keeps its last assignment."""
        thr = self.threshold_m if threshold_m is None else threshold_m
        if isinstance(thr, bool) or not isinstance(thr, (int, float)) or not 0.001 <= thr <= 0.1:
            raise ValueError(f"rigid_threshold_m: expected 0.001 <= threshold <= 0.1, got {thr!r}")
        defs = tuple(definitions)
        names = [b.name for b in defs]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"bodies: duplicate names {sorted(dup)}")
        for k, b in enumerate(defs):
            check_definition(b, thr)
            check_distinct_bodies(b, defs[:k], thr)
        self._defs, self.threshold_m = defs, float(thr)
        self._d = [b.distances() for b in defs]
        self._off = {}
        self._last = {
            b.name: self._last[b.name]
            for b in defs
            if b.name in self._last and len(self._last[b.name]) == b.n
        }

    def solve(
        self, ids: npt.ArrayLike, positions: npt.ArrayLike, errors_cm: npt.ArrayLike
    ) -> list[RigidBodyPose]:
        """The bodies found among the fused markers ids (N,), positions (N, 3) m, errors_cm
        (N,), in definition order; a body not found is left out (its last assignment is
        forgotten)."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        X = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        e = np.asarray(errors_cm, dtype=np.float64).reshape(-1)
        if not (len(ids) == len(X) == len(e)):
            raise ValueError(f"fused markers: {len(ids)} ids, {len(X)} positions, {len(e)} errors")
        if not self._defs:
            return []
        D = np.linalg.norm(X[:, None] - X[None], axis=-1)
        np.fill_diagonal(D, np.inf)
        row_of = {int(i): r for r, i in enumerate(ids)}
        priors = [
            np.array([row_of.get(int(i), -1) for i in self._last.get(b.name, np.full(b.n, -1))])
            for b in self._defs
        ]
        thr = self.threshold_m
        # a body kept from the last frame holds a connection within thr + 2 sqrt(e_a^2 + e_c^2)
        # of its two markers' predicted errors (at most twice thr): one far marker seen by a
        # single sensor (1-2 cm off, rated so) does not lose a body whose ids say it is the same
        ef = np.where(np.isfinite(e), e, 10.0) / 100.0
        hold = thr + np.minimum(2.0 * np.sqrt(ef[:, None] ** 2 + ef[None] ** 2), thr)
        claimed = np.zeros(len(ids), dtype=bool)
        pending = [
            _Match(k, *_identify(self._d[k], D, thr, priors[k], hold=hold))
            for k in range(len(self._defs))
        ]
        found: dict[int, _Match] = {}
        while pending:
            # the most markers, then the most kept from the last frame, then the smallest
            # deviation claims first
            pending.sort(key=lambda m: (-m.used, -m.agree, m.rms_dev))
            best = pending.pop(0)
            if best.used < 3:
                break
            idx = best.index[best.index >= 0]
            if self._off_line(best.body, best.index >= 0) < thr:
                continue  # markers on a line (3 of 5, say): no orientation, no pose
            if claimed[idx].any():
                # solve it again without the markers other bodies claimed
                Dk = D.copy()
                Dk[claimed] = np.inf
                Dk[:, claimed] = np.inf
                prior = np.where(
                    (priors[best.body] >= 0) & ~claimed[np.maximum(priors[best.body], 0)],
                    priors[best.body],
                    -1,
                )
                pending.append(
                    _Match(best.body, *_identify(self._d[best.body], Dk, thr, prior, hold=hold))
                )
                continue
            claimed[idx] = True
            found[best.body] = best
        self._last = {}
        matched = []
        for k, b in enumerate(self._defs):
            m = found.get(k)
            if m is not None:
                self._last[b.name] = np.where(m.index >= 0, ids[np.maximum(m.index, 0)], -1)
                matched.append((b, m))
        return self._poses(matched, ids, X, e)

    def _off_line(self, body: int, seen: np.ndarray) -> float:
        """:func:`off_line_m` of ``body``'s definition markers ``seen`` (n,) bool, cached."""
        key = (body, np.packbits(seen).tobytes())
        off = self._off.get(key)
        if off is None:
            off = self._off[key] = off_line_m(self._defs[body].points[seen])
        return off

    def _poses(
        self,
        matched: list[tuple[RigidBodyDefinition, _Match]],
        ids: np.ndarray,
        X: np.ndarray,
        e: np.ndarray,
    ) -> list[RigidBodyPose]:
        """Every found body's pose: the weighted Kabsch fit of :func:`fusionkit.geometry.kabsch`
        (see there for the derivation), batched over the bodies (padded to the most markers,
        a marker not used weighing 0)."""
        if not matched:
            return []
        # the bodies padded to the most markers (B, M): a marker not used weighs 0
        B, M = len(matched), max(b.n for b, _ in matched)
        P, Q = np.zeros((B, M, 3)), np.zeros((B, M, 3))
        used = np.zeros((B, M), dtype=bool)
        ea = np.ones((B, M))
        for k, (b, m) in enumerate(matched):
            seen = m.index >= 0
            used[k, : b.n] = seen
            P[k, : b.n][seen] = b.points[seen]
            Q[k, : b.n][seen] = X[m.index[seen]]
            ek = e[m.index[seen]]
            ea[k, : b.n][seen] = np.maximum(np.where(np.isfinite(ek), ek, 10.0), _ERROR_FLOOR_CM)
        # weights w_i = 1 / e_i^2 (inverse variance), normalised: sum w_i = 1
        inv = np.where(used, ea**-2.0, 0.0)
        Rs, t = kabsch_many(P, Q, inv / inv.sum(1, keepdims=True))
        quats = matrix_to_quat(Rs)
        res = np.linalg.norm(np.einsum("bij,bmj->bmi", Rs, P) + t[:, None] - Q, axis=-1)
        residual_cm = np.sqrt((np.where(used, res, 0.0) ** 2).sum(1) / used.sum(1)) * 100.0
        # e_f^2 = (sum_i e_i^-2)^-1 + residual^2: the markers' combined error and the misfit
        error_cm = np.sqrt(1.0 / inv.sum(1) + residual_cm**2)
        out = []
        for k, (b, m) in enumerate(matched):
            marker_ids = np.where(m.index >= 0, ids[np.maximum(m.index, 0)], -1).astype(np.int64)
            # the worse of the connections' rms deviation and the fit's rms residual, against
            # the threshold: the distances can agree while the shape does not (a mirror image)
            misfit = max(m.rms_dev, float(residual_cm[k]) / 100.0)
            confidence = float(np.clip(1.0 - misfit / self.threshold_m, 0.0, 1.0))
            out.append(
                RigidBodyPose(
                    b.name,
                    t[k],
                    quats[k],
                    float(error_cm[k]),
                    marker_ids,
                    confidence,
                    float(residual_cm[k]),
                )
            )
        return out


def _margin(defn: RigidBodyDefinition, others: Iterable[RigidBodyDefinition]) -> float:
    """How far (m) ``defn`` is from breaking a rule: the smallest of its shortest connection,
    its smallest gap between two connections, how far (rms) its markers (and any n - 1 of
    them, n >= 4) are off a line and, against every other body, the smallest
    largest side difference between a triangle of each."""
    lengths = [c[2] for c in defn.connections()]
    out = min(lengths[0], float(np.diff(lengths).min()) if len(lengths) > 1 else math.inf)
    n = defn.n
    sets = [range(n)] + ([[k for k in range(n) if k != g] for g in range(n)] if n >= 4 else [])
    out = min(out, min(off_line_m(defn.points[list(s)]) for s in sets))
    mine = np.stack([s for _, s in _triangles(defn)])
    for other in others:
        theirs = np.stack([s for _, s in _triangles(other)])
        out = min(out, float(np.abs(mine[:, None] - theirs[None]).max(-1).min()))
    return out


def random_definition(
    rng: np.random.Generator,
    name: str,
    n: int,
    *,
    size_m: float = 0.15,
    others: Iterable[RigidBodyDefinition] = (),
    margin_m: float = 0.03,
    tries: int = 5000,
) -> RigidBodyDefinition:
    """A random body of n markers within +-size_m that keeps every rule by ``margin_m``
    (connections' gaps and triangles against ``others`` at least that far apart): random
    points, then a hill climb moving one marker at a time. For simulated props, tests and
    benchmarks; ValueError when ``tries`` steps do not get there."""
    others = list(others)
    P = rng.uniform(-size_m, size_m, (n, 3))
    score, stuck = _margin(RigidBodyDefinition(name, P), others), 0
    for _ in range(tries):
        if score >= margin_m:
            return RigidBodyDefinition(name, P)
        if stuck > 200:  # a local optimum: start again elsewhere
            P = rng.uniform(-size_m, size_m, (n, 3))
            score, stuck = _margin(RigidBodyDefinition(name, P), others), 0
        Q = P.copy()
        k = rng.integers(n)
        Q[k] = np.clip(Q[k] + rng.normal(0.0, size_m / 6, 3), -size_m, size_m)
        s = _margin(RigidBodyDefinition(name, Q), others)
        stuck = 0 if s > score else stuck + 1
        if s >= score:
            P, score = Q, s
    raise ValueError(f"{name}: no body of {n} markers within {size_m} m kept a {margin_m} m margin")
