"""The periodic solve of a pair's point cloud (a simplified ICP) and its quality measures.

Correspondences are known, so each ICP iteration is one weighted Kabsch fit; what iterates is
the choice of inliers: pairs farther apart under the current estimate than a robust bound
(``reject_k`` robust standard deviations, clamped to ``[reject_floor_m, reject_cap_m]``) are
left out of the next fit, until the inlier set stops changing.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusionkit.geometry import RigidTransform, kabsch
from fusionkit.skeleton import JOINT_COUNT, JointType

__all__ = [
    "DEPTH_GROUPS",
    "Diversity",
    "PairSolution",
    "solve_pair",
    "diversity",
    "residuals",
    "correct_depth",
    "inliers",
    "refine_jointly",
    "float3",
]

_J = JointType
#: Joints grouped by the body's thickness there, for the depth bias (0 trunk, 1 girdle,
#: 2 limbs); index JOINT_COUNT is a marker, whose depth is measured at its centre (no bias).
DEPTH_GROUPS = np.full(JOINT_COUNT + 1, 2, dtype=np.int64)
DEPTH_GROUPS[[_J.SpineBase, _J.SpineMid, _J.SpineShoulder, _J.Neck, _J.Head]] = 0
DEPTH_GROUPS[[_J.ShoulderLeft, _J.ShoulderRight, _J.HipLeft, _J.HipRight]] = 1
DEPTH_GROUPS[JOINT_COUNT] = -1
DEPTH_GROUPS.setflags(write=False)
_TORSO = (int(_J.SpineBase), int(_J.SpineMid))


def float3(values: Iterable[float]) -> tuple[float, float, float]:
    """``values`` as three floats (an extent, a depth bias per joint group); ValueError unless
    there are exactly three."""
    v = [float(x) for x in values]
    if len(v) != 3:
        raise ValueError(f"expected 3 numbers, got {len(v)}")
    return v[0], v[1], v[2]


@dataclass(frozen=True)
class Diversity:
    """How well a cloud constrains a rigid fit.

    extent_m: (3,) principal standard deviations of the target-frame points, descending (m).
    floor_cells: how many 0.5 m floor cells the user's root visited.
    poor: too few places or too flat a cloud for a well-constrained rotation.
    """

    extent_m: tuple[float, float, float]
    floor_cells: int
    poor: bool


@dataclass(frozen=True)
class PairSolution:
    """A solved pair: ``transform`` maps the source camera to the target camera.

    rms_m: RMS residual of the inliers; inliers / samples: pairs used / pairs in the cloud.
    depth_bias_m: (3,) the depth bias of trunk, girdle and limb joints used (m);
    depth_bias_var: (3,) its variance when estimated here (m^2; inf when given or unknown).
    """

    transform: RigidTransform
    rms_m: float
    inliers: int
    samples: int
    diversity: Diversity
    depth_bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    depth_bias_var: tuple[float, float, float] = (np.inf, np.inf, np.inf)


def residuals(R: np.ndarray, t: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Distances (n,) between ``R p + t`` and ``q`` (m)."""
    return np.linalg.norm(P @ R.T + t - Q, axis=1)


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    """The weighted median of x (n,) with weights w (n,) >= 0: the first sorted x_(k) whose
    cumulative weight C_k = sum_{i <= k} w_(i) reaches half the total, C_k >= C_n / 2."""
    order = np.argsort(x)
    c = np.cumsum(w[order])
    return float(x[order][np.searchsorted(c, 0.5 * c[-1])])


def diversity(
    Q: np.ndarray,
    joints: np.ndarray,
    *,
    min_floor_cells: int = 3,
    min_depth_extent_m: float = 0.1,
    floor_cell_m: float = 0.5,
) -> Diversity:
    """Diversity of a cloud's target points Q (n, 3) with their joint ids (n,).

    Floor cells count where the user's lower torso (spine base and mid) has been, or where
    markers have been; the floor is taken as the camera's x-z plane (a Kinect is mounted
    roughly level).
    """
    if len(Q) < 3:
        return Diversity((0.0, 0.0, 0.0), 0, True)
    ev = np.linalg.eigvalsh(np.cov(Q.T))[::-1]
    extent = float3(np.sqrt(max(v, 0.0)) for v in ev)
    where = np.isin(joints, (*_TORSO, JOINT_COUNT))
    floor = Q[where][:, [0, 2]]
    cells = len(np.unique(np.floor(floor / floor_cell_m).astype(np.int64), axis=0))
    poor = cells < min_floor_cells or extent[2] < min_depth_extent_m
    return Diversity(extent, int(cells), bool(poor))


def correct_depth(P: np.ndarray, joints: np.ndarray, beta) -> np.ndarray:
    """Points P (n, 3) m of joints (n,) moved away from the camera by the depth bias beta (3,)
    m of their group (markers stay): p' = p + beta_g p / |p|, along the viewing ray."""
    groups = DEPTH_GROUPS[np.asarray(joints, dtype=np.int64)]
    beta = np.asarray(beta, dtype=np.float64)
    shift = np.where(groups >= 0, beta[np.maximum(groups, 0)], 0.0)[:, None]
    return P + shift * P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-9)


def inliers(
    r: np.ndarray,
    w: np.ndarray,
    current: np.ndarray | None = None,
    *,
    reject_k: float = 3.0,
    reject_floor_m: float = 0.04,
    reject_cap_m: float = 0.25,
) -> np.ndarray:
    """Pairs whose residual r (n,) is within ``reject_k`` robust standard deviations of the
    inliers ``current`` (all if None), the bound clamped to [reject_floor_m, reject_cap_m]."""
    cur = np.ones(len(r), dtype=bool) if current is None else current
    # robust standard deviation: sigma = 1.4826 median(r) (1.4826 x the median absolute
    # deviation is a normal distribution's sigma; residuals are distances, deviations from 0)
    sigma = 1.4826 * _weighted_median(r[cur], w[cur])
    # inlier where r_i <= clip(k sigma, floor, cap)
    return r <= np.clip(reject_k * sigma, reject_floor_m, reject_cap_m)


def refine_jointly(
    links: list[tuple[str, str, np.ndarray, np.ndarray, np.ndarray]],
    initial: dict[str, RigidTransform],
    fixed: set[str],
    *,
    rounds: int = 10,
) -> dict[str, RigidTransform]:
    """All sensors' transforms to the world at once, from every pair's inlier cloud.

    Chaining uses one path per sensor; this uses every pair: it minimises the weighted sum of
    squared distances in the world between all corresponding points, by block coordinate
    descent (each round re-fits one sensor at a time by Kabsch against the others' current
    estimates). links: (a, b, P in b's frame (n, 3), Q in a's frame (n, 3), w (n,)).
    initial: sensor -> sensor2world starting estimates (sensors without one are left out);
    fixed: sensors not moved (the main sensor, frozen ones). Returns the refined transforms.
    """
    T = dict(initial)
    movable = sorted(s for s in T if s not in fixed)
    for _ in range(rounds):
        for s in movable:
            src, dst, ws = [], [], []
            for a, b, P, Q, w in links:
                if s == b and a in T:
                    src.append(P)
                    dst.append(T[a].apply(Q))
                    ws.append(w)
                elif s == a and b in T:
                    src.append(Q)
                    dst.append(T[b].apply(P))
                    ws.append(w)
            if not src:
                continue
            R, t = kabsch(np.concatenate(src), np.concatenate(dst), np.concatenate(ws))
            T[s] = RigidTransform(R, t, T[s].source, T[s].target)
    return T


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices (n, 3, 3) of vectors (n, 3): skew(v) @ u = v x u."""
    z = np.zeros(len(v))
    return np.stack(
        [
            np.stack([z, -v[:, 2], v[:, 1]], -1),
            np.stack([v[:, 2], z, -v[:, 0]], -1),
            np.stack([-v[:, 1], v[:, 0], z], -1),
        ],
        axis=1,
    )


#: Pairs per chunk of the normal equations: their per-pair terms are (chunk, 9, 9) floats,
#: 2.6 MB at 4096, where the whole cloud at once took 26 MB at 40,000 pairs and set the
#: registrar's memory (issue 17's soak: the allocator keeps what a peak once took).
_NORMAL_CHUNK = 4096


def _block_normal_equations(R, P, Q, w, groups, rays_p, rays_q, block, n_blocks: int):
    """The depth-bias model's normal equations linearised at R, summed per time block:
    (sum_i w_i A_i^T A_i (n_blocks, 9, 9), sum_i w_i A_i^T b_i (n_blocks, 9)) over the pairs
    i of each block (``block``: (n,) ids in [0, n_blocks)); A_i, b_i as in :func:`_depth_bias`.
    Computed a chunk of pairs at a time so that memory does not grow with the cloud."""
    AtA_b = np.zeros((n_blocks, 9, 9))
    Atb_b = np.zeros((n_blocks, 9))
    for lo in range(0, len(P), _NORMAL_CHUNK):
        part = slice(lo, lo + _NORMAL_CHUNK)
        RP, g = P[part] @ R.T, groups[part]
        ok = g >= 0
        A = np.zeros((len(RP), 3, 9))
        A[:, :, :3] = -_skew(RP)
        A[np.flatnonzero(ok), :, 3 + g[ok]] = rays_p[part][ok] @ R.T - rays_q[part][ok]
        A[:, :, 6:] = np.eye(3)
        b = Q[part] - RP
        wp = w[part]
        np.add.at(AtA_b, block[part], np.einsum("n,nki,nkj->nij", wp, A, A))
        np.add.at(Atb_b, block[part], np.einsum("n,nki,nk->ni", wp, A, b))
    return AtA_b, Atb_b


def _depth_bias(R, P, Q, w, groups, rays_p, rays_q, blocks, steps: int = 6) -> tuple | None:
    """Depth bias per group and its variance, (3,) each, fitted jointly with the rotation.

    Model: a joint reported ``beta_g`` closer to the camera along its viewing ray than it is,
    ``q + beta rq = R (p + beta rp) + t``. Gauss-Newton from the rotation R: each step solves
    the linearised problem in (rotation increment, beta, t) at once; fitting beta with R held
    fixed would let the rotation absorb part of the bias and underestimate it.
    How well beta is determined depends on how much the pair's viewing rays vary: for two
    sensors facing each other the rays are nearly opposite everywhere, so a bias is a
    constant shift, indistinguishable from the translation; for a user who stayed in a few
    places it is barely determined. The variance is a delete-one-block jackknife over time
    blocks (``blocks``: (n,) ids), since a sensor's errors are correlated over time and the
    textbook variance of the fit would be far too optimistic. None with fewer than 5 blocks
    or 50 joints of a group.
    """
    ok = groups >= 0
    counts = np.bincount(groups[ok], minlength=3)
    ids, block = np.unique(blocks, return_inverse=True)
    if (counts < 50).any() or len(ids) < 5:
        return None
    # Each Gauss-Newton step linearises the model at the current R: with the rotation
    # increment exp([d]x) R ~ (I + [d]x) R and d x (R p) = -[R p]x d,
    #   q - R p = -[R p]x d + beta_g (R rp - rq) + t
    # i.e. A x = b per joint, x = (d (3,), beta (3,), t (3,)), A (3, 9), b = q - R p, solved by
    # the weighted normal equations (sum_i w_i A_i^T A_i) x = sum_i w_i A_i^T b_i
    x = np.zeros(9)
    for _ in range(steps):
        AtA_b, Atb_b = _block_normal_equations(R, P, Q, w, groups, rays_p, rays_q, block, len(ids))
        AtA, Atb = AtA_b.sum(axis=0), Atb_b.sum(axis=0)
        try:
            x = np.linalg.solve(AtA, Atb)
        except np.linalg.LinAlgError:
            return None
        # R = exp([d]x) R
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ R
        if np.linalg.norm(x[:3]) < 1e-7:
            break
    # delete-one-block jackknife: the normal equations without block i's sums give x_(-i),
    #   var(beta) = (k - 1) / k sum_i (beta_(-i) - mean beta_(-.))^2
    try:
        loo = np.linalg.solve(AtA[None] - AtA_b, (Atb[None] - Atb_b)[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return None
    k = len(ids)
    beta_loo = loo[:, 3:6]
    var = (k - 1) / k * ((beta_loo - beta_loo.mean(axis=0)) ** 2).sum(axis=0)
    return x[3:6], np.maximum(var, 1e-12)


def solve_pair(
    P: np.ndarray,
    Q: np.ndarray,
    w: np.ndarray,
    joints: np.ndarray,
    *,
    initial: RigidTransform | None = None,
    source: str = "source",
    target: str = "target",
    reject_k: float = 3.0,
    reject_floor_m: float = 0.04,
    reject_cap_m: float = 0.25,
    iterations: int = 10,
    depth_bias: str | tuple[float, float, float] = "estimate",
    t_ns: np.ndarray | None = None,
    block_s: float = 2.0,
) -> PairSolution:
    """Solve ``source2target`` from the cloud P (n, 3) -> Q (n, 3), weights w (n,).

    joints: (n,) joint ids (JOINT_COUNT for a marker). initial: the current registration,
    used to choose the first inliers (else all pairs). depth_bias: how much closer to the
    camera than the true joint a sensor reports a joint, per joint group (a time-of-flight
    camera sees the body's surface, not the joint inside it); left uncorrected, it shifts a
    translation along the viewing directions by a few centimetres. ``"estimate"``: each
    Kabsch fit alternates with a linear fit of the bias; a 3-tuple (m): correct by this
    bias (e.g. one pooled over better-conditioned pairs); ``"off"``: no correction.
    t_ns: (n,) when each pair was seen, for the bias's variance (blocks of ``block_s``);
    without it every 600 consecutive pairs form a block.
    Raises ValueError when fewer than 3 usable pairs remain.
    """
    n = len(P)
    groups = DEPTH_GROUPS[np.asarray(joints, dtype=np.int64)]
    rays_p = P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-9)
    rays_q = Q / np.maximum(np.linalg.norm(Q, axis=1, keepdims=True), 1e-9)
    estimate = isinstance(depth_bias, str) and depth_bias == "estimate"
    if isinstance(depth_bias, str) and depth_bias not in ("estimate", "off"):
        raise ValueError(f"depth_bias: expected 'estimate', 'off' or 3 numbers, got {depth_bias!r}")
    beta = np.zeros(3) if isinstance(depth_bias, str) else np.asarray(depth_bias, float)
    beta_var = np.full(3, np.inf)
    P0, Q0 = P, Q
    if t_ns is None:
        blocks = np.arange(n) // 600
    else:
        blocks = (np.asarray(t_ns, dtype=np.int64) - int(np.min(t_ns))) // int(block_s * 1e9)

    def corrected(beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return correct_depth(P0, joints, beta), correct_depth(Q0, joints, beta)

    if beta.any():
        P, Q = corrected(beta)
    if initial is not None:
        R, t = initial.rotation, initial.translation
        inl = residuals(R, t, P, Q) <= reject_cap_m
    else:
        inl = np.ones(n, dtype=bool)
    if inl.sum() < 3:
        inl = np.ones(n, dtype=bool)
    for _ in range(iterations):
        R, t = kabsch(P[inl], Q[inl], w[inl])
        if estimate:
            fit = _depth_bias(
                R, P0[inl], Q0[inl], w[inl], groups[inl], rays_p[inl], rays_q[inl], blocks[inl]
            )
            if fit is not None:
                beta, beta_var = np.clip(fit[0], -0.05, 0.08), fit[1]
                P, Q = corrected(beta)
                R, t = kabsch(P[inl], Q[inl], w[inl])
        r = residuals(R, t, P, Q)
        new = inliers(
            r, w, inl, reject_k=reject_k, reject_floor_m=reject_floor_m, reject_cap_m=reject_cap_m
        )
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    # rms = sqrt(sum w_i r_i^2 / sum w_i) over the inliers
    r = residuals(R, t, P[inl], Q[inl])
    rms = float(np.sqrt(np.average(r**2, weights=w[inl])))
    return PairSolution(
        RigidTransform(R, t, source, target),
        rms,
        int(inl.sum()),
        n,
        diversity(Q0[inl], joints[inl]),
        float3(beta),
        float3(beta_var),
    )
