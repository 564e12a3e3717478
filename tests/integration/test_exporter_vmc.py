"""The VMC output on real sockets, received by python-osc's AsyncIOOSCUDPServer: bundles at
the output's rate with every address and bone, known poses through the wire (T-pose, an arm
raised 90 degrees), the driving user, and the bundles' size."""

from __future__ import annotations

import asyncio
import time
from collections import Counter

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_server import AsyncIOOSCUDPServer
from scipy.spatial.transform import Rotation

from fusionkit.export.humanoid import BONE_NAMES
from fusionkit.export.vmc import BONE_POS, OK, ROOT_POS, TIME
from fusionkit_services.exporter.outputs_vmc import (
    Driver,
    FloorEstimate,
    VmcOutput,
    check_options,
)
from tests.integration.exporter_datagrams import (
    open_receiver,
    posed_frame,
    posed_user,
    raised_left_arm,
)
from tests.integration.meshutil import async_wait_until

pytestmark = [pytest.mark.integration]

RATE_HZ = 30.0
SECONDS = 2.0


class OscLog:
    """What the python-osc server dispatched: (perf_counter, address, args) per message."""

    def __init__(self) -> None:
        self.messages: list[tuple[float, str, list]] = []

    def __call__(self, address: str, *args) -> None:
        self.messages.append((time.perf_counter(), address, list(args)))

    def of(self, address: str) -> list[list]:
        return [a for _, ad, a in self.messages if ad == address]

    def last_frame(self) -> dict[str, list]:
        """The bones of the last frame received (after its last /VMC/Ext/T)."""
        starts = [i for i, (_, ad, _) in enumerate(self.messages) if ad == TIME]
        tail = self.messages[starts[-1] :]
        return {a[0]: a[1:] for _, ad, a in tail if ad == BONE_POS}


async def _osc_server() -> tuple[asyncio.BaseTransport, OscLog, tuple[str, int]]:
    log = OscLog()
    d = Dispatcher()
    d.set_default_handler(log)
    server = AsyncIOOSCUDPServer(("127.0.0.1", 0), d, asyncio.get_running_loop())
    transport, _ = await server.create_serve_endpoint()
    return transport, log, transport.get_extra_info("sockname")[:2]


async def _run(frames, user_id=None, rate_hz=RATE_HZ) -> tuple[dict, OscLog, float]:
    """Offer ``frames`` (a list of FusedFrameMsg) at ``rate_hz``; (stats, log, feed seconds)."""
    transport, log, addr = await _osc_server()
    out = VmcOutput(addr, user_id=user_id)
    await out.start()
    try:
        t0 = time.perf_counter()
        loop = asyncio.get_running_loop()
        start = loop.time()
        for i, f in enumerate(frames):
            out.offer(f)
            await asyncio.sleep(max(0.0, start + (i + 1) / rate_hz - loop.time()))
        fed = time.perf_counter() - t0

        def drained() -> bool:
            s = out.stats()
            return (
                s["frames_sent"] + s["frames_dropped"] == len(frames)
                and len(log.of(TIME)) >= s["frames_sent"]
            )

        await async_wait_until(
            drained, 10, what="every frame sent and received", progress=lambda: len(log.messages)
        )
        return out.stats(), log, fed
    finally:
        await out.stop()
        transport.close()


@pytest.fixture(scope="module")
def t_pose_stream():
    frames = [posed_frame(s, [posed_user(4, s)]) for s in range(int(RATE_HZ * SECONDS))]
    return asyncio.run(_run(frames))


def test_bundles_arrive_at_the_output_rate(t_pose_stream):
    stats, log, fed = t_pose_stream
    stamps = np.array([a[0] for a in log.of(TIME)])  # the sender's time of each frame
    assert len(stamps) == stats["frames_sent"]  # loopback: every frame's bundles arrived
    assert (np.diff(stamps) > 0).all()  # each once, in order
    assert stats["frames_sent"] + stats["frames_dropped"] == stats["frames_offered"]
    # sent as the frames came, spread over the feed (not held back and sent in a burst). On a
    # loaded machine the loop may be held for a while, and the latest-frame slot then drops
    # the frames it missed instead of sending them late in a burst: so the sends span most of
    # the feed, and no faster than the frames were offered (give or take a frame at each end)
    span = stamps[-1] - stamps[0]
    assert span >= 0.5 * fed, f"{len(stamps)} frames sent within {span:.2f} s of a {fed:.2f} s feed"
    assert (len(stamps) - 1) / span <= RATE_HZ * (1.0 + 2.0 / len(stamps)) * 1.1


def test_every_frame_has_ok_time_root_and_every_bone_once(t_pose_stream):
    stats, log, _ = t_pose_stream
    counts = Counter(ad for _, ad, _ in log.messages)
    n = stats["frames_sent"]
    assert counts[OK] == counts[TIME] == counts[ROOT_POS] == n
    assert counts[BONE_POS] == n * len(BONE_NAMES)
    assert set(counts) == {OK, TIME, ROOT_POS, BONE_POS}
    assert all(a == [1] for a in log.of(OK))
    assert all(a == ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] for a in log.of(ROOT_POS))
    names = Counter(a[0] for a in log.of(BONE_POS))
    assert names == Counter({name: n for name in BONE_NAMES})
    t = [a[0] for a in log.of(TIME)]
    assert t == sorted(t)  # the sender's relative time moves forward


def test_a_t_pose_arrives_as_identity_rotations(t_pose_stream):
    _stats, log, _ = t_pose_stream
    bones = log.last_frame()
    assert set(bones) == set(BONE_NAMES)
    for name, args in bones.items():
        assert len(args) == 7 and all(isinstance(x, float) for x in args)
        assert args[3:] == pytest.approx([0.0, 0.0, 0.0, 1.0], abs=1e-6), name
    # the floor under the person's feet (estimated): the hips at the T-pose's height above it
    assert bones["Hips"][:3] == pytest.approx([0.0, 0.95, -2.5], abs=1e-6)


def test_the_lowest_user_drives_and_a_raised_arm_arrives_as_90_degrees():
    """Users 7 (T-pose) and 2 (left arm raised): user 2 drives the avatar."""
    frames = [
        posed_frame(s, [posed_user(7, s, x=1.0), posed_user(2, s, unity=raised_left_arm())])
        for s in range(6)
    ]
    _stats, log, _ = asyncio.run(_run(frames))
    bones = log.last_frame()
    q = Rotation.from_quat(bones["LeftUpperArm"][3:])
    assert np.degrees(q.magnitude()) == pytest.approx(90.0, abs=1e-3)
    assert q.as_rotvec() / q.magnitude() == pytest.approx([0.0, 0.0, -1.0], abs=1e-5)
    for name, args in bones.items():
        if name != "LeftUpperArm":
            assert args[3:] == pytest.approx([0.0, 0.0, 0.0, 1.0], abs=1e-5), name


def test_an_absent_driving_user_sends_ok_0_and_no_bones():
    frames = [posed_frame(s, [posed_user(1, s)]) for s in range(5)] + [posed_frame(5, [])]
    stats, log, _ = asyncio.run(_run(frames, user_id=9))
    assert stats["frames_untracked"] == stats["frames_sent"] > 0
    assert all(a == [0] for a in log.of(OK))
    assert not log.of(BONE_POS) and not log.of(ROOT_POS)


def test_the_avatar_follows_one_person_through_a_new_id():
    """Lowest id first; kept while present; a new id where the driver was is the same person;
    else the lowest id present again; a fixed --vmc-user drives only itself."""
    d = Driver()
    seq = iter(range(100))

    def pick(*users):
        s = next(seq)
        got = d.choose(posed_frame(s, [posed_user(uid, s, x=x) for uid, x in users]))
        return None if got is None else got.user_id

    assert pick((3, 0.0), (1, 2.0)) == 1
    assert pick((3, 0.0), (1, 2.05), (0, -2.0)) == 1  # a lower id appears: the driver stays
    assert pick((3, 0.0), (9, 2.1)) == 9  # 1 is gone; 9 stands where it was
    assert pick() is None
    assert pick((3, 0.0), (9, 2.1)) == 9  # a frame without users keeps the driver
    assert pick((3, 0.0), (4, 5.0)) == 3  # 9 is gone and nobody is near: the lowest id
    assert d.changes == 2
    fixed = Driver(user_id=4)
    assert fixed.choose(posed_frame(0, [posed_user(1, 0), posed_user(4, 0, x=1.0)])).user_id == 4
    assert fixed.choose(posed_frame(1, [posed_user(1, 1)])) is None


def test_the_floor_estimate_ignores_jumps_and_takes_a_fixed_floor():
    floor = FloorEstimate(window=100)
    standing = posed_user(0, 0).positions
    for k in range(100):
        p = standing.copy()
        if k % 4 == 0:  # a jump now and then: the feet 0.4 m up
            p[:, 1] += 0.4
        floor.update(p)
    assert floor.value == pytest.approx(-0.9, abs=1e-9)
    assert FloorEstimate(fixed=-0.75).update(standing) == -0.75
    with pytest.raises(ValueError, match="vmc_floor_y"):
        check_options("127.0.0.1:39539", None, 1472, float("nan"))


def test_datagrams_are_osc_bundles_of_at_most_the_set_size():
    async def main() -> list[bytes]:
        transport, rx, addr = await open_receiver()
        out = VmcOutput(addr, max_bytes=600)
        await out.start()
        try:
            out.offer(posed_frame(0, [posed_user(0, 0)]))
            await async_wait_until(
                lambda: out.stats()["bundles"] > 0 and len(rx.datagrams) >= out.stats()["bundles"],
                10,
                what="the frame's bundles",
                progress=lambda: len(rx.datagrams),
            )
            return rx.datagrams
        finally:
            await out.stop()
            transport.close()

    datagrams = asyncio.run(main())
    assert len(datagrams) > 1
    addresses = []
    for d in datagrams:
        assert len(d) <= 600 and OscBundle.dgram_is_bundle(d)
        addresses += [m.address for m in OscBundle(d)]
    assert addresses[:3] == [OK, TIME, ROOT_POS]
    assert addresses[3:] == [BONE_POS] * len(BONE_NAMES)


def test_bad_options_are_refused_naming_the_option():
    with pytest.raises(ValueError, match="--vmc-target"):
        check_options("nowhere", None, 1472)
    with pytest.raises(ValueError, match="--vmc-user"):
        check_options("127.0.0.1:39539", -1, 1472)
    with pytest.raises(ValueError, match="--vmc-max-bytes"):
        check_options("127.0.0.1:39539", None, 100)
