"""Queries against an overloaded queryable: how soon a dropped query hears "busy".

Run: python bench/bench_query_busy.py [--queries N] [--json PATH]

Two Zenoh peer sessions in this process on tcp/127.0.0.1 (multicast off), an `AsyncQueryable`
with the services' queue of 64. First the floor: N queries answered one after the other (the
handler returns at once). Then the handler is held, 64 queries fill the queue, and each new
query evicts the one that waited longest, which gets the error reply ``busy: query queue full
...``: the figure is the time from sending the new query to the evicted one's reply arriving
(``time.perf_counter``, same process). What it shows: an overloaded service tells its querier
at once, instead of leaving it to its timeout (before, the query was finalised with no reply,
which reads as "no such service").
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import sys
import time
from pathlib import Path

import benchutil
from benchutil import progress, rounded_loadavg, stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusionkit.mesh.bridge import AsyncQueryable, aget  # noqa: E402
from fusionkit.mesh.queries import BUSY  # noqa: E402
from tests.integration.meshutil import async_wait_until, loopback_pair  # noqa: E402

KEY = "bench/busy"
#: The queue of a service's queryable (ServiceContext.queryable: AsyncQueryable's default).
QUEUE = 64
#: A query may take this long (s) before Zenoh times it out: far beyond any figure here.
TIMEOUT_S = 30.0


async def _measure(queries: int) -> dict:
    async with loopback_pair(prefix="bench").open() as (served, asking):
        gate = asyncio.Event()
        gate.set()

        async def handler(_req):
            await gate.wait()
            return [(KEY, b"ok")]

        qbl = AsyncQueryable(served, KEY, handler, maxlen=QUEUE)
        await async_wait_until(lambda: aget(asking, KEY, timeout_s=0.5), what="the queryable")

        answered = []
        for _ in range(queries):
            t0 = time.perf_counter_ns()
            replies = await aget(asking, KEY, timeout_s=TIMEOUT_S)
            answered.append(time.perf_counter_ns() - t0)
            assert [r.ok for r in replies] == [True], replies
        progress(f"floor: {queries} queries answered")

        gate.clear()
        base = qbl.received

        def ask() -> asyncio.Task:
            return asyncio.create_task(aget(asking, KEY, timeout_s=TIMEOUT_S))

        held = ask()  # the one in the handler
        await async_wait_until(lambda: qbl.received == base + 1, what="the handler held")
        waiting = collections.deque(ask() for _ in range(QUEUE))
        await async_wait_until(lambda: qbl.received == base + 1 + QUEUE, what="the queue full")
        refused = []
        for _ in range(queries):
            oldest = waiting.popleft()
            t0 = time.perf_counter_ns()
            waiting.append(ask())  # evicts `oldest`
            replies = await oldest
            refused.append(time.perf_counter_ns() - t0)
            assert len(replies) == 1 and not replies[0].ok, replies
            assert replies[0].error is not None and replies[0].error.startswith(BUSY)
        progress(f"overload: {queries} queries refused busy")
        gate.set()
        await asyncio.gather(held, *waiting)
        busy = qbl.busy
        await qbl.aclose()
    return {
        "answered": stats(answered, 1e6, "ms"),
        "busy_reply": stats(refused, 1e6, "ms"),
        "busy_counted": busy,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queries", type=int, default=1000, help="queries per phase (1000)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    load_start = rounded_loadavg()
    figures = asyncio.run(_measure(args.queries))
    res = {
        **benchutil.result_header("bench_query_busy.py", "eclipse-zenoh"),
        "queue": QUEUE,
        **figures,
        "load": {"loadavg_start": load_start, "loadavg_end": rounded_loadavg()},
    }
    a, b = res["answered"], res["busy_reply"]
    print(f"answered query round trip: p50 {a['p50_ms']:.2f} ms, p99 {a['p99_ms']:.2f} ms, "
          f"max {a['max_ms']:.2f} ms (n={a['n']})")  # fmt: skip
    print(f"busy reply after eviction: p50 {b['p50_ms']:.2f} ms, p99 {b['p99_ms']:.2f} ms, "
          f"max {b['max_ms']:.2f} ms (n={b['n']}; counted busy {res['busy_counted']})")  # fmt: skip
    benchutil.print_load(res["load"], "")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1) + "\n")
        progress(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
