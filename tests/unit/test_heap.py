"""fusionkit.mesh.heap: the free heap between live blocks goes back to the system."""

import platform

import pytest

from fusionkit.mesh.heap import heap_trimmer


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")
def test_freed_blocks_between_live_ones_leave_the_resident_memory():
    # 50 MB of 100 kB blocks (below glibc's mmap threshold: they come from the heap), each
    # followed by a small block that stays, so freeing them leaves holes glibc keeps
    freed, kept = [], []
    for _ in range(500):
        freed.append(bytearray(b"x" * 100_000))
        kept.append(bytearray(b"y" * 600))
    del freed
    before = _rss_mb()
    assert heap_trimmer()() is True
    assert _rss_mb() < before - 10, "malloc_trim gave back less than 10 of the 50 MB freed"
    assert len(kept) == 500
