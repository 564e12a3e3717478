"""VMC messages of a humanoid pose and their OSC bundles (parsed back with python-osc)."""

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle

from fusionkit.export.humanoid import BONE_NAMES, T_POSE, humanoid_pose, unity_to_kinect
from fusionkit.export.vmc import (
    BONE_POS,
    OK,
    ROOT_POS,
    TIME,
    encode_bundles,
    floor_sample,
    vmc_messages,
)
from fusionkit.skeleton import JointType


@pytest.fixture(scope="module")
def pose():
    return humanoid_pose(unity_to_kinect(np.array(T_POSE) + [0.2, -0.9, -2.5]))


def _unbundle(datagrams: list[bytes]) -> list[tuple[str, list]]:
    out = []
    for d in datagrams:
        assert OscBundle.dgram_is_bundle(d)
        out += [(m.address, list(m.params)) for m in OscBundle(d)]
    return out


def test_a_tracked_frame_has_ok_time_root_and_every_bone(pose):
    msgs = vmc_messages(pose, 12.5)
    assert msgs[0] == (OK, [1])
    assert msgs[1] == (TIME, [12.5])
    assert msgs[2] == (ROOT_POS, ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    bones = [args for address, args in msgs if address == BONE_POS]
    assert [b[0] for b in bones] == list(BONE_NAMES)
    hips = bones[0]
    assert hips[1:4] == pytest.approx([0.2, 0.95 - 0.9, -2.5])
    assert hips[4:] == pytest.approx([0.0, 0.0, 0.0, 1.0])


def test_nobody_tracked_sends_ok_0_and_time_only():
    assert vmc_messages(None, 3.0) == [(OK, [0]), (TIME, [3.0])]


@pytest.mark.parametrize("max_bytes", [256, 600, 1472, 65507])
def test_bundles_hold_every_message_in_order_within_the_size(pose, max_bytes):
    msgs = vmc_messages(pose, 1.0)
    datagrams = encode_bundles(msgs, max_bytes)
    assert all(len(d) <= max_bytes for d in datagrams)
    back = _unbundle(datagrams)
    assert [a for a, _ in back] == [a for a, _ in msgs]
    for (_, got), (_, sent) in zip(back, msgs, strict=True):
        assert [x for x in got if isinstance(x, str)] == [x for x in sent if isinstance(x, str)]
        # OSC floats are 32-bit
        assert [x for x in got if not isinstance(x, str)] == pytest.approx(
            [x for x in sent if not isinstance(x, str)], abs=1e-6
        )
    if max_bytes == 65507:
        assert len(datagrams) == 1


def test_a_message_larger_than_a_bundle_is_refused(pose):
    with pytest.raises(ValueError, match="max_bytes"):
        encode_bundles(vmc_messages(pose, 1.0), 64)
    with pytest.raises(TypeError, match="argument"):
        encode_bundles([(OK, [True])])


def test_the_feet_give_the_floor_and_the_hips_stand_above_it(pose):
    standing = unity_to_kinect(np.array(T_POSE) + [0.2, -0.9, -2.5])
    assert floor_sample(standing) == pytest.approx(-0.9)
    lifted = standing.copy()
    lifted[JointType.FootLeft, 1] += 0.3  # one foot up: the other still stands
    assert floor_sample(lifted) == pytest.approx(-0.9)
    no_feet = standing.copy()
    no_feet[
        [JointType.FootLeft, JointType.FootRight, JointType.AnkleLeft, JointType.AnkleRight]
    ] = np.nan
    assert floor_sample(no_feet) is None
    hips = next(a for ad, a in vmc_messages(pose, 0.0, floor_y=-0.9) if ad == BONE_POS)
    assert hips[0] == "Hips" and hips[2] == pytest.approx(0.95)  # the T-pose's hip height
