"""The hand-over from Zenoh's callback thread to a service's event loop, beside its floor.

Run: python bench/bench_handoff.py [--frames N] [--quick] [--json PATH]

Every service receives on Zenoh's callback thread and works on its asyncio loop (uvloop), so
each message pays one hand-over between the two threads. Measured here, at 30 Hz:

* floor: a plain Python thread hands ``time.time_ns()`` to the loop with
  ``loop.call_soon_threadsafe(queue.put_nowait, t)``; latency = the consumer's time - t;
* mesh: a publisher process puts a 3.7 kB payload (a 2-user fused frame's size) on a loopback
  Zenoh session; this process's ``AsyncSubscriber`` (the services' own) yields it; latency =
  the consumer's time - ``t_received_ns`` (taken first thing in Zenoh's callback).

Prints p50 / p90 / p99 of both and their ratio; writes ``docs/bench-handoff.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import threading
import time

import benchutil
import numpy as np
import uvloop
from benchutil import progress, result_header, rounded_loadavg
from meshprocs import free_port

from fusionkit.mesh.session import MeshSettings, close_session, open_session
from fusionkit.mesh.subscriber import AsyncSubscriber

PERIOD_S = 1 / 30
PAYLOAD = 3700
WARMUP = 20
KEY = "bench/handoff"

_PUBLISHER = """
import json, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("listen/endpoints", "[]")
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
p = s.declare_publisher(sys.argv[2])
time.sleep(1.0)  # linked to the subscriber's session
for _ in range(int(sys.argv[3])):
    p.put(b"x" * int(sys.argv[4]))
    time.sleep(float(sys.argv[5]))
s.close()
"""


async def _floor(n: int) -> list[int]:
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[int] = asyncio.Queue()

    def producer() -> None:
        for _ in range(n):
            time.sleep(PERIOD_S)
            loop.call_soon_threadsafe(queue.put_nowait, time.time_ns())

    thread = threading.Thread(target=producer)
    thread.start()
    out = []
    for _ in range(n):
        t_put = await queue.get()
        out.append(time.time_ns() - t_put)
    thread.join()
    return out


async def _mesh(n: int) -> list[int]:
    seed = f"tcp/127.0.0.1:{free_port()}"
    session = await open_session(MeshSettings(listen=(seed,), multicast=False))
    sub = AsyncSubscriber(session, KEY, maxlen=64)
    argv = [sys.executable, "-c", _PUBLISHER, seed, KEY, str(n), str(PAYLOAD), str(PERIOD_S)]
    pub = subprocess.Popen(argv)
    out: list[int] = []
    try:
        async for r in sub:
            out.append(time.time_ns() - r.t_received_ns)
            if len(out) >= n:
                break
    finally:
        pub.wait(timeout=60)
        sub.close()
        await close_session(session)
    return out


def _quantiles_us(ns: list[int]) -> dict[str, float]:
    a = np.asarray(ns[WARMUP:], dtype=np.float64) / 1e3
    return {f"p{q}": float(np.percentile(a, q)) for q in (50, 90, 99)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600, help="hand-overs per side (600)")
    benchutil.add_output_args(parser, "handoff", "120 hand-overs, results in the temp dir")
    args = parser.parse_args()
    n = 120 if args.quick else args.frames
    json_path, _ = benchutil.output_paths(args, "handoff")
    load0 = rounded_loadavg()
    progress(f"floor: a Python thread -> the loop, {n} hand-overs at 30 Hz")
    floor = uvloop.run(_floor(n))
    progress(f"mesh: Zenoh callback -> AsyncSubscriber, {n} samples at 30 Hz")
    mesh = uvloop.run(_mesh(n))
    res = result_header("bench_handoff.py", "eclipse-zenoh", "uvloop")
    res |= {"frames": n, "floor_us": _quantiles_us(floor), "mesh_us": _quantiles_us(mesh)}
    res["ratio_p50"] = res["mesh_us"]["p50"] / res["floor_us"]["p50"]
    res |= {"loadavg_start": load0, "loadavg_end": rounded_loadavg()}
    print(f"hand-over to the event loop (uvloop), 30 Hz, {n - WARMUP} timed, us:")
    for name in ("floor", "mesh"):
        q = res[f"{name}_us"]
        print(f"  {name:6s} p50 {q['p50']:7.0f}  p90 {q['p90']:7.0f}  p99 {q['p99']:7.0f}")
    print(f"  mesh / floor at p50: {res['ratio_p50']:.2f}")
    benchutil.write_json(res, json_path)
    progress(f"wrote {json_path}")


if __name__ == "__main__":
    main()
