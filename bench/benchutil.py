"""Helpers the benchmarks share: progress lines and CPU accounting (imported by path: the
benchmarks run as ``python bench/<name>.py``, which puts this folder on ``sys.path``)."""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import os
import platform
import sys
import time

__all__ = ["cpu_s", "positive_ints", "progress", "system_busy_s", "versions"]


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


def versions(*dists: str) -> dict:
    """The Python version and those of the named distributions that are installed."""
    out = {"python": platform.python_version()}
    for dist in dists:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            out[dist] = importlib.metadata.version(dist)
    return out


def positive_ints(text: str) -> tuple[int, ...]:
    """An argparse type: comma-separated positive integers, e.g. ``1,6``."""
    try:
        v = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers like 1,6, got {text!r}") from None
    if not v or min(v) < 1:
        raise argparse.ArgumentTypeError("expected positive numbers")
    return v
