"""The clock cache (fusionkit.mesh.clock_cache): a restarted node's offsets, used only for the
same clocks, while fresh, and never from a file it did not write; and the estimator's
provisional estimate, which the first poll replaces."""

import logging

import orjson
import pytest

from fusionkit.mesh.clock_cache import ClockCache
from fusionkit.timesync import ClockSample, OffsetEstimate, OffsetEstimator

LOG = logging.getLogger("test")
NOW = 1_766_000_000_000_000_000
IDS = {"kinect-0": "sim seed=0 sensor=kinect-0", "host": "host clock"}


def _est(offset_ns: int, drift_ppm: float = 0.0) -> OffsetEstimate:
    return OffsetEstimate(offset_ns, 400_000, NOW - 5_000_000_000, drift_ppm, polls=3, samples=48)


def test_saved_offsets_come_back_for_the_same_clocks_only(tmp_path):
    path = tmp_path / "c.json"
    ClockCache(path, IDS).save({"kinect-0": _est(-41_000_000, 12.5), "host": _est(3)}, NOW)
    back = ClockCache(path, IDS).load(NOW + 2_000_000_000, LOG)
    assert back["kinect-0"].offset_ns == -41_000_000 and back["kinect-0"].drift_ppm == 12.5
    assert back["host"].offset_ns == 3 and back["host"].samples == 0
    # another rig (another seed): its sensor's clock is another clock; the host's is the same
    other = ClockCache(path, {**IDS, "kinect-0": "sim seed=1 sensor=kinect-0"})
    assert set(other.load(NOW, LOG)) == {"host"}


@pytest.mark.parametrize("age_s, used", [(299, True), (301, False), (-0.5, True), (-5, False)])
def test_only_a_fresh_cache_is_used(tmp_path, age_s, used):
    """At most max_age_s old (300 s by default); one saved in the future beyond a second (the
    host clock was stepped back) is not used either."""
    path = tmp_path / "c.json"
    ClockCache(path, IDS).save({"host": _est(3)}, NOW)
    back = ClockCache(path, IDS).load(NOW + int(age_s * 1e9), LOG)
    assert bool(back) is used


@pytest.mark.parametrize(
    "content, named",
    [
        (b"{not json", "not JSON"),
        (b"[]", "expected an object"),
        (orjson.dumps({"saved_wall_ns": NOW}), '"clocks"'),
        (orjson.dumps({"saved_wall_ns": "x", "clocks": {}}), "saved_wall_ns"),
        (orjson.dumps({"saved_wall_ns": NOW, "clocks": {"host": 3}}), "clocks[host]"),
        (
            orjson.dumps(
                {
                    "saved_wall_ns": NOW,
                    "clocks": {
                        "host": {
                            "identity": "host clock",
                            "offset_ns": 10**17,
                            "t_local_ns": NOW,
                            "rtt_ns": 1,
                            "drift_ppm": 0.0,
                        }
                    },
                }
            ),
            "clocks[host].offset_ns",
        ),
        (
            orjson.dumps(
                {
                    "saved_wall_ns": NOW,
                    "clocks": {
                        "host": {
                            "identity": "host clock",
                            "offset_ns": 1,
                            "t_local_ns": NOW,
                            "rtt_ns": 1,
                            "drift_ppm": 1e6,
                        }
                    },
                }
            ),
            "clocks[host].drift_ppm",
        ),
        (b" " * 70_000, "bytes"),
    ],
)
def test_a_file_it_did_not_write_is_not_used_and_the_log_names_why(
    tmp_path, caplog, content, named
):
    path = tmp_path / "c.json"
    path.write_bytes(content)
    with caplog.at_level(logging.WARNING):
        assert ClockCache(path, IDS).load(NOW, LOG) == {}
    assert named in caplog.text and str(path) in caplog.text
    ClockCache(path, IDS).save({"host": _est(3)}, NOW)  # the next save replaces it
    assert set(ClockCache(path, IDS).load(NOW, LOG)) == {"host"}


def test_an_assumed_estimate_maps_times_until_the_first_poll_replaces_it():
    est = OffsetEstimator()
    assert not est.synced
    est.assume(_est(-41_000_000, drift_ppm=10.0))
    assert est.synced and est.provisional
    t = NOW - 5_000_000_000 + 1_000_000_000  # 1 s after the cached instant: 10 us of drift
    assert est.to_mesh(t) == t - 41_000_000 + 10_000
    est.add_poll([ClockSample(NOW, NOW + 7_000_000 + 500, NOW + 1000)])
    assert not est.provisional and est.estimate.offset_ns == 7_000_000
    with pytest.raises(ValueError, match="already has a measured offset"):
        est.assume(_est(0))
