"""BVH of the Kinect skeleton: a hierarchy with one user's bone lengths, and per fused frame one
line of channel values that puts every bone where the fused skeleton has it.

The file (read back by :mod:`fusionkit.formats.bvh`, and by Blender's importer)::

    ROOT SpineBase        OFFSET 0 0 0, CHANNELS 6 Xposition Yposition Zposition
                                                   Zrotation Xrotation Yrotation
      JOINT SpineMid ...  OFFSET = bone length x rest direction, CHANNELS 3 Zrotation Xrotation
                                                                           Yrotation

* Units: metres (positions, offsets), degrees (rotations). World axes: the fused frame's, the
  main sensor's Kinect camera space (x to the camera's left, y up, z away from the camera).
* Rotations: ONE Euler order for every joint, ``Zrotation Xrotation Yrotation``: the joint's
  local rotation is ``R = Rz @ Rx @ Ry`` (intrinsic Z, X', Y''; scipy ``"ZXY"``), the order
  the CMU files and the reader use; a point ``p`` of a joint's frame sits at
  ``offset + R @ p`` in its parent's frame. Angles are unwrapped frame to frame (a turn past
  180 degrees continues to 190, not -170; of the two angle triples of one rotation the one
  nearest the previous frame's is written), so curves stay continuous.
* Rest pose (all channels 0): a T-pose facing +z, x the person's left, y up; every offset is
  the user's bone length along that bone's rest direction (:data:`REST_DIRECTIONS`). A
  T-pose facing +z therefore gives all-zero rotations; the same person facing the camera
  (facing -z) turns the root 180 degrees about y.
* Branch joints. A BVH joint's one rotation aims all its children, but the fused skeleton's
  children of one joint move independently (the hips of the torso, the shoulders of the neck,
  the thumb of the hand). So every Kinect joint with several children aims its own rotation at
  one (SpineBase -> SpineMid, SpineShoulder -> Neck, Wrist -> Hand) and takes its twist from a
  second direction (hip to hip, shoulder to shoulder, wrist to thumb); each other child hangs
  from a zero-offset *branch joint* named ``<Parent>_<Child>`` (``SpineBase_HipLeft``) with a
  rotation of its own. The 25 Kinect joints keep their SDK names; 6 branch joints are added.
* Twist: a joint aimed at one child takes the shortest rotation from its rest direction to the
  bone (no twist about the bone: positions cannot tell it). The leaf joints (Head, HandTip,
  Thumb, Foot) carry channels held at 0 and an End Site half their bone long.
* What it reproduces: the root position and every bone's direction exactly (to the 4 written
  decimals). Bone *lengths* are the skeleton's fixed offsets, so a joint sits where the fused
  skeleton has it up to the difference of the fused bone lengths from the user's estimate,
  summed along its chain (exact for a skeleton of constant bone lengths).
* Bone lengths: :func:`estimate_bone_lengths`, the median over the frames given of every bone's
  finite lengths; a bone never seen takes :data:`DEFAULT_BONE_LENGTHS`. The rotations do not
  depend on them (they come from bone directions), and an offset always prints in the same
  width (lengths within :data:`BONE_LENGTH_RANGE`), so a capture can rewrite the hierarchy
  with better lengths in place, its size unchanged, while lines are appended.
* A bone the frame cannot give (a NaN joint at either end, or a degenerate twist) holds its
  previous local rotation (identity before any), counted in :attr:`BvhEncoder.held`; a NaN root
  holds the previous root position.
* ``Frames:`` is written as a fixed-width field (:data:`FRAMES_FIELD_WIDTH` characters, the
  number padded with spaces), so a capture can rewrite it in place as lines are appended.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusionkit.skeleton import JOINT_COUNT, JOINT_NAMES, PARENTS, ROOT, JointType

__all__ = [
    "BvhEncoder",
    "DEFAULT_BONE_LENGTHS",
    "EULER_ORDER",
    "FRAMES_FIELD_WIDTH",
    "KinectBvhSkeleton",
    "REST_DIRECTIONS",
    "bvh_header",
    "bvh_text",
    "estimate_bone_lengths",
    "frame_bone_lengths",
    "median_bone_lengths",
    "frames_field",
    "frames_field_offset",
    "motion_lines",
]

J = JointType
#: The Euler order of every rotation channel (scipy's intrinsic sequence; the channels are
#: written in this order: Zrotation Xrotation Yrotation).
EULER_ORDER = "ZXY"
_ROT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
_POS_CHANNELS = ("Xposition", "Yposition", "Zposition")
#: Characters of the number in the ``Frames:`` line (padded with spaces).
FRAMES_FIELD_WIDTH = 10
_POSITION_FMT = "%.5f"  # metres: 0.01 mm
_ANGLE_FMT = "%.4f"  # degrees: 1e-4 deg is 2 micrometres at 1 m


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _mirrored(left: dict) -> dict[int, tuple[float, float, float]]:
    """``{left joint: (x, y, z)}`` and the right joints' mirror images (x negated)."""
    out = {}
    for j, (x, y, z) in left.items():
        out[int(j)] = (x, y, z)
        out[int(JointType[JOINT_NAMES[j].replace("Left", "Right")])] = (-x, y, z)
    return out


def _table(values: dict[int, tuple[float, float, float]] | dict[int, float], width: int):
    out = np.zeros((JOINT_COUNT, width) if width > 1 else JOINT_COUNT)
    for j, v in values.items():
        out[j] = _unit(v) if width > 1 else v
    out += 0.0  # no -0.0 (a mirrored zero): offsets print as 0.00000
    out.setflags(write=False)
    return out


#: (25, 3) unit direction of the bone ending at each joint (parent -> joint) in the rest pose,
#: in the rest frame (x the person's left, y up, z forward); the root's row is 0.
REST_DIRECTIONS: np.ndarray = _table(
    {
        J.SpineMid: (0, 1, 0),
        J.SpineShoulder: (0, 1, 0),
        J.Neck: (0, 1, 0),
        J.Head: (0, 1, 0),
        **_mirrored(
            {
                J.ShoulderLeft: (1, 0, 0),
                J.ElbowLeft: (1, 0, 0),
                J.WristLeft: (1, 0, 0),
                J.HandLeft: (1, 0, 0),
                J.HandTipLeft: (1, 0, 0),
                J.ThumbLeft: (1, 0, 1),  # palm down in the T-pose: the thumb points forward
                J.HipLeft: (1, 0, 0),
                J.KneeLeft: (0, -1, 0),
                J.AnkleLeft: (0, -1, 0),
                J.FootLeft: (0, 0, 1),
            }
        ),
    },
    3,
)

#: (25,) metres, the bone ending at each joint for a 1.75 m adult (the simulator's average
#: proportions); only for a bone the frames never give. The root's entry is 0.
DEFAULT_BONE_LENGTHS: np.ndarray = _table(
    {
        J.SpineMid: 0.22,
        J.SpineShoulder: 0.23,
        J.Neck: 0.08,
        J.Head: 0.11,
        **{
            int(JointType[f"{name}{side}"]): m
            for side in ("Left", "Right")
            for name, m in {
                "Shoulder": 0.18,
                "Elbow": 0.30,
                "Wrist": 0.26,
                "Hand": 0.08,
                "HandTip": 0.07,
                "Thumb": 0.06,
                "Hip": 0.11,
                "Knee": 0.43,
                "Ankle": 0.43,
                "Foot": 0.14,
            }.items()
        },
    },
    1,
)

#: The child a joint with several children aims its own rotation at.
_PRIMARY = {J.SpineBase: J.SpineMid, J.SpineShoulder: J.Neck, J.WristLeft: J.HandLeft}
_PRIMARY[J.WristRight] = J.HandRight
#: The second direction that fixes such a joint's twist: the vector from ``b`` to ``a``.
_TWIST = {
    J.SpineBase: (J.HipLeft, J.HipRight),
    J.SpineShoulder: (J.ShoulderLeft, J.ShoulderRight),
    J.WristLeft: (J.ThumbLeft, J.WristLeft),
    J.WristRight: (J.ThumbRight, J.WristRight),
}


def _children(j: int) -> list[int]:
    return [c for c in range(JOINT_COUNT) if PARENTS[c] == j]


def _rest_vector(a: int, b: int) -> np.ndarray:
    """The rest pose's direction from joint ``b`` to joint ``a`` (a sibling pair, or a joint and
    its ancestor), from the rest directions alone."""

    def chain(j: int) -> np.ndarray:  # unit-length bones: only the direction matters here
        p = np.zeros(3)
        while j != ROOT:
            p += REST_DIRECTIONS[j]
            j = int(PARENTS[j])
        return p

    return _unit(chain(a) - chain(b))


@dataclass(frozen=True)
class _Node:
    name: str
    parent: int  # node index, -1 for the root
    joint: int  # the Kinect joint at the node's head
    aim: int | None  # the Kinect joint its rotation aims at (None: a leaf)
    kinect: bool  # a Kinect joint (False: a branch joint)


def _nodes() -> tuple[_Node, ...]:
    nodes: list[_Node] = []

    def add(j: int, parent: int) -> None:
        kids = _children(j)
        aim = _PRIMARY.get(J(j), kids[0] if kids else None)
        me = len(nodes)
        nodes.append(_Node(JOINT_NAMES[j], parent, j, None if aim is None else int(aim), True))
        if aim is not None:
            add(int(aim), me)
        for c in kids:
            if c == aim:
                continue
            branch = len(nodes)
            nodes.append(_Node(f"{JOINT_NAMES[j]}_{JOINT_NAMES[c]}", me, j, c, False))
            add(c, branch)

    add(ROOT, -1)
    return tuple(nodes)


_NODES = _nodes()


class KinectBvhSkeleton:
    """The BVH hierarchy of the Kinect skeleton with one user's bone lengths.

    bone_lengths: (25,) metres, the bone ending at each joint (the root's entry ignored);
    non-finite or non-positive entries take :data:`DEFAULT_BONE_LENGTHS`.
    Attributes: ``names`` (N,) BVH joint names depth first (the 25 Kinect names and the
    branch joints), ``parents`` (N,) node index or -1, ``offsets`` (N, 3) metres,
    ``channels`` per node, ``kinect_index`` (25,) the node index of each Kinect joint (so
    ``motion.global_positions()[:, kinect_index]`` is in JointType order), ``end_sites``
    {node index: (3,) offset} for the leaves.
    """

    def __init__(self, bone_lengths) -> None:
        lengths = np.array(bone_lengths, dtype=np.float64).reshape(JOINT_COUNT)
        bad = ~np.isfinite(lengths) | (lengths <= 0)
        lengths[bad] = DEFAULT_BONE_LENGTHS[bad]
        lengths[ROOT] = 0.0
        lengths.setflags(write=False)
        self.bone_lengths = lengths
        self.names = tuple(n.name for n in _NODES)
        self.parents = np.array([n.parent for n in _NODES], dtype=np.int64)
        offsets = np.zeros((len(_NODES), 3))
        for i, n in enumerate(_NODES):
            if n.kinect and n.joint != ROOT:  # a branch joint sits at its parent: offset 0
                offsets[i] = lengths[n.joint] * REST_DIRECTIONS[n.joint]
        self.offsets = offsets
        self.channels = tuple(
            (*_POS_CHANNELS, *_ROT_CHANNELS) if n.parent < 0 else _ROT_CHANNELS for n in _NODES
        )
        index = {n.joint: i for i, n in enumerate(_NODES) if n.kinect}
        self.kinect_index = np.array([index[j] for j in range(JOINT_COUNT)], dtype=np.int64)
        self.end_sites = {
            i: 0.5 * lengths[n.joint] * REST_DIRECTIONS[n.joint]
            for i, n in enumerate(_NODES)
            if n.aim is None
        }

    @property
    def n_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    def hierarchy(self) -> str:
        """The ``HIERARCHY`` section (ends with a newline)."""
        out = ["HIERARCHY"]
        kids: dict[int, list[int]] = {}
        for i, p in enumerate(self.parents):
            kids.setdefault(int(p), []).append(i)

        def fmt(v) -> str:
            return " ".join(_POSITION_FMT % x for x in v)

        def node(i: int, depth: int) -> None:
            pad = "\t" * depth
            out.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {self.names[i]}")
            out.append(pad + "{")
            out.append(f"{pad}\tOFFSET {fmt(self.offsets[i])}")
            out.append(f"{pad}\tCHANNELS {len(self.channels[i])} {' '.join(self.channels[i])}")
            for k in kids.get(i, []):
                node(k, depth + 1)
            if i in self.end_sites:
                tip = fmt(self.end_sites[i])
                out.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {tip}"])
                out.append(f"{pad}\t}}")
            out.append(pad + "}")

        node(0, 0)
        return "\n".join(out) + "\n"


#: Bone lengths are kept within this range (metres): a BVH offset prints with one integer
#: digit, so a header rewritten with new lengths keeps its size.
BONE_LENGTH_RANGE = (0.01, 1.5)


def frame_bone_lengths(positions) -> np.ndarray:
    """(F, 25) metres: each joint's distance to its parent per frame of (F, 25, 3) positions
    (NaN where either is not fused; the root's column NaN)."""
    X = np.asarray(positions, dtype=np.float64).reshape(-1, JOINT_COUNT, 3)
    L = np.full(X.shape[:2], np.nan)
    child = np.arange(JOINT_COUNT) != ROOT
    L[:, child] = np.linalg.norm(X[:, child] - X[:, PARENTS[child]], axis=-1)
    return L


def median_bone_lengths(lengths) -> np.ndarray:
    """(25,) metres from per-frame bone lengths (F, 25): each bone's median over its finite
    values (robust to a few wrong frames), within :data:`BONE_LENGTH_RANGE`; a bone with
    none takes :data:`DEFAULT_BONE_LENGTHS`; the root's entry is 0."""
    L = np.asarray(lengths, dtype=np.float64).reshape(-1, JOINT_COUNT)
    out = DEFAULT_BONE_LENGTHS.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN bones: the default stays
        med = np.nanmedian(L, axis=0) if len(L) else np.full(JOINT_COUNT, np.nan)
    seen = np.isfinite(med) & (med > 0) & (np.arange(JOINT_COUNT) != ROOT)
    out[seen] = np.clip(med[seen], *BONE_LENGTH_RANGE)
    return out


def estimate_bone_lengths(positions) -> np.ndarray:
    """A user's bone lengths from fused positions (F, 25, 3) metres (NaN where not fused):
    :func:`median_bone_lengths` of :func:`frame_bone_lengths`. Returns (25,) metres indexed
    by the joint the bone ends at."""
    return median_bone_lengths(frame_bone_lengths(positions))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross's axis handling costs more than the product)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _skew(w: np.ndarray) -> np.ndarray:
    """(F, 3) -> (F, 3, 3) cross-product matrices [w]x."""
    z = np.zeros(len(w))
    x, y, s = w[:, 0], w[:, 1], w[:, 2]
    return np.stack(
        [np.stack([z, -s, y], -1), np.stack([s, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def _shortest_arc(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations taking unit ``u`` (3,) to the directions ``v`` (F, 3) by the
    smallest angle (no twist about the bone); 180 degrees about an axis normal to ``u`` when
    ``v`` is opposite."""
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    w = _cross(np.broadcast_to(u, v.shape), v)
    c = v @ u
    # Rodrigues with w = u x v (|w| = sin t, c = cos t): R = I + [w]x + [w]x^2 / (1 + c)
    K = _skew(w)
    R = np.eye(3) + K + K @ K / np.maximum(1.0 + c, 1e-12)[:, None, None]
    opposite = c < -1.0 + 1e-9
    if opposite.any():  # half a turn about a normal n of u: R = 2 n n^T - I
        n = _unit(np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0]))
        R[opposite] = 2.0 * np.outer(n, n) - np.eye(3)
    return R


def _frame(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3, 3) orthonormal frames with columns (a, b orthogonalised to a, a x b), and (F,)
    whether each is well defined (a and b finite, not parallel)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(a * b, axis=-1, keepdims=True) * a
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    ok = np.isfinite(a).all(-1) & np.isfinite(nb[:, 0]) & (nb[:, 0] > 1e-6)
    b = b / np.maximum(nb, 1e-300)
    return np.stack([a, b, _cross(a, b)], axis=-1), ok


def _hold(values: np.ndarray, ok, carry: np.ndarray) -> np.ndarray:
    """``values`` (F, ...) with each row where ``ok`` is False replaced by the last good row
    before it (``carry`` before the first)."""
    if ok.all():
        return values
    idx = np.maximum.accumulate(np.where(ok, np.arange(len(ok)), -1))
    padded = np.concatenate([carry[None], values])
    return padded[idx + 1]


def _near(angles: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``angles`` (..., 3) shifted by whole turns to within 180 degrees of ``ref``."""
    return angles + 360.0 * np.round((ref - angles) / 360.0)


def _continuous(angles: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
    """(F, n, 3) Z, X, Y angles made continuous frame to frame: of the two triples that give
    each rotation, ``(z, x, y)`` and ``(z + 180, 180 - x, y + 180)``, each shifted by whole
    turns, the one nearest the previous frame's (``prev`` (n, 3) before the first)."""
    other = angles + (180.0, 0.0, 180.0)
    other[..., 1] = 180.0 - angles[..., 1]
    out = np.empty_like(angles)
    ref = angles[0] if prev is None else prev
    for f in range(len(angles)):
        a, b = _near(angles[f], ref), _near(other[f], ref)
        pick_b = np.abs(b - ref).sum(-1) < np.abs(a - ref).sum(-1)
        ref = out[f] = np.where(pick_b[:, None], b, a)
    return out


class BvhEncoder:
    """Fused positions -> BVH channel rows for one user, keeping what it needs between calls
    (the last good rotations and root position, the last angles for unwrapping).

    held: how many (frame, bone) rotations were held from a previous frame (a NaN joint or a
    degenerate twist); root_held: frames whose root position was held.
    """

    def __init__(self, skeleton: KinectBvhSkeleton) -> None:
        self.skeleton = skeleton
        n = len(_NODES)
        self._local = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        self._root = np.zeros(3)
        self._angles: np.ndarray | None = None  # (n, 3) last written angles
        self.held = 0
        self.root_held = 0

    def encode(self, positions) -> np.ndarray:
        """positions: (F, 25, 3) metres (or (25, 3)). Returns (F, C) channel values in file
        order: the root's position (metres) and rotations, then every node's Z, X, Y angles
        (degrees)."""
        X = np.asarray(positions, dtype=np.float64).reshape(-1, JOINT_COUNT, 3)
        F, n = len(X), len(_NODES)
        if F == 0:
            return np.zeros((0, self.skeleton.n_channels))
        local = np.empty((F, n, 3, 3))
        world = np.empty((F, n, 3, 3))
        eye = np.broadcast_to(np.eye(3), (F, 3, 3))
        for i, node in enumerate(_NODES):
            parent = world[:, node.parent] if node.parent >= 0 else eye
            if node.aim is None:  # a leaf: nothing beyond it to aim at
                local[:, i] = eye
            else:
                bone = X[:, node.aim] - X[:, node.joint]
                twist = _TWIST.get(J(node.joint)) if node.kinect else None
                if twist is not None:
                    # R_world = F_actual @ F_rest^T: the rest (aim, twist) frame onto the actual
                    actual, ok = _frame(bone, X[:, twist[0]] - X[:, twist[1]])
                    rest, _ = _frame(REST_DIRECTIONS[node.aim][None], _rest_vector(*twist)[None])
                    R = np.swapaxes(parent, -1, -2) @ actual @ np.swapaxes(rest, -1, -2)
                else:
                    # R_local: the rest direction onto the bone seen in the parent's frame
                    ok = np.isfinite(bone).all(-1) & (np.linalg.norm(bone, axis=-1) > 1e-9)
                    seen = np.einsum("fba,fb->fa", parent, np.where(ok[:, None], bone, 1.0))
                    R = _shortest_arc(REST_DIRECTIONS[node.aim], seen)
                self.held += int((~ok).sum())
                local[:, i] = _hold(R, ok, self._local[i])
            world[:, i] = parent @ local[:, i]
        self._local = local[-1].copy()

        root = X[:, ROOT]
        root_ok = np.isfinite(root).all(-1)
        self.root_held += int((~root_ok).sum())
        root = _hold(root, root_ok, self._root)
        self._root = root[-1].copy()

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # gimbal lock: still the same rotation
            angles = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_euler(
                EULER_ORDER, degrees=True
            )
        angles = _continuous(angles.reshape(F, n, 3), self._angles)
        self._angles = angles[-1].copy()
        return np.concatenate([root, angles.reshape(F, -1)], axis=1)


def frames_field(n_frames: int) -> str:
    """The ``Frames:`` number as a fixed-width field (space padded)."""
    text = str(int(n_frames))
    if n_frames < 0 or len(text) > FRAMES_FIELD_WIDTH:
        raise ValueError(f"n_frames: {n_frames} does not fit {FRAMES_FIELD_WIDTH} digits")
    return text.ljust(FRAMES_FIELD_WIDTH)


def bvh_header(skeleton: KinectBvhSkeleton, frame_time_s: float, n_frames: int = 0) -> str:
    """HIERARCHY and the MOTION header (``Frames:`` fixed width, ``Frame Time:``)."""
    if not frame_time_s > 0:
        raise ValueError(f"frame_time_s: must be > 0, got {frame_time_s}")
    return (
        skeleton.hierarchy()
        + f"MOTION\nFrames: {frames_field(n_frames)}\nFrame Time: {frame_time_s:.9f}\n"
    )


def frames_field_offset(header: str) -> int:
    """Byte offset of the ``Frames:`` field in an (ASCII) header from :func:`bvh_header`."""
    return header.index("\nFrames: ") + len("\nFrames: ")


def motion_lines(rows) -> str:
    """One text line per row of channel values (root position in metres to 0.01 mm, angles
    in degrees to 1e-4)."""
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] < 3:
        raise ValueError(f"rows: expected (F, C >= 3), got {rows.shape}")
    fmt = " ".join([_POSITION_FMT] * 3 + [_ANGLE_FMT] * (rows.shape[1] - 3)) + "\n"
    return "".join(fmt % tuple(r) for r in rows.tolist())


def bvh_text(positions, frame_time_s: float, bone_lengths=None) -> str:
    """A whole BVH file of fused positions (F, 25, 3) metres: bone lengths estimated from all
    frames unless given ((25,) metres)."""
    X = np.asarray(positions, dtype=np.float64).reshape(-1, JOINT_COUNT, 3)
    lengths = estimate_bone_lengths(X) if bone_lengths is None else bone_lengths
    skeleton = KinectBvhSkeleton(lengths)
    rows = BvhEncoder(skeleton).encode(X)
    return bvh_header(skeleton, frame_time_s, len(rows)) + motion_lines(rows)
