"""How late the registrar's event loop wakes while it solves: the solve on the loop, or in the
service's worker thread (``python -m fusionkit_services.registrar.lag_probe``).

A registrar of 4 sensors gets full clouds (``--points`` correspondences per pair, synthetic,
from known transforms with 1 cm noise); a probe task sleeps 10 ms again and again and records
how late it wakes, while the loop runs ``--solves`` solves either inline (``Registrar.solve``,
what the service did) or split as the service does now (snapshot on the loop, compute in a
worker thread of its own, apply on the loop). Prints one JSON line per mode.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time

import numpy as np
from scipy.spatial.transform import Rotation

from fusionkit.registration.registrar import Registrar, RegistrarSettings
from fusionkit.skeleton import JOINT_COUNT
from fusionkit_services.registrar.service import DaemonWorker

SENSORS = ("k0", "k1", "k2", "k3")
PROBE_S = 0.010


def filled_registrar(points: int, seed: int = 0) -> Registrar:
    """A registrar whose 6 pair clouds each hold ``points`` correspondences."""
    rng = np.random.default_rng(seed)
    reg = Registrar(RegistrarSettings(main_sensor="k0", cloud_capacity=points))
    for s in SENSORS:
        reg.add_frame(s, 0, np.zeros(0), np.zeros((0, JOINT_COUNT, 3)), np.zeros((0, 25)), [])
    for i, a in enumerate(SENSORS):
        for b in SENSORS[i + 1 :]:
            pair, _ = reg.pair(a, b)
            R = Rotation.from_euler("y", rng.uniform(-90, 90), degrees=True).as_matrix()
            t = rng.uniform(-2, 2, 3)
            while len(pair.cloud) < points:
                q = rng.uniform([-2, -1, 1], [2, 1, 5], (4096, 3))
                p = (q - t) @ R + rng.normal(0, 0.01, q.shape)  # b's camera -> a's: q = R p + t
                joints = rng.integers(0, JOINT_COUNT, len(q))
                pair.cloud.add(p, q, np.ones(len(q)), joints, 0)
    return reg


async def _probe(lags: list[float], stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    while not stop.is_set():
        t = loop.time()
        await asyncio.sleep(PROBE_S)
        lags.append((loop.time() - t - PROBE_S) * 1e3)


async def _run(reg: Registrar, solves: int, worker: bool) -> dict:
    lags, stop, solve_ms = [], asyncio.Event(), []
    solver = DaemonWorker("probe-solve")
    probe = asyncio.ensure_future(_probe(lags, stop))
    for k in range(solves):
        await asyncio.sleep(0.05)
        t_ns = (k + 1) * 1_000_000_000
        a = time.perf_counter()
        if worker:
            job = reg.begin_solve(t_ns)
            reg.finish_solve(await solver.submit(job.compute))
        else:
            reg.solve(t_ns)
        solve_ms.append((time.perf_counter() - a) * 1e3)
    stop.set()
    await probe
    lag = np.array(lags)
    return {
        "mode": "worker thread" if worker else "on the loop",
        "solves": solves,
        "solve_ms_median": round(float(np.median(solve_ms)), 1),
        "lag_ms_p50": round(float(np.percentile(lag, 50)), 1),
        "lag_ms_p99": round(float(np.percentile(lag, 99)), 1),
        "lag_ms_max": round(float(lag.max()), 1),
        "probes": len(lag),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=40_000, help="pairs per cloud (40000)")
    parser.add_argument("--solves", type=int, default=5, help="solves per mode (5)")
    args = parser.parse_args(argv)
    for worker in (False, True):
        reg = filled_registrar(args.points)
        print(json.dumps(asyncio.run(_run(reg, args.solves, worker))), flush=True)


if __name__ == "__main__":
    main()
