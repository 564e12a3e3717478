"""Real motion capture (CMU BVH) retargeted to the 25 Kinect v2 joints.

Each Kinect joint is a fixed weighted sum of CMU joint / End Site positions (almost all a single
point), so the retargeting is one matrix product over all frames. The CMU files (the cgspeed
conversion used by e.g. fairmotion, 31 joints, root ``Hips``) are **Y-up and right-handed**, in
the ASF length unit (:data:`CMU_UNIT_TO_METRES`). In the rest pose (frame 0 of 01_01) the toes
point along +Z and the CMU ``Left*`` joints lie at +X, i.e. on ``up x forward``: CMU "Left" is the
subject's own left, the same convention as Kinect's ``...Left`` joints, so no side swap is needed.
The output keeps the file's world axes (metres, +Y up; X and Z horizontal).

Mapping (CMU -> Kinect), chosen from the rest-pose heights of subject 01:

==================  =============================  ==========================================
Kinect              CMU                            why
==================  =============================  ==========================================
SpineBase           Hips                           pelvis centre, ~10 cm above the hip joints
SpineMid            midpoint of Spine and Spine1   mid-torso (Spine alone sits low, Spine1 high)
SpineShoulder       Neck1                          base of the neck, at shoulder height (Spine1
                                                   is ~7 cm *below* the shoulder joints)
Neck                Head                           CMU Head is the top of the neck bone
Head                Head_End                       the head bone's end, ~10 cm above the neck
ShoulderL/R         LeftArm / RightArm             the shoulder joint (LeftShoulder = clavicle
                                                   root, which coincides with Spine1)
ElbowL/R            LeftForeArm / RightForeArm
WristL/R            LeftHand / RightHand
HandL/R             LFingers / RFingers            LeftFingerBase has a zero offset (it *is* the
                                                   wrist), so it would give a zero-length bone
HandTipL/R          LFingers_End / RFingers_End
ThumbL/R            LThumb_End / RThumb_End        LThumb also has a zero offset from the wrist
HipL/R              LeftUpLeg / RightUpLeg         the hip joint (LHipJoint sits at Hips)
KneeL/R             LeftLeg / RightLeg
AnkleL/R            LeftFoot / RightFoot
FootL/R             LeftToeBase / RightToeBase
==================  =============================  ==========================================

The MotionBuilder-friendly CMU conversion names the finger joints ``LeftHandIndex1`` /
``RightHandIndex1``; those are accepted as aliases of ``LFingers`` / ``RFingers``.

Every Kinect limb bone is then one rigid CMU segment, so limb bone lengths are constant over a
clip; spine and shoulder-girdle lengths vary slightly because they span CMU joints that rotate.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusionkit.formats.bvh import BvhMotion, read_bvh
from fusionkit.skeleton import JOINT_COUNT, JointType

__all__ = [
    "BUNDLED_CMU_CLIP",
    "MocapPlayer",
    "load_clip",
    "save_clip",
    "CMU_UNIT_TO_METRES",
    "CMU_CREDIT",
    "CMU_TO_KINECT",
    "MocapClip",
    "retarget_to_kinect",
    "mocap_clip_from_bvh",
    "resample",
]

#: Metres per CMU ASF/BVH length unit: value / 0.45 * 0.0254 (the ASF says ``length 0.45``, inches).
CMU_UNIT_TO_METRES = 0.0254 / 0.45  # = 0.056444...

#: Credit line the CMU database asks for wherever its data, or data derived from it, ships.
CMU_CREDIT = "Data obtained from mocap.cs.cmu.edu, created with funding from NSF EIA-0196217."

J = JointType

#: Kinect joint -> ((CMU joint or "<joint>_End", weight), ...); the weights of a joint sum to 1.
CMU_TO_KINECT: dict[JointType, tuple[tuple[str, float], ...]] = {
    J.SpineBase: (("Hips", 1.0),),
    J.SpineMid: (("Spine", 0.5), ("Spine1", 0.5)),
    J.SpineShoulder: (("Neck1", 1.0),),
    J.Neck: (("Head", 1.0),),
    J.Head: (("Head_End", 1.0),),
    J.ShoulderLeft: (("LeftArm", 1.0),),
    J.ElbowLeft: (("LeftForeArm", 1.0),),
    J.WristLeft: (("LeftHand", 1.0),),
    J.HandLeft: (("LFingers", 1.0),),
    J.HandTipLeft: (("LFingers_End", 1.0),),
    J.ThumbLeft: (("LThumb_End", 1.0),),
    J.ShoulderRight: (("RightArm", 1.0),),
    J.ElbowRight: (("RightForeArm", 1.0),),
    J.WristRight: (("RightHand", 1.0),),
    J.HandRight: (("RFingers", 1.0),),
    J.HandTipRight: (("RFingers_End", 1.0),),
    J.ThumbRight: (("RThumb_End", 1.0),),
    J.HipLeft: (("LeftUpLeg", 1.0),),
    J.KneeLeft: (("LeftLeg", 1.0),),
    J.AnkleLeft: (("LeftFoot", 1.0),),
    J.FootLeft: (("LeftToeBase", 1.0),),
    J.HipRight: (("RightUpLeg", 1.0),),
    J.KneeRight: (("RightLeg", 1.0),),
    J.AnkleRight: (("RightFoot", 1.0),),
    J.FootRight: (("RightToeBase", 1.0),),
}

#: Other spellings of a CMU joint name in other conversions of the database.
_ALIASES = {"LFingers": ("LeftHandIndex1",), "RFingers": ("RightHandIndex1",)}

_FOOT_JOINTS = (J.AnkleLeft, J.FootLeft, J.AnkleRight, J.FootRight)


def _point_index(names: tuple[str, ...], name: str, source: str) -> int:
    base, end = (name[: -len("_End")], "_End") if name.endswith("_End") else (name, "")
    for candidate in (base, *_ALIASES.get(base, ())):
        if candidate + end in names:
            return names.index(candidate + end)
    raise ValueError(f"{source}: no CMU joint {name!r} (needed for the Kinect retargeting)")


def retarget_to_kinect(motion: BvhMotion, scale: float) -> np.ndarray:
    """Kinect joint positions (F, 25, 3) from a CMU-skeleton BVH motion.

    scale: metres per BVH length unit (:data:`CMU_UNIT_TO_METRES` for CMU files).
    Returns positions in metres in the BVH's world axes (+Y up for CMU), joint order
    :class:`~fusionkit.skeleton.JointType`. Raises ValueError if a needed CMU joint is missing.
    """
    if not scale > 0:
        raise ValueError(f"scale must be > 0 metres per unit, got {scale}")
    names = motion.names + motion.end_site_names
    weights = np.zeros((JOINT_COUNT, len(names)))
    for kinect, terms in CMU_TO_KINECT.items():
        for name, w in terms:
            weights[kinect, _point_index(names, name, motion.source)] += w
    points = motion.global_positions(scale=scale, end_sites=True)  # (F, J + E, 3)
    return np.einsum("kp,fpd->fkd", weights, points)


@dataclass(frozen=True)
class MocapClip:
    """A real motion on the Kinect skeleton.

    positions: (F, 25, 3) float64 joint positions, metres, world axes with +Y up, read-only.
    frame_time_s: seconds between frames.
    source: where the motion came from (file path or description).
    credit: the attribution the data's licence asks for ("" if none).
    """

    positions: np.ndarray
    frame_time_s: float
    source: str
    credit: str = ""

    def __post_init__(self) -> None:
        p = np.array(self.positions, dtype=np.float64)
        if p.ndim != 3 or p.shape[1:] != (JOINT_COUNT, 3) or p.shape[0] == 0:
            raise ValueError(f"positions: expected (F>0, {JOINT_COUNT}, 3), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("positions: contains non-finite values")
        if not self.frame_time_s > 0:
            raise ValueError(f"frame_time_s must be > 0, got {self.frame_time_s}")
        p.setflags(write=False)
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "frame_time_s", float(self.frame_time_s))

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.frame_time_s

    @property
    def times_s(self) -> np.ndarray:
        """(F,) time of each frame in seconds, the first at 0."""
        return np.arange(self.n_frames) * self.frame_time_s


def mocap_clip_from_bvh(
    path_or_motion: str | Path | BvhMotion,
    *,
    scale: float = CMU_UNIT_TO_METRES,
    floor: bool = True,
    recentre: bool = True,
    credit: str = CMU_CREDIT,
    first_frame: int = 0,
) -> MocapClip:
    """Read (or take) a CMU BVH motion and retarget it to a :class:`MocapClip`.

    scale: metres per BVH unit. floor: shift vertically so the lowest ankle/foot joint over the
    whole clip is at y = 0. recentre: shift horizontally (x, z) so the SpineBase's mean over the
    clip is at the origin. credit: the attribution stored with the clip. first_frame: frames
    before it are dropped (CMU files begin with a rest pose: pass 1 to play the motion without
    that jump).
    """
    motion = path_or_motion if isinstance(path_or_motion, BvhMotion) else read_bvh(path_or_motion)
    if not 0 <= first_frame < motion.n_frames:
        raise ValueError(f"first_frame: {first_frame} is outside 0..{motion.n_frames - 1}")
    positions = retarget_to_kinect(motion, scale)[first_frame:]
    shift = np.zeros(3)
    if floor:
        shift[1] = -positions[:, list(_FOOT_JOINTS), 1].min()
    if recentre:
        shift[[0, 2]] = -positions[:, J.SpineBase, :][:, [0, 2]].mean(axis=0)
    return MocapClip(positions + shift, motion.frame_time, motion.source, credit)


def resample(clip: MocapClip, rate_hz: float) -> MocapClip:
    """The clip at ``rate_hz`` frames per second, by linear interpolation of joint positions.

    New frames are at t = 0, 1/rate_hz, ... up to the clip's last frame time (inclusive, to
    within 1e-9 s). Returns a new MocapClip with the same source and credit.
    """
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    last = (clip.n_frames - 1) * clip.frame_time_s
    t = np.arange(int(np.floor((last + 1e-9) * rate_hz)) + 1) / rate_hz
    u = np.clip(t / clip.frame_time_s, 0.0, clip.n_frames - 1)
    i0 = np.minimum(np.floor(u).astype(np.int64), max(clip.n_frames - 2, 0))
    i1 = np.minimum(i0 + 1, clip.n_frames - 1)
    frac = (u - i0)[:, None, None]
    p = clip.positions
    return MocapClip(p[i0] * (1.0 - frac) + p[i1] * frac, 1.0 / rate_hz, clip.source, clip.credit)


#: The CMU capture 01_01 retargeted to the Kinect joints, shipped with the package (120 Hz).
BUNDLED_CMU_CLIP = Path(__file__).resolve().parents[1] / "data" / "cmu_01_01_kinect25.npz"


def save_clip(clip: MocapClip, path: str | Path) -> None:
    """Write a clip as a compressed .npz (float32 positions, frame time, source, credit)."""
    np.savez_compressed(
        path,
        positions=clip.positions.astype(np.float32),
        frame_time_s=clip.frame_time_s,
        source=clip.source,
        credit=clip.credit,
    )


def load_clip(path: str | Path = BUNDLED_CMU_CLIP) -> MocapClip:
    """Read a clip written by :func:`save_clip` (default: the bundled CMU 01_01 clip)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return MocapClip(
                z["positions"].astype(np.float64),
                float(z["frame_time_s"]),
                str(z["source"]),
                str(z["credit"]),
            )
    except (KeyError, ValueError, OSError) as e:
        raise ValueError(f"{path}: not a mocap clip written by fusionkit ({e})") from None


class MocapPlayer:
    """Plays a clip on the rig's grid, forwards then backwards (so it never jumps), placed at
    floor offset ``xz`` (m) and turned by ``yaw`` (rad) about the vertical axis.

    ``joints(n)`` returns the next (n, 25, 3) world positions at ``fs`` Hz.
    """

    def __init__(self, clip: MocapClip, fs: float, xz=(0.0, 0.0), yaw: float = 0.0):
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        p = resample(clip, fs).positions @ R.T + np.array([xz[0], 0.0, xz[1]])
        self._cycle = np.concatenate([p, p[-2:0:-1]]) if len(p) > 2 else p
        self._i = 0

    def joints(self, n: int) -> np.ndarray:
        idx = (self._i + np.arange(n)) % len(self._cycle)
        self._i += n
        return self._cycle[idx]
