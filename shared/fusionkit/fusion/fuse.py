"""The fusion approaches over the two data models (paper, "Data Models", "Fusion Approaches").

Every approach fuses K vectors (joints' positions or bones' direction vectors) observed by up to
S sensors, vectorised over K:

* ``best`` — the vector with the lowest predicted error;
* ``weighted`` — the weighted middle of equation 2, ``V_f = sum(w_i V_i) / sum(w_i)``, with the
  predicted errors normalised and inverted as weights, ``w_i = (e_i / sum e)^-p``;
* ``outlier`` — first leave out vectors predicted worse than a threshold based on the average
  (``factor x median``), take the weighted middle of the rest, leave out those farther from it
  than the average distance (never nearer than a floor, so agreeing sensors all stay), and take
  the weighted middle of what remains.

The joint model fuses absolute positions; the bone model fuses the root and the bone vectors of
the relative skeleton and rebuilds the skeleton from the fused root along the kinematic chain.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fusionkit.skeleton import JOINT_COUNT, PARENTS, ROOT, TOPOLOGICAL_ORDER

__all__ = [
    "ERROR_FLOOR_CM",
    "fuse_bone_model",
    "fuse_joint_model",
    "fuse_vectors",
    "kept_vectors",
]

#: Predicted errors are floored here before inverting them (no sensor is perfect).
ERROR_FLOOR_CM = 0.5
_CHILD = np.array([j for j in range(len(PARENTS)) if PARENTS[j] >= 0])
_PARENT = PARENTS[_CHILD]
#: Bones x joints: +1 at each bone's child joint, -1 at its parent.
_INCIDENCE = np.zeros((len(_CHILD), len(PARENTS)))
_INCIDENCE[np.arange(len(_CHILD)), _CHILD] = 1.0
_INCIDENCE[np.arange(len(_CHILD)), _PARENT] = -1.0
_INCIDENCE.setflags(write=False)
#: (24, 25 * 25): each bone's outer product M_b^T M_b, flattened (the bone model's normal matrix).
_BONE_OUTER = np.einsum("bj,bk->bjk", _INCIDENCE, _INCIDENCE).reshape(len(_CHILD), -1)
_BONE_OUTER.setflags(write=False)
_DIAG = np.arange(len(PARENTS))
#: Each joint's parent, the root its own (so the root's "bone" is the root itself).
_PARENT_OR_SELF = np.where(PARENTS >= 0, PARENTS, np.arange(len(PARENTS)))


def _zero_nan(x: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(x), 0.0, x)


def _inverse_square(err_cm: np.ndarray, scale: float) -> np.ndarray:
    """scale / max(err, floor)^2 where err is finite, else 0 (weights of the bone model)."""
    ok = np.isfinite(err_cm)
    return np.where(ok, scale / np.maximum(np.where(ok, err_cm, 1.0), ERROR_FLOOR_CM) ** 2, 0.0)


def _weighted(
    V: np.ndarray, e: np.ndarray, keep: np.ndarray, power: float
) -> tuple[np.ndarray, np.ndarray]:
    """Equation 2 over the kept vectors: V (S, K, 3), e (S, K) cm, keep (S, K) bool ->
    (fused (K, 3), weights (S, K)).

        w_i = (e_i / sum_j e_j)^-p,   V_f = sum_i w_i V_i / sum_i w_i

    The normalisation by sum_j e_j scales every w_i of a K by the same factor, (sum_j e_j)^p,
    which cancels in V_f: the weights used are w_i = max(e_i, floor)^-p, the same V_f.
    """
    w = np.where(keep, np.maximum(e, ERROR_FLOOR_CM) ** -power, 0.0)
    total = w.sum(0)
    # vectors left out may be NaN (padding, joints no sensor gave): 0 x NaN would poison the sum
    V = np.where(keep[..., None], V, 0.0)
    # V_f = sum_i w_i V_i / sum_i w_i
    F = np.einsum("sk,skc->kc", w, V) / np.maximum(total, 1e-300)[:, None]
    return F, w


def _fused_error(e: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The predicted error (K,) cm of an inverse-variance combination of the kept vectors,
    e (S, K) cm, keep (S, K): e_f = (sum_i e_i^-2)^-1/2 (NaN where none is kept)."""
    inv = np.where(keep, np.maximum(e, ERROR_FLOOR_CM) ** -2.0, 0.0).sum(0)
    return np.where(inv > 0, 1.0 / np.sqrt(np.maximum(inv, 1e-300)), np.nan)


def kept_vectors(
    V: np.ndarray,
    e: np.ndarray,
    valid: np.ndarray,
    approach: str,
    *,
    power: float = 2.0,
    error_factor: float = 2.0,
    min_distance_m: float = 0.03,
) -> np.ndarray:
    """Which of V (S, K, 3), with predicted errors e (S, K) cm, valid (S, K), an approach
    fuses: (S, K) bool. best: the lowest predicted error; weighted: every valid one; outlier:
    those within error_factor x the median predicted error (the best stays), then those no
    farther from the weighted middle than the average (at least min_distance_m; the nearest
    stays)."""
    any_valid = np.any(valid, axis=0)
    best = np.argmin(np.where(valid, e, np.inf), axis=0)
    cols = np.arange(V.shape[1])
    if approach == "best":
        keep = np.zeros_like(valid)
        keep[best, cols] = any_valid
        return keep
    if approach != "outlier":
        return valid
    # 1) predicted errors: leave out those above factor x the median of the valid ones
    keep = valid
    if valid.any():
        med = np.nanmedian(np.where(valid, e, np.nan), axis=0)
        keep = valid & (e <= error_factor * np.nan_to_num(med, nan=np.inf))
        keep[best, cols] |= any_valid  # the best stays
    # 2) positions: leave out those farther from the weighted middle than the average
    M, _ = _weighted(V, e, keep, power)
    d = np.linalg.norm(V - M[None], axis=-1)
    nk = np.maximum(keep.sum(0), 1)
    avg = np.where(keep, d, 0.0).sum(0) / nk
    near = keep & (d <= np.maximum(avg, min_distance_m))
    # the nearest kept one stays, so a K never loses every vector here
    nearest = np.argmin(np.where(keep, d, np.inf), axis=0)
    near[nearest, cols] |= any_valid
    return near


def fuse_vectors(
    V: np.ndarray,
    e: np.ndarray,
    valid: np.ndarray,
    approach: str,
    *,
    power: float = 2.0,
    error_factor: float = 2.0,
    min_distance_m: float = 0.03,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse V (S, K, 3) with predicted errors e (S, K) cm where valid (S, K).

    Returns (fused (K, 3), fused predicted error (K,) cm, contributors (K,) int); a K with no
    valid vector gets NaN and 0.
    """
    # np.any (not valid.any) for its array result type: numpy's stubs type a method reduction
    # over one axis as a scalar or an array
    any_valid = np.any(valid, axis=0)
    if approach == "best":
        best = np.argmin(np.where(valid, e, np.inf), axis=0)
        cols = np.arange(V.shape[1])
        F = V[best, cols]
        fe = np.where(any_valid, e[best, cols], np.nan)
        n = any_valid.astype(np.int64)
    else:
        keep = kept_vectors(
            V,
            e,
            valid,
            approach,
            power=power,
            error_factor=error_factor,
            min_distance_m=min_distance_m,
        )
        F, _ = _weighted(V, e, keep, power)
        fe = _fused_error(e, keep)
        n = keep.sum(0)
    F = np.where(any_valid[:, None], F, np.nan)
    return F, fe, n


def _flat(
    P: np.ndarray, e: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, U, 25, ...) -> (S, U * 25, ...); (S, 25, ...) is one user."""
    S, U = P.shape[0], P.shape[1]
    return P.reshape(S, U * JOINT_COUNT, 3), e.reshape(S, -1), valid.reshape(S, -1)


def _users(
    P: np.ndarray, e: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Add the user axis to single-user input (S, 25, ...) -> (S, 1, 25, ...); the last value
    says whether it was added."""
    if P.ndim == 3:
        return P[:, None], e[:, None], valid[:, None], True
    return P, e, valid, False


def fuse_joint_model(
    P: np.ndarray, e: np.ndarray, valid: np.ndarray, approach: str, **kw: Any
) -> tuple[np.ndarray, ...]:
    """Joint model: absolute positions P (S, [U,] 25, 3) m with errors e (cm) and valid
    (S, [U,] 25) -> positions ([U,] 25, 3) m, fused errors ([U,] 25) cm, contributors
    ([U,] 25); ``kw``: :func:`fuse_vectors`' parameters."""
    P, e, valid, single = _users(P, e, valid)
    U = P.shape[1]
    F, fe, n = fuse_vectors(*_flat(P, e, valid), approach, **kw)
    out = F.reshape(U, JOINT_COUNT, 3), fe.reshape(U, JOINT_COUNT), n.reshape(U, JOINT_COUNT)
    return tuple(a[0] for a in out) if single else out


def fuse_bone_model(
    P: np.ndarray,
    e: np.ndarray,
    valid: np.ndarray,
    approach: str,
    bone_lengths_m: np.ndarray | None = None,
    anchor: str = "all",
    bone_weight: float = 1.0,
    **kw: Any,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bone model: fuse the relative skeleton (the root and the 24 bone vectors).

    P (S, [U,] 25, 3): S sensors' skeletons of U users; e, valid (S, [U,] 25). A bone is valid
    where both its joints are, and is rated by the worse of its two joints' predicted errors.
    bone_lengths_m: ([U,] 25) the length of the bone into each joint (root ignored, NaN:
    unknown) to hold the fused bones to (None: keep the fused lengths).

    anchor="root" rebuilds the skeleton from the fused root along the kinematic chain (the
    paper's relative skeleton). anchor="all" places it by every joint: the least-squares
    skeleton X minimising sum_j a_j |X_j - A_j|^2 + sum_b c_b |X_child - X_parent - B_b|^2 for
    the fused joints A (weights a = fused error^-2) and fused bones B (weights c =
    ``bone_weight`` x bone error^-2): the shape comes from the bones, which a sensor's offset
    (registration, depth) does not move, and the place from all the joints, so errors do not
    add up along the chain.

    Returns (positions ([U,] 25, 3), fused errors ([U,] 25) of each joint's own observations,
    contributors ([U,] 25) to each joint's bone).
    """
    P, e, valid, single = _users(P, e, valid)
    S, U = P.shape[:2]
    J = JOINT_COUNT
    # the relative skeleton: the root as it is, every other joint minus its parent,
    # B_b = X_child - X_parent
    R = P.copy()
    R[:, :, _CHILD] -= P[:, :, _PARENT]
    ve = np.maximum(e, e[:, :, _PARENT_OR_SELF])
    vvalid = valid & valid[:, :, _PARENT_OR_SELF]
    fe = _fused_error(e.reshape(S, -1), valid.reshape(S, -1)).reshape(U, J)
    if anchor == "root":
        F, bone_e, n = fuse_vectors(*_flat(R, ve, vvalid), approach, **kw)
        F, n = F.reshape(U, J, 3), n.reshape(U, J)
    else:  # bones and joints in one call: (S, U, 2 * 25, ...)
        V = np.concatenate([R, P], axis=2).reshape(S, U * 2 * J, 3)
        Ve = np.concatenate([ve, e], axis=2).reshape(S, -1)
        Vv = np.concatenate([vvalid, valid], axis=2).reshape(S, -1)
        F2, e2, n2 = fuse_vectors(V, Ve, Vv, approach, **kw)
        F2, e2 = F2.reshape(U, 2 * J, 3), e2.reshape(U, 2 * J)
        F, A = F2[:, :J], F2[:, J:]
        bone_e, joint_e = e2[:, :J], e2[:, J:]
        n = n2.reshape(U, 2 * J)[:, :J]
    if bone_lengths_m is not None:
        target = np.asarray(bone_lengths_m, dtype=np.float64).reshape(U, J)[:, _CHILD, None]
        Fc = F[:, _CHILD]
        L = np.sqrt((Fc * Fc).sum(-1, keepdims=True))
        ok = (L > 1e-6) & np.isfinite(target)
        # B_b = B_b * l_b / |B_b|: the fused direction at the user's length
        F[:, _CHILD] = np.where(ok, Fc * (np.where(ok, target, 1.0) / np.maximum(L, 1e-9)), Fc)
    if anchor == "root":
        X = np.empty_like(F)
        # X_root = A_root, then X_child = X_parent + B_b down the tree
        X[:, ROOT] = F[:, ROOT]
        for j in TOPOLOGICAL_ORDER[1:]:
            X[:, j] = X[:, PARENTS[j]] + F[:, j]
    else:
        a = _inverse_square(joint_e, 1.0)
        c = _inverse_square(bone_e[:, _CHILD], bone_weight)
        B = _zero_nan(F[:, _CHILD])
        # Least squares, per user: X (25, 3) minimising
        #   sum_j a_j |X_j - A_j|^2 + sum_b c_b |(M X)_b - B_b|^2
        # with M (24, 25) the incidence matrix (+1 at a bone's child, -1 at its parent), so
        # (M X)_b = X_child - X_parent. Setting the gradient to zero, the normal equations
        #   (diag(a) + M^T diag(c) M) X = diag(a) A + M^T diag(c) B
        # (M^T diag(c) M = sum over bones of c_b times the bone's outer product M_b^T M_b;
        # 1e-9 on the diagonal keeps N invertible where a joint has no weight at all)
        N = (c @ _BONE_OUTER).reshape(U, J, J)
        N[:, _DIAG, _DIAG] += a + 1e-9
        rhs = a[:, :, None] * _zero_nan(A) + _INCIDENCE.T @ (c[:, :, None] * B)
        try:
            X = np.linalg.solve(N, rhs)
        except np.linalg.LinAlgError:
            X = A
        X = np.where(np.isfinite(A), X, np.nan)
    return (X[0], fe[0], n[0]) if single else (X, fe, n)
