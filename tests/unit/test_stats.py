"""Service counters: a bad gauge is left out and counted, the stats message stays valid."""

from __future__ import annotations

from fusionkit.mesh.messages import ServiceStatsMsg
from fusionkit.mesh.stats import ServiceStats


def test_a_gauge_that_raises_or_reads_negative_is_left_out_and_counted(caplog):
    stats = ServiceStats("svc", "t")
    stats.count("frames_in", 3)
    stats.gauge("queue", lambda: 7)
    stats.gauge("height_mm", lambda: -12)  # a bug in what it reads

    def broken() -> int:
        raise RuntimeError("gone")

    stats.gauge("broken", broken)
    for _ in range(3):  # logged once per gauge, counted every time
        counters = stats.counters()
    assert counters["frames_in"] == 3 and counters["queue"] == 7
    assert "height_mm" not in counters and "broken" not in counters
    assert counters["gauge_errors"] == 2
    assert sum("height_mm" in r.getMessage() for r in caplog.records) == 1
    # what the stats task publishes still passes the message's own checks
    msg = stats.snapshot()
    assert ServiceStatsMsg.decode(msg.encode()).counters["queue"] == 7
