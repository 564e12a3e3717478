"""Decoding a fused frame's users: every kind of array checked once for all users, beside the
user-by-user path it replaced (which still decodes a frame with a null joint).

Run: python bench/bench_decode.py [--rounds N] [--quick] [--json PATH]

The frame is ``bench_exporter``'s (every joint fused, the size of a real one), at 2 and 6
users; the two paths run alternately, ``--rounds`` rounds (7) of 300 decodes each, on the
parsed JSON (orjson's parse, the same for both, is left out). Prints the medians and their
ratio; writes ``docs/bench-decode.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import benchutil
import numpy as np
import orjson
from bench_exporter import _frame
from benchutil import progress, result_header, rounded_loadavg

from fusionkit.mesh.messages import FusedUserMsg, fusion

CALLS = 300


def _us_per_call(fn) -> float:
    t0 = time.perf_counter_ns()
    for _ in range(CALLS):
        fn()
    return (time.perf_counter_ns() - t0) / CALLS / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7, help="interleaved rounds (7)")
    benchutil.add_output_args(parser, "decode", "2 rounds, results in the temp dir")
    args = parser.parse_args()
    rounds = 2 if args.quick else args.rounds
    json_path, _ = benchutil.output_paths(args, "decode")
    res = result_header("bench_decode.py", "numpy", "orjson")
    res["loadavg_start"] = rounded_loadavg()
    base = _frame(1, np.random.default_rng(0))
    res["rows"] = {}
    for n in (2, 6):
        users = tuple(
            dataclasses.replace(base.users[i % len(base.users)], user_id=i) for i in range(n)
        )
        d = orjson.loads(dataclasses.replace(base, users=users).encode())
        raw, t_ns, seq = d["users"], d["t_ns"], d["seq"]
        assert fusion._arrays_at_once(raw) is not None  # the fast path is taken

        def one_by_one(raw=raw, t_ns=t_ns, seq=seq):
            return [
                FusedUserMsg._from_content(u, f"users[{i}]", t_ns, seq) for i, u in enumerate(raw)
            ]

        fast, slow = [], []
        for _ in range(rounds):
            fast.append(_us_per_call(lambda raw=raw, t=t_ns, s=seq: fusion.decode_users(raw, t, s)))
            slow.append(_us_per_call(one_by_one))
        row = {"at_once_us": float(np.median(fast)), "one_by_one_us": float(np.median(slow))}
        row["ratio"] = row["at_once_us"] / row["one_by_one_us"]
        res["rows"][str(n)] = row
        progress(f"{n} users done")
    res["loadavg_end"] = rounded_loadavg()
    print(f"fused frame users decoded (parsed JSON in), median of {rounds} rounds, us:")
    for n, row in res["rows"].items():
        print(f"  {n} users: at once {row['at_once_us']:6.0f}   one by one "
              f"{row['one_by_one_us']:6.0f}   ratio {row['ratio']:.2f}")  # fmt: skip
    benchutil.write_json(res, json_path)
    progress(f"wrote {json_path}")


if __name__ == "__main__":
    main()
