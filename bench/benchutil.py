"""Helpers the benchmarks share: progress lines and CPU accounting (imported by path: the
benchmarks run as ``python bench/<name>.py``, which puts this folder on ``sys.path``)."""

from __future__ import annotations

import os
import sys
import time

__all__ = ["cpu_s", "progress", "system_busy_s"]


def progress(msg: str) -> None:
    """A timestamped progress line on stderr."""
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def cpu_s() -> float:
    """CPU seconds used by this process so far (all threads, Zenoh's included)."""
    t = os.times()
    return t.user + t.system


def system_busy_s() -> float:
    """Busy CPU seconds of the whole machine since boot (all cores), from /proc/stat."""
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except OSError:
        return float("nan")
    user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")
