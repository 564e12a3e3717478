"""How long a restarted capture process takes to publish, beside a bare interpreter's start.

Run: python bench/bench_startup.py [--runs N] [--busy N] [--quick] [--json PATH]

``--busy N`` runs N busy processes (a Python loop each) for the bench's length: a loaded
machine, as a camera host that also renders or a laptop running the whole mesh.

A seed (mesh-clock on a free loopback port) runs throughout; each round spawns, in turn,

* the floor: ``python -c "import numpy, zenoh, asyncio, uvloop, orjson"`` (the libraries
  every service needs), timed to its exit;
* twice ``python -m fusionkit_services.kinect_capture --source sim`` (two simulated sensors,
  a state folder of the round's own, one scene time base ``--start-at`` per round, as
  ``fusionkit up`` and the fault test give them), timed from the spawn to its ``started``
  log line (the interpreter and the imports) and to ``publishing`` (its first frames are
  due), then stopped with SIGINT: the first ("cold") has no cached clock and waits for its
  first poll, and runs 12 s so that its clocks sync and are cached; the second ("cached")
  starts from that cache, as a restarted one does (issue 17);
* a third from the same cache as a warm spare (``FUSIONKIT_SPARE=1``, as ``fusionkit up`` and
  ``fusionkit supervise`` keep one): once its imports are done (its CPU time still for half a
  second) it is sent ``go``, and timed from that line, as a supervisor's restart is.

Prints the medians and writes ``docs/bench-startup.json``; no chart (a handful of numbers).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time

import benchutil
import numpy as np
from benchutil import progress, result_header, rounded_loadavg
from meshprocs import free_port

FLOOR = "import numpy, zenoh, asyncio, uvloop, orjson"
#: Seconds a capture may take to log ``publishing`` before the round fails (a hang).
HANG_S = 60.0
#: Seconds the first capture of a round runs after it publishes: its sensors' clocks sync
#: (several polls) and are cached, as they are for a process that ran a while and died.
SYNC_S = 12.0


def _floor_s() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", FLOOR], check=True)
    return time.perf_counter() - t0


def _cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def _until_idle(proc: subprocess.Popen, still_s: float = 0.5) -> None:
    """Until ``proc`` has used no CPU for ``still_s`` (a spare that finished its imports)."""
    t_end = time.perf_counter() + HANG_S
    last, since = _cpu_ticks(proc.pid), time.perf_counter()
    while time.perf_counter() - since < still_s:
        if time.perf_counter() > t_end or proc.poll() is not None:
            raise SystemExit(f"the spare did not settle within {HANG_S:.0f} s")
        time.sleep(0.05)
        if (now := _cpu_ticks(proc.pid)) != last:
            last, since = now, time.perf_counter()


def _capture_s(
    seed: str, state_dir: str, instance: str, start_at_ns: int, keep_s: float, spare: bool
) -> dict[str, float]:
    """Seconds from the spawn (a spare: from its ``go``) to the ``started`` and
    ``publishing`` lines of one capture, which then runs on for ``keep_s`` (long enough for
    its clocks to sync and be cached)."""
    env = {**os.environ, "XDG_STATE_HOME": state_dir, "PYTHONUNBUFFERED": "1"}
    if spare:
        env["FUSIONKIT_SPARE"] = "1"
    argv = [
        sys.executable, "-m", "fusionkit_services.kinect_capture", "--listen",
        "tcp/127.0.0.1:0", "--connect", seed, "--no-multicast", "--instance", instance,
        "--source", "sim", "--sensor-id", "kinect-2", "--sensor-id", "kinect-3",
        "--start-at", str(start_at_ns),
    ]  # fmt: skip
    t0 = time.perf_counter()
    stdin = subprocess.PIPE if spare else None
    proc = subprocess.Popen(argv, stdin=stdin, stderr=subprocess.PIPE, text=True, env=env)
    marks: dict[str, float] = {}
    try:
        if spare:
            assert proc.stdin is not None
            _until_idle(proc)
            t0 = time.perf_counter()
            proc.stdin.write("go\n")
            proc.stdin.flush()
        assert proc.stderr is not None
        for line in proc.stderr:
            for mark in ("started", "publishing"):
                if f" {mark} " in line and mark not in marks:
                    marks[mark] = time.perf_counter() - t0
            if "publishing" in marks or time.perf_counter() - t0 > HANG_S:
                break
        time.sleep(keep_s)  # a few log lines at most meanwhile: the pipe does not fill
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=HANG_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if "publishing" not in marks:
        raise SystemExit(f"capture {instance}: no 'publishing' line within {HANG_S:.0f} s")
    return marks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="rounds (5)")
    parser.add_argument("--busy", type=int, default=0, help="busy processes beside it (0)")
    benchutil.add_output_args(parser, "startup", "2 rounds, results in the temp dir")
    args = parser.parse_args()
    runs = 2 if args.quick else args.runs
    json_path, _ = benchutil.output_paths(args, "startup")
    port = free_port()
    seed = f"tcp/127.0.0.1:{port}"
    clock = subprocess.Popen(
        [sys.executable, "-m", "fusionkit_services.mesh_clock", "--listen", seed,
         "--no-multicast", "--instance", "clock"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    load0 = rounded_loadavg()
    rows: dict[str, list[float]] = {"floor_s": [], "cold_started_s": [], "cold_publishing_s": []}
    rows |= {"cached_started_s": [], "cached_publishing_s": []}
    rows |= {"spare_started_s": [], "spare_publishing_s": []}
    try:
        time.sleep(1.0)  # the seed listens (a capture keeps retrying until it does)
        for r in range(runs):
            progress(f"round {r + 1}/{runs}")
            rows["floor_s"].append(_floor_s())
            start_at = time.time_ns()  # the scene's time base, as `fusionkit up` gives one
            with tempfile.TemporaryDirectory() as state:
                for kind, keep_s in (("cold", SYNC_S), ("cached", 0.0), ("spare", 0.0)):
                    # the later ones find the clock offsets the first one cached
                    marks = _capture_s(seed, state, f"c{r}", start_at, keep_s, kind == "spare")
                    rows[f"{kind}_started_s"].append(marks["started"])
                    rows[f"{kind}_publishing_s"].append(marks["publishing"])
    finally:
        for p in busy:
            p.kill()
            p.wait()
        clock.send_signal(signal.SIGINT)
        clock.wait(timeout=HANG_S)
    med = {k: float(np.median(v)) for k, v in rows.items()}
    print(f"capture process start, {runs} rounds, median s [min-max]:")
    for k, v in rows.items():
        print(f"  {k:22s} {med[k]:6.3f} [{min(v):.3f}-{max(v):.3f}]")
    ratio = med["cached_publishing_s"] / med["floor_s"]
    print(f"  restart (cached clock) -> publishing: {ratio:.2f} x the bare interpreter's start")
    spare_ratio = med["spare_publishing_s"] / med["floor_s"]
    print(f"  warm spare's go -> publishing: {spare_ratio:.2f} x the bare interpreter's start")
    res = result_header("bench_startup.py", "eclipse-zenoh", "numpy")
    res |= {"runs": runs, "busy_processes": args.busy, "floor": FLOOR}
    res |= {"seconds": rows, "median_s": med}
    res |= {"publishing_floor_ratio": ratio, "spare_publishing_floor_ratio": spare_ratio}
    res["loadavg_start"] = load0
    res["loadavg_end"] = rounded_loadavg()
    benchutil.write_json(res, json_path)
    progress(f"wrote {json_path}")


if __name__ == "__main__":
    main()
