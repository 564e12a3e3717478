"""kinect-capture's rule for late frames (``LateFrames``): skip the backlog, never everything."""

from fusionkit_services.kinect_capture.service import LateFrames

MS = 1_000_000


def test_a_late_frame_is_skipped_only_while_its_sensor_sent_one_recently():
    late = LateFrames(max_lateness_s=0.1, keep_every_s=0.1)
    now = 10_000 * MS
    assert not late.skip("k0", now - 50 * MS, now)  # on time: sent
    late.sent("k0", now)
    assert late.skip("k0", now - 150 * MS, now + 20 * MS)  # late, k0 sent 20 ms ago: skipped
    assert not late.skip("k1", now - 150 * MS, now + 20 * MS)  # k1 never sent: sent, late
    # a loop that stays 300 ms behind: each sensor still sends every 100 ms
    sent = []
    for k in range(30):
        t = now + 200 * MS + k * 33 * MS
        if not late.skip("k0", t - 300 * MS, t):
            late.sent("k0", t)
            sent.append(t)
    gaps = [b - a for a, b in zip(sent, sent[1:], strict=False)]
    assert len(sent) >= 8 and max(gaps) <= 133 * MS


def test_without_a_lateness_nothing_is_skipped():
    late = LateFrames(max_lateness_s=None, keep_every_s=0.0)
    late.sent("k0", 0)
    assert not late.skip("k0", 0, 10**12)
