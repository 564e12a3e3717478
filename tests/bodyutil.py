"""Constructed true skeletons for tests: a person standing still, arms at rest."""

from __future__ import annotations

import numpy as np

from fusionkit.sim.body import DEFAULT_BUILDS, BodyBuild, PoseControls, forward_kinematics
from fusionkit.sim.motion import rest_state

#: The average male build of the simulator.
BUILD = DEFAULT_BUILDS[2]


def standing(xz, heading: float, build: BodyBuild = BUILD) -> np.ndarray:
    """(25, 3) joints of a person standing at floor point xz (x, z), facing (sin h, 0, cos h)."""
    rest = rest_state(build)
    ankle = np.array([0.0, -0.999 * build.leg_reach, 0.02])
    z = np.zeros(1)
    controls = PoseControls(
        root=np.array([[xz[0], build.pelvis_height, xz[1]]]),
        heading=np.full(1, heading),
        lean_fwd=z,
        lean_side=z,
        twist=z,
        hand_l=rest.hand_l[None],
        hand_r=rest.hand_r[None],
        ankle_l=ankle[None],
        ankle_r=ankle[None],
        head_pitch=z,
    )
    return forward_kinematics(build, controls)[0]
