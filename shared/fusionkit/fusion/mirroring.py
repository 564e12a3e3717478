"""Which skeletons the SDK mirrored, and which sensors see a user from behind.

The Kinect SDK does not tell a user's back from their front: past some 150-170 degrees from
facing the sensor it fits a frontal body to the back, left and right swapped (the paper, sec.
4). A mirrored skeleton therefore always faces its own sensor, within a few tens of degrees;
a plain one may face anywhere up to that angle. The per-skeleton state follows the user's
prediction (:func:`mirrored`); :func:`impossible_mirrors` finds labellings that break the
SDK's rule, which is how a user's track that began mirrored (one sensor, from behind, with no
one to disagree) is found and turned round.

Arrays are per frame over users: (S, U, ...) for up to S observations of U users, ``real``
(S, U) marking the observations that exist; positions in the world (m), y up.
"""

from __future__ import annotations

import numpy as np

from fusionkit.fusion.filters import LATERAL, MIRRORED_LATERAL, facing
from fusionkit.skeleton import JointType as J

__all__ = ["back_facing", "impossible_mirrors", "mirrored"]

_TORSO = np.array([J.SpineBase, J.SpineMid, J.SpineShoulder])


def mirrored(P, E, real, ref, has_ref, prior, margin: float = 0.6) -> np.ndarray:
    """(S, U) which observations the SDK mirrored.

    The SDK mirrors a skeleton for a whole episode, so each skeleton keeps its state
    (``prior`` (S, U): 1 mirrored, 0 plain, -1 not seen before) until the evidence is clear:
    for a user with a prediction (``ref`` (U, 25, 3), ``has_ref`` (U,)), a skeleton flips when
    it fits the prediction clearly better the other way round (mean distance over the lateral
    joints below ``margin`` times the other's); an unclear frame (a turn, a fast limb, a
    prediction off) keeps the state, where a per-frame vote would fall back to "plain" and the
    user's track would then follow the mirrored skeleton. A skeleton not seen before of a new
    user seen by several sensors is mirrored when its facing is against the facing the sensors
    agree on (weighted by their predicted errors E (S, U, 25) cm)."""
    r = ref[None, :, LATERAL]
    d_plain = np.sqrt(((P[:, :, LATERAL] - r) ** 2).sum(-1)).mean(-1)
    d_mirror = np.sqrt(((P[:, :, MIRRORED_LATERAL] - r) ** 2).sum(-1)).mean(-1)
    was = prior == 1
    # keep the state unless the other labelling is clearly better
    flip = np.where(was, d_plain < margin * d_mirror, d_mirror < margin * d_plain)
    swap = real & np.where(has_ref[None], was ^ flip, was)
    new = ~has_ref & (real.sum(0) >= 2)
    if new.any():
        F = facing(P, nan_as_zero=True)  # (S, U, 3)
        w = np.where(
            real, 1.0 / np.maximum(np.where(real[..., None], E, 1.0).mean(-1), 0.5) ** 2, 0.0
        )
        consensus = (F * w[..., None]).sum(0)
        against = np.einsum("suk,uk->su", F, consensus) < 0
        swap |= real & new[None] & (prior < 0) & against
    return swap


def impossible_mirrors(P, real, sensor_pos, swap, limit_deg: float = 70.0) -> np.ndarray:
    """(2, U) per user, how many of its observations break the SDK's rule [under the
    labelling ``swap`` (S, U), under its opposite].

    A skeleton labelled mirrored must face its own sensor (raw facing of P (S, U, 25, 3) within
    ``limit_deg`` of the horizontal direction to ``sensor_pos`` (S, U, 3)); one that does not
    is a side or back view the SDK left plain. A track that began mirrored labels the side
    views mirrored to fit; its opposite labelling breaks nothing, since a plain skeleton may
    face anywhere. Skeletons with no clear facing count for neither."""
    centre = np.nan_to_num(P[:, :, _TORSO].mean(2))
    cos, clear = _facing_cos(facing(P, nan_as_zero=True), centre, sensor_pos)
    away = real & clear & (cos < np.cos(np.radians(limit_deg)))
    return np.stack([(away & swap).sum(0), (away & ~swap).sum(0)])


def back_facing(P, real, ref, has_ref, sensor_pos, limit_deg: float) -> np.ndarray:
    """(S, U) observations whose sensor sees the user from behind: the angle between the
    user's facing and the direction to the sensor above ``limit_deg``."""
    with np.errstate(invalid="ignore"):
        mean = np.nanmean(np.where(real[..., None, None], P, np.nan), axis=0)
    X = np.where(has_ref[:, None, None], ref, mean)  # (U, 25, 3)
    centre = np.nan_to_num(X[:, _TORSO].mean(1))
    cos, clear = _facing_cos(facing(X, nan_as_zero=True), centre, sensor_pos)
    return real & clear & (cos < np.cos(np.radians(limit_deg)))


def _facing_cos(f, centre, sensor_pos) -> tuple[np.ndarray, np.ndarray]:
    """(S, U) cosine of the angle between a facing f and the horizontal direction from the
    body's centre to its sensor (f, centre (S, U, 3) or (U, 3); sensor_pos (S, U, 3)), and
    whether both are defined (the sensor not above the centre, the facing not zero)."""
    d = sensor_pos - centre
    d[..., 1] = 0.0
    n = np.linalg.norm(d, axis=-1)
    cos = (d * f).sum(-1) / np.maximum(n, 1e-9)
    return cos, (n > 1e-6) & np.any(f != 0, axis=-1)
