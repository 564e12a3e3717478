"""Helpers the benchmarks share: progress lines, CPU and load accounting, percentiles, argument
types and options, and the results' common header and output (imported by path: the benchmarks
run as ``python bench/<name>.py``, which puts this folder on ``sys.path``)."""

from __future__ import annotations

import argparse
import contextlib
import datetime
import hashlib
import importlib.metadata
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import numpy as np

__all__ = [
    "LoadMeter",
    "add_output_args",
    "cpu_s",
    "file_digests",
    "output_paths",
    "pct",
    "print_load",
    "positive_ints",
    "proc_cpu_s",
    "progress",
    "pyplot",
    "result_header",
    "rounded_loadavg",
    "save_figure",
    "stats",
    "supervised_services",
    "system_busy_s",
    "versions",
    "write_json",
    "write_results",
]

#: The checkout's root (bench/..): default result files live under its docs/.
ROOT = Path(__file__).resolve().parent.parent


def progress(msg: str) -> None:
    """A timestamped progress line on stderr."""
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ============================================================================ CPU and load


def cpu_s() -> float:
    """CPU seconds used by this process so far (all threads, Zenoh's included)."""
    t = os.times()
    return t.user + t.system


def proc_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid`` so far, from /proc (nan if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def system_busy_s() -> float:
    """Busy CPU seconds of the whole machine since boot (all cores), from /proc/stat."""
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except OSError:
        return float("nan")
    user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def rounded_loadavg(load: Iterable[float] | None = None) -> list[float]:
    """The 1/5/15-minute load averages (now, or the given ones), rounded to 0.01."""
    return [round(x, 2) for x in (os.getloadavg() if load is None else load)]


class LoadMeter:
    """CPU used over an interval, in cores (CPU seconds / wall seconds, from /proc): by this
    process, by the named other processes ``pids``, and by everything else on the machine.

    Use as ``with LoadMeter() as lm: ...`` then ``lm.result``, or ``start()`` / ``stop()``.
    ``stop(extra_cpu_s)`` counts CPU seconds the benchmark measured itself (child processes
    that report their own) as the benchmark's, not as other load. ``result``:
    ``wall_s``, ``loadavg_before`` / ``_after``, ``other_cores`` (the rest of the machine),
    ``bench_cores`` (this process + ``pids`` + extra), ``{name}_cores`` per pid, and with
    ``name`` given, ``{name}_cores`` of this process alone.
    """

    def __init__(self, pids: Mapping[str, int] | None = None, *, name: str | None = None):
        self.pids = dict(pids or {})
        self.name = name
        self.result: dict = {}

    def start(self) -> LoadMeter:
        self.t0, self.busy0, self.cpu0 = time.monotonic(), system_busy_s(), cpu_s()
        self.proc0 = {k: proc_cpu_s(p) for k, p in self.pids.items()}
        self.load_before = os.getloadavg()
        return self

    def stop(self, extra_cpu_s: float = 0.0) -> dict:
        wall = time.monotonic() - self.t0
        busy, ours = system_busy_s() - self.busy0, cpu_s() - self.cpu0
        procs = {k: proc_cpu_s(p) - self.proc0[k] for k, p in self.pids.items()}
        mine = ours + sum(procs.values()) + extra_cpu_s

        def cores(cpu: float) -> float | None:
            return round(cpu / wall, 3) if wall > 0 else None

        self.result = {
            "wall_s": round(wall, 2),
            "loadavg_before": rounded_loadavg(self.load_before),
            "loadavg_after": rounded_loadavg(),
            **{f"{k}_cores": cores(v) for k, v in procs.items()},
            **({f"{self.name}_cores": cores(ours)} if self.name else {}),
            "other_cores": cores(max(busy - mine, 0.0)),
            "bench_cores": cores(mine),
        }
        return self.result

    def __enter__(self) -> LoadMeter:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# ============================================================================ figures


def pct(values, q: float) -> float:
    """The ``q``-th percentile of ``values`` as a float (nan when there are none)."""
    v = np.asarray(values, dtype=np.float64)
    return float(np.percentile(v, q)) if v.size else float("nan")


def stats(values, unit: float, suffix: str, quantiles: Iterable[float] = (50, 99)) -> dict:
    """Count, mean, percentiles and max of ``values`` / ``unit`` (e.g. ns -> us: ``1e3, "us"``):
    ``{"n", "mean_us", "p50_us", "p99_us", "max_us"}``."""
    v = np.asarray(values, dtype=np.float64) / unit
    nan = float("nan")
    return {
        "n": int(v.size),
        f"mean_{suffix}": float(v.mean()) if v.size else nan,
        **{f"p{q:g}_{suffix}": pct(v, q) for q in quantiles},
        f"max_{suffix}": float(v.max()) if v.size else nan,
    }


def file_digests(paths: Iterable[Path]) -> dict[str, str]:
    """sha256 (12 hex digits) of each file, by its name: which version of the code ran."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()[:12] for p in paths}


# ============================================================================ arguments


def positive_ints(text: str) -> tuple[int, ...]:
    """An argparse type: comma-separated positive integers, e.g. ``1,6``."""
    try:
        v = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers like 1,6, got {text!r}") from None
    if not v or min(v) < 1:
        raise argparse.ArgumentTypeError("expected positive numbers")
    return v


def add_output_args(
    parser: argparse.ArgumentParser,
    name: str,
    quick_help: str = "smoke run, outputs in the temp dir",
) -> None:
    """--quick, --json and --png; the results default to ``docs/bench-{name}.json`` and the
    chart to ``docs/img/bench-{name}.png`` (see ``output_paths``)."""
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--json", type=Path, help=f"result file (docs/bench-{name}.json)")
    parser.add_argument("--png", type=Path, help=f"chart (docs/img/bench-{name}.png)")


def output_paths(args: argparse.Namespace, name: str) -> tuple[Path, Path]:
    """(result file, chart) of a run: --json / --png, else docs/ (a --quick run: the temp dir)."""
    tmp = Path(tempfile.gettempdir())
    quick = args.quick
    json_path = args.json or (
        tmp / f"bench-{name}-quick.json" if quick else ROOT / "docs" / f"bench-{name}.json"
    )
    png_path = args.png or (
        tmp / f"bench-{name}-quick.png" if quick else ROOT / "docs" / "img" / f"bench-{name}.png"
    )
    return json_path, png_path


# ============================================================================ results


def versions(*dists: str) -> dict:
    """The Python version and those of the named distributions that are installed."""
    out = {"python": platform.python_version()}
    for dist in dists:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            out[dist] = importlib.metadata.version(dist)
    return out


def result_header(script: str, *dists: str) -> dict:
    """The first entries of every result file: which benchmark, its command line, when, on
    which machine, with which versions of Python and of ``dists``."""
    return {
        "benchmark": f"bench/{script}",
        "command": f"python bench/{script}" + "".join(f" {a}" for a in sys.argv[1:]),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
        },
        "versions": versions(*dists),
    }


def print_load(load: dict, rest: str) -> None:
    """After a blank line: the load averages at the start and the end of the run (``load``'s
    ``loadavg_start`` / ``loadavg_end``), then ``rest`` (the benchmark's own load figures)."""
    print()
    print(
        f"Load average (1/5/15 min) before {load['loadavg_start']}, after {load['loadavg_end']}"
        + rest
    )


def write_json(res: dict, json_path: Path) -> None:
    """The result file: JSON, numpy floats as floats, its folder made if need be."""
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(res, indent=1, default=float) + "\n")


def write_results(
    res: dict, json_path: Path, png_path: Path, plot: Callable[[dict, Path], None]
) -> None:
    """The result file (:func:`write_json`) and the chart, then a progress line."""
    write_json(res, json_path)
    plot(res, png_path)
    progress(f"wrote {json_path} and {png_path}")


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display; imported only when a chart is drawn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    """Lay ``fig`` out, write it to ``path`` (110 dpi, folders made) and close it."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    pyplot().close(fig)


# ============================================================================ fusionkit up


def supervised_services(up_pid: int) -> dict[str, int]:
    """The supervised children of ``up``: name -> pid (kinect-images apart from kinect-capture;
    a warm spare, started with ``FUSIONKIT_SPARE=1``, as ``NAME (spare)``: this reads the
    environment a process started with, so call it before any service is restarted)."""
    pids = {}
    for task in Path(f"/proc/{up_pid}/task").iterdir():
        children = (task / "children").read_text().split()
        for pid in map(int, children):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            module = next((a.decode() for a in cmd if a.startswith(b"fusionkit_services.")), "")
            name = module.removeprefix("fusionkit_services.").replace("_", "-")
            if b"--no-bodies" in cmd:
                name = "kinect-images"
            with contextlib.suppress(OSError):
                if b"FUSIONKIT_SPARE=1" in Path(f"/proc/{pid}/environ").read_bytes().split(b"\0"):
                    name += " (spare)"
            if name:
                pids[name] = pid
    return pids
