"""Simulated props: rigid bodies of retro-reflective markers carried by the simulated people.

A prop is n markers (spheres) fixed in the prop's own frame, held at a joint of a person (a
hand, the head) or standing still in the world. Its pose follows the carrier's joints: the
origin sits ``reach_m`` beyond the joint along the limb (the forearm for a hand, neck -> head
for the head), the frame is built from the limb's direction and the carrier's shoulder line, and
a fixed mounting rotation gives every prop its own presentation. Poses and marker positions are
truth: they come from the true joints, never from what a sensor reports.

Stray reflectors are what a marker tracker must not report: static shiny spots in the room and
a reflective patch that moves with a person (a strip on a shoe), each a few small spheres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from fusionkit.skeleton import JointType as J

__all__ = [
    "PropSpec",
    "PatchSpec",
    "default_props",
    "default_stray_spots",
    "prop_poses",
    "marker_positions",
    "patch_positions",
]

#: The joint a limb ends at -> the joint it starts from (the limb's direction), for carriers.
_LIMB_START: dict[int, int] = {
    int(J.HandRight): int(J.WristRight),
    int(J.HandLeft): int(J.WristLeft),
    int(J.WristRight): int(J.ElbowRight),
    int(J.WristLeft): int(J.ElbowLeft),
    int(J.Head): int(J.Neck),
    int(J.AnkleRight): int(J.KneeRight),
    int(J.AnkleLeft): int(J.KneeLeft),
}


@dataclass(frozen=True)
class PropSpec:
    """A rigid body of markers.

    markers: (n, 3) marker centres in the prop frame (m), n >= 3 for a rigid body.
    diameters_m: (n,) marker diameters (1-2.5 cm). person / joint: the carrier (a JointType
    in ``_LIMB_START``); person None: the prop stands still at ``static_position`` (world, m)
    with ``mount_rpy_deg`` as its orientation. reach_m: how far beyond the joint, along the
    limb, the prop's origin is. mount_rpy_deg: (3,) the prop frame in the carrier's frame.
    """

    name: str
    markers: tuple[tuple[float, float, float], ...]
    diameters_m: tuple[float, ...]
    person: int | None = 0
    joint: int = int(J.HandRight)
    reach_m: float = 0.10
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    static_position: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def __post_init__(self) -> None:
        m = np.asarray(self.markers, float)
        if m.ndim != 2 or m.shape[1] != 3 or len(m) < 1:
            raise ValueError(f"prop {self.name}: markers must be (n, 3), got {m.shape}")
        if len(self.diameters_m) != len(m):
            n = len(self.diameters_m)
            raise ValueError(f"prop {self.name}: {len(m)} markers but {n} diameters")
        if not all(0.005 <= d <= 0.05 for d in self.diameters_m):
            raise ValueError(f"prop {self.name}: marker diameters must be 5-50 mm")
        if self.person is not None and self.joint not in _LIMB_START:
            raise ValueError(f"prop {self.name}: joint {self.joint} cannot carry a prop")


@dataclass(frozen=True)
class PatchSpec:
    """A reflective patch moving with a person: ``n`` spheres of ``diameter_m`` spaced
    ``spacing_m`` along the limb ending at ``joint`` (an elongated blob in the IR image)."""

    person: int = 0
    joint: int = int(J.AnkleRight)
    n: int = 3
    diameter_m: float = 0.03
    spacing_m: float = 0.02
    offset_m: tuple[float, float, float] = field(default=(0.0, 0.04, 0.05))


def default_props(n_people: int = 1) -> tuple[PropSpec, ...]:
    """Three props laid out like real mocap props: a 3-marker wand in the first person's right
    hand, a 4-marker tool in the left hand of the second person (the first when alone) and a
    5-marker headset on the head of the first person.

    What real props do, and these too (``tests/unit/test_sim_props.py`` holds each):

    * **well spread, not on a line**: the wand is a 22 cm stick with a third marker 8 cm off
      its axis (an L, as a calibration wand), so its roll is as well determined as its other
      turns; every three markers of the tool and every four of the headset are at least 2 cm
      (rms) off a line, so the pose survives the loss of any one marker;
    * **apart in the image**: markers at least 6 cm apart (at 4 m a Kinect v2 pixel is 1.1 cm
      and a blob 2-4 px: closer markers merge into one blob at the far end of the room);
    * **distinct distances**: every two connections of a prop differ by at least 1.6 cm, more
      than the rigid bodies' 1.5 cm matching threshold (the wand's by 4.1 cm, the tool's by
      2.1 cm; five markers' ten connections in 24 cm leave the headset 1.65 cm), and no three
      markers of one prop form another's triangle within 1.6 cm;
    * **10-24 cm across** (the tool 19 cm, the wand 22 cm, the headset 24 cm), 1.5-2.5 cm
      spheres.

    The tool and headset layouts come from a hill climb on those margins (random starts,
    moving one marker at a time). Earlier layouts had the wand's markers within 0.6 cm (rms)
    of a line (roll off by 23-26 degrees where its fused markers were poor) and the tool's and
    headset's 3-5 cm apart (their markers merged in the image: detection recall 70-76 %)."""
    other = 1 if n_people > 1 else 0
    wand = PropSpec(
        "wand",
        ((0.0, 0.0, 0.0), (0.0, 0.22, 0.0), (0.08, 0.06, 0.0)),
        (0.015, 0.015, 0.02),
        person=0,
        joint=int(J.HandRight),
        mount_rpy_deg=(0.0, 0.0, 20.0),
    )
    tool = PropSpec(
        "tool",
        (
            (-0.06, 0.077, -0.023),
            (-0.02, 0.043, 0.025),
            (0.009, -0.096, 0.009),
            (0.071, -0.024, -0.011),
        ),
        (0.02, 0.02, 0.02, 0.025),
        person=other,
        joint=int(J.HandLeft),
        mount_rpy_deg=(-30.0, 0.0, 0.0),
    )
    headset = PropSpec(
        "headset",
        (
            (0.089, 0.082, 0.021),
            (-0.074, -0.002, -0.026),
            (0.084, -0.053, 0.015),
            (-0.124, -0.018, 0.008),
            (0.025, -0.009, -0.019),
        ),
        (0.015, 0.015, 0.015, 0.02, 0.015),
        person=0,
        joint=int(J.Head),
        reach_m=0.14,  # the lowest marker 9 cm above the head joint, clear of the head
        mount_rpy_deg=(-20.0, 0.0, 0.0),
    )
    return (wand, tool, headset)


def default_stray_spots(seed: int = 0, n: int = 6, room_half_m: float = 5.0) -> np.ndarray:
    """(n, 4) static shiny spots: world position (m) and diameter (m): screw heads and metal
    fittings on the walls (0.3-2.5 m high) and the floor, 1-3 cm across."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    spots = np.zeros((n, 4))
    for i in range(n):
        if i % 3 == 2:  # on the floor, inside the room
            x, z = rng.uniform(-2.5, 2.5, 2)
            spots[i, :3] = (x, 0.0, z)
        else:  # on one of the four walls
            wall, along = rng.integers(4), rng.uniform(-3.5, 3.5)
            y = rng.uniform(0.3, 2.5)
            s = room_half_m - 0.01
            spots[i, :3] = [(along, y, s), (along, y, -s), (s, y, along), (-s, y, along)][wall]
        spots[i, 3] = rng.uniform(0.01, 0.03)
    return spots


def _carrier_frames(joints: np.ndarray, joint: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames at ``joint`` of people's joints (T, 25, 3): rotation (T, 3, 3) with y along the
    limb, x to the person's left (from the shoulder line), z = x cross y; and the limb's unit
    direction (T, 3)."""
    limb = joints[:, joint] - joints[:, _LIMB_START[joint]]
    y = limb / np.maximum(np.linalg.norm(limb, axis=-1, keepdims=True), 1e-9)
    left = joints[:, int(J.ShoulderLeft)] - joints[:, int(J.ShoulderRight)]
    x = left - np.sum(left * y, -1, keepdims=True) * y
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1), y


def prop_poses(props: tuple[PropSpec, ...], joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True prop poses from true joints (T, P, 25, 3) world (m).

    Returns rotation (T, B, 3, 3) prop2world and translation (T, B, 3) world m.
    """
    T = joints.shape[0]
    R = np.zeros((T, len(props), 3, 3))
    t = np.zeros((T, len(props), 3))
    for b, prop in enumerate(props):
        mount = Rotation.from_euler("xyz", prop.mount_rpy_deg, degrees=True).as_matrix()
        if prop.person is None or prop.person >= joints.shape[1]:
            R[:, b] = mount
            t[:, b] = prop.static_position
            continue
        frame, along = _carrier_frames(joints[:, prop.person], prop.joint)
        R[:, b] = frame @ mount
        # origin = joint + reach * limb direction (the prop is held beyond the hand)
        t[:, b] = joints[:, prop.person, prop.joint] + prop.reach_m * along
    return R, t


def marker_positions(
    props: tuple[PropSpec, ...], R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every prop's marker centres in the world from prop poses (T, B, 3, 3), (T, B, 3).

    Returns positions (T, M, 3) m, diameters (M,) m and the prop index of each marker (M,).
    """
    pos: list[np.ndarray] = []
    dia: list[float] = []
    owner: list[int] = []
    for b, prop in enumerate(props):
        local = np.asarray(prop.markers, float)  # (n, 3)
        # p_world = R_b @ p_local + t_b
        pos.append(np.einsum("tij,nj->tni", R[:, b], local) + t[:, b, None, :])
        dia.extend(prop.diameters_m)
        owner.extend([b] * len(local))
    if not pos:
        return np.zeros((R.shape[0], 0, 3)), np.zeros(0), np.zeros(0, int)
    return np.concatenate(pos, axis=1), np.asarray(dia), np.asarray(owner)


def patch_positions(patches: tuple[PatchSpec, ...], joints: np.ndarray) -> np.ndarray:
    """(T, S, 4) the spheres of moving patches: world position (m) and diameter (m)."""
    out = []
    for patch in patches:
        if patch.person >= joints.shape[1]:
            continue
        frame, along = _carrier_frames(joints[:, patch.person], patch.joint)
        base = joints[:, patch.person, patch.joint] + frame @ np.asarray(patch.offset_m, float)
        for k in range(patch.n):
            p = base - (k * patch.spacing_m) * along
            out.append(np.concatenate([p, np.full((len(p), 1), patch.diameter_m)], axis=1))
    if not out:
        return np.zeros((joints.shape[0], 0, 4))
    return np.stack(out, axis=1)
