"""How long the simulator takes: a 2-minute, 4-sensor, 1-person recording (target: < 30 s).

Run: python bench/bench_simulate.py [--repeat N] [--quick]

Prints three figures: the simulation itself (in memory), the simulation written to a recording
file, and as a baseline in the same run the bare forward kinematics of the same motion (the
floor: producing the true poses, no tracker). Ratios are printed against that baseline.
--quick: a smoke run, one repeat of each (the same as --repeat 1).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from fusionkit.sim.body import DEFAULT_BUILDS, forward_kinematics
from fusionkit.sim.motion import MotionGenerator
from fusionkit.sim.record import write_simulation
from fusionkit.sim.rig import GRID_HZ, default_rig, simulate

DURATION_S = 120.0


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, help="runs of each, the best counts (3)")
    parser.add_argument("--quick", action="store_true", help="smoke run: one repeat of each")
    args = parser.parse_args()
    args.repeat = args.repeat or (1 if args.quick else 3)
    spec = default_rig(n_sensors=4, n_people=1, seed=0)

    def poses_only():
        gen = MotionGenerator("natural", DEFAULT_BUILDS[0], np.random.default_rng(0), GRID_HZ)
        forward_kinematics(DEFAULT_BUILDS[0], gen.take(int(DURATION_S * GRID_HZ)))

    def in_memory():
        simulate(spec, DURATION_S)

    with tempfile.TemporaryDirectory() as tmp:
        counter = iter(range(10**6))

        def to_file():
            write_simulation(spec, DURATION_S, Path(tmp) / f"run{next(counter)}.jsonl.gz")

        base = _best(poses_only, args.repeat)
        mem = _best(in_memory, args.repeat)
        rec = _best(to_file, args.repeat)
    print(f"2-minute rig (4 sensors, 1 person, natural movement), best of {args.repeat}:")
    print(f"  true poses only (baseline)     {base:7.3f} s")
    print(f"  simulate, in memory            {mem:7.3f} s   ({mem / base:5.1f} x baseline)")
    print(f"  simulate to .jsonl.gz file     {rec:7.3f} s   ({rec / base:5.1f} x baseline)")
    print(f"  target: under 30 s -> {'met' if rec < 30 else 'NOT met'}")


if __name__ == "__main__":
    main()
