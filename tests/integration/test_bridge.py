"""The asyncio bridge and liveliness helpers on two real Zenoh peers over 127.0.0.1."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh

from fusionkit.mesh.bridge import (
    AsyncQueryable,
    AsyncSubscriber,
    DropOldestBuffer,
    LatchedPublisher,
    QueryRequest,
    Reply,
    aget,
    control_publisher,
    latched_subscriber,
    put_blocking,
    stream_publisher,
    wait_matching,
)
from fusionkit.mesh.liveliness import AliveEvent, AliveWatcher, declare_alive, list_alive
from fusionkit.mesh.queries import BUSY, CLOSING
from fusionkit.mesh.session import close_session, open_session, zenoh_config
from tests.integration.meshutil import (
    MeshPair,
    async_wait_until,
    wait_subscribed,
    wait_until,
)

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
P = "fusionkit/test"

#: Seconds to wait for something that arrives in milliseconds on loopback: a guard against a
#: hang, not a claim about this machine's speed.
HANG_S = 15.0
#: A query timeout far beyond any loopback round trip. "Answered promptly, not at the timeout"
#: is checked as "within half of it", so neither a loaded machine nor a broken finalisation
#: (which would wait the whole timeout) can be mistaken for the other.
QUERY_TIMEOUT_S = 20.0


async def _next(stream, timeout_s: float = HANG_S):
    """The next item of an async iterator, or fail after `timeout_s` seconds."""
    return await asyncio.wait_for(anext(stream), timeout_s)


async def _wait_queryable(session: zenoh.Session, selector: str) -> list[Reply]:
    """Query until some queryable answers (its declaration has reached `session`)."""
    return await async_wait_until(
        lambda: aget(session, selector, timeout_s=0.5), what=f"an answer to {selector}"
    )


# ------------------------------------------------------------------------------ buffer


class _CountingLoop:
    """Stands in for the event loop: records the wake-ups a buffer schedules."""

    def __init__(self) -> None:
        self.wakeups: list = []

    def call_soon_threadsafe(self, callback, *args):
        self.wakeups.append(callback)


def test_a_burst_from_several_threads_schedules_one_wake_up():
    loop = _CountingLoop()
    buf: DropOldestBuffer[tuple[int, int]] = DropOldestBuffer(4, loop=loop)

    def producer(t: int) -> None:
        for i in range(500):
            buf.push((t, i))

    threads = [threading.Thread(target=producer, args=(t,)) for t in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(loop.wakeups) == 1
    assert (buf.received, buf.dropped, len(buf)) == (1000, 996, 4)
    assert {item[1] for item in buf.drain_nowait()} <= set(range(496, 500))  # newest only
    loop.wakeups[0]()  # the loop runs the wake-up ...
    buf.push((0, 500))
    assert len(loop.wakeups) == 2  # ... so the next burst schedules a new one


def test_a_push_into_a_closed_loop_counts_as_dropped():
    loop = asyncio.new_event_loop()
    loop.close()
    evicted: list[int] = []
    buf: DropOldestBuffer[int] = DropOldestBuffer(4, loop=loop, on_evict=evicted.append)
    buf.push(1)
    buf.push(2)
    assert (buf.received, buf.dropped, len(buf), buf.closed) == (2, 2, 0, True)
    assert evicted == []  # on_evict only ever runs on the loop


# ------------------------------------------------------------------------------ pub/sub


def test_samples_arrive_in_order_with_their_metadata(mesh_pair: MeshPair):
    async def main():
        async with mesh_pair.open() as (sa, sb), AsyncSubscriber(sb, f"{P}/order/**") as sub:
            pub = stream_publisher(sa, f"{P}/order/s1")
            await wait_subscribed(pub)
            t0 = time.time_ns()
            for i in range(50):
                pub.put(b'{"i":%d}' % i, attachment=b"seq=%d" % i)
            got = [await _next(sub) for _ in range(50)]
            pub.undeclare()
            return t0, got, sub.received, sub.dropped

    t0, got, received, dropped = asyncio.run(main())
    assert [r.payload for r in got] == [b'{"i":%d}' % i for i in range(50)]
    assert [r.attachment for r in got] == [b"seq=%d" % i for i in range(50)]
    assert {r.key for r in got} == {f"{P}/order/s1"}
    assert {r.encoding for r in got} == {"application/json"}
    assert all(t0 <= r.t_received_ns <= time.time_ns() for r in got)
    assert [r.t_received_ns for r in got] == sorted(r.t_received_ns for r in got)
    assert (received, dropped) == (50, 0)


def test_wait_matching_is_false_without_a_subscriber_and_true_once_one_is_declared(
    mesh_pair: MeshPair,
):
    async def main():
        async with mesh_pair.open() as (sa, sb):
            pub = control_publisher(sa, f"{P}/matching/s1")
            alone = await wait_matching(pub, 0.3)  # nobody subscribes: the timeout
            async with AsyncSubscriber(sb, f"{P}/matching/**") as sub:
                matched = await wait_matching(pub, HANG_S)
                await put_blocking(pub, b'{"i":1}')  # a put after the match is not lost
                got = await _next(sub)
            pub.undeclare()
            return alone, matched, got.payload

    assert asyncio.run(main()) == (False, True, b'{"i":1}')


def test_a_flood_into_a_small_buffer_keeps_the_newest_samples(mesh_pair: MeshPair):
    n = 200

    async def main():
        async with mesh_pair.open() as (sa, sb):
            sub = AsyncSubscriber(sb, f"{P}/flood", maxlen=8)
            pub = control_publisher(sa, f"{P}/flood")  # BLOCK: every put reaches the buffer
            await wait_subscribed(pub)
            for i in range(n):
                pub.put(b"%d" % i)
            # The consumer is "slow": it reads nothing until the whole flood has arrived.
            await async_wait_until(lambda: sub.received == n, what=f"{n} samples received")
            kept = [int((await _next(sub)).payload) for _ in range(sub.pending)]
            counts = sub.received, sub.dropped, sub.pending
            sub.close()
            pub.undeclare()
            return kept, counts

    kept, (received, dropped, pending) = asyncio.run(main())
    assert kept == list(range(n - 8, n))
    assert (received, dropped, pending) == (n, n - 8, 0)


def test_a_slow_consumer_loses_old_samples_but_sees_the_last_one(mesh_pair: MeshPair):
    n = 300

    async def main():
        async with mesh_pair.open() as (sa, sb):
            sub = AsyncSubscriber(sb, f"{P}/slow", maxlen=8)
            pub = control_publisher(sa, f"{P}/slow")
            await wait_subscribed(pub)
            seen: list[int] = []

            async def consume():
                async for r in sub:
                    seen.append(int(r.payload))
                    await asyncio.sleep(0.002)  # the slowness under test, not synchronisation

            consumer = asyncio.create_task(consume())
            for i in range(n):
                if i % 50 == 0:
                    await put_blocking(pub, b"%d" % i)  # lets the consumer run now and then
                else:
                    pub.put(b"%d" % i)
            await async_wait_until(lambda: seen and seen[-1] == n - 1, what="the last sample")
            sub.close()
            await asyncio.wait_for(consumer, 5.0)  # close() ends the iteration
            pub.undeclare()
            return seen, sub.received, sub.dropped

    seen, received, dropped = asyncio.run(main())
    assert received == n
    assert seen == sorted(seen) and len(set(seen)) == len(seen)  # order kept, no duplicates
    assert seen[-1] == n - 1
    assert dropped > 0
    assert len(seen) + dropped == n


def test_a_callback_after_the_event_loop_closed_counts_as_dropped(mesh_pair: MeshPair):
    sa = zenoh.open(zenoh_config(mesh_pair.a))
    sb = zenoh.open(zenoh_config(mesh_pair.b))
    try:

        async def declare():
            return AsyncSubscriber(sb, f"{P}/orphan")

        sub = asyncio.run(declare())  # the loop is closed when run() returns
        pub = sa.declare_publisher(f"{P}/orphan")
        wait_until(lambda: pub.matching_status.matching, what="subscriber declared")
        pub.put(b"after the loop")
        wait_until(lambda: sub.dropped == 1, what="the orphan sample counted as dropped")
        assert sub.received == 1
        sub.close()
        sub.close()  # idempotent
    finally:
        sb.close()
        sa.close()


# ------------------------------------------------------------------------------ queries


def test_aget_gets_the_replies_of_an_async_queryable(mesh_pair: MeshPair):
    seen: list[QueryRequest] = []

    async def handler(req: QueryRequest):
        seen.append(req)
        await asyncio.sleep(0)  # handlers are coroutines
        return [(f"{P}/info/s1", b'{"echo": %s}' % (req.payload or b"null"))]

    async def main():
        async with mesh_pair.open() as (sa, sb):
            qbl = AsyncQueryable(sa, f"{P}/info/s1", handler)
            await _wait_queryable(sb, f"{P}/info/s1")
            before = qbl.answered
            t0, t_sent = time.monotonic(), time.time_ns()
            replies = await aget(
                sb, f"{P}/info/s1?fmt=json;v=1", payload=b'"ping"', timeout_s=QUERY_TIMEOUT_S
            )
            elapsed, t_back = time.monotonic() - t0, time.time_ns()
            answered = qbl.answered - before
            await qbl.aclose()
            return replies, elapsed, answered, qbl.errors, (t_sent, t_back)

    replies, elapsed, answered, errors, (t_sent, t_back) = asyncio.run(main())
    assert replies == [Reply(f"{P}/info/s1", b'{"echo": "ping"}', True, None)]
    assert elapsed < QUERY_TIMEOUT_S / 2  # done when the queryable finalises, not at the timeout
    assert (answered, errors) == (1, 0)
    req = seen[-1]
    assert req == QueryRequest(f"{P}/info/s1", {"fmt": "json", "v": "1"}, b'"ping"')
    # both ends stamped on Zenoh's threads: the query's arrival, then the reply's, in between
    assert t_sent <= req.t_received_ns <= replies[0].t_arrived_ns <= t_back


def test_a_handler_that_raises_gives_an_error_reply_promptly(mesh_pair: MeshPair):
    async def handler(req: QueryRequest):
        if req.parameters.get("fail") == "1":
            raise ValueError("boom")
        return [(f"{P}/fragile", b"fine")]

    async def main():
        async with mesh_pair.open() as (sa, sb):
            qbl = AsyncQueryable(sa, f"{P}/fragile", handler)
            await _wait_queryable(sb, f"{P}/fragile")
            t0 = time.monotonic()
            replies = await aget(sb, f"{P}/fragile?fail=1", timeout_s=QUERY_TIMEOUT_S)
            elapsed = time.monotonic() - t0
            after = await aget(sb, f"{P}/fragile", timeout_s=QUERY_TIMEOUT_S)  # still serving
            qbl.close()
            return replies, elapsed, after, qbl.errors

    replies, elapsed, after, errors = asyncio.run(main())
    assert replies == [Reply(f"{P}/fragile", b"ValueError: boom", False, "ValueError: boom")]
    assert elapsed < QUERY_TIMEOUT_S / 2
    assert errors == 1
    assert [r.payload for r in after] == [b"fine"]


def test_a_wildcard_query_is_answered_for_every_matching_key(mesh_pair: MeshPair):
    registry = {"s1": b'{"sensor":"s1"}', "s2": b'{"sensor":"s2"}'}

    def handler(req: QueryRequest):  # a plain function is accepted too
        wanted = zenoh.KeyExpr(req.key_expr)
        for sensor, info in registry.items():
            key = f"{P}/sensors/{sensor}/info"
            if zenoh.KeyExpr(key).intersects(wanted):
                yield key, info

    async def main():
        async with mesh_pair.open() as (sa, sb):
            qbl = AsyncQueryable(sa, f"{P}/sensors/*/info", handler)
            await _wait_queryable(sb, f"{P}/sensors/s1/info")
            star = await aget(sb, f"{P}/sensors/*/info")
            everything = await aget(sb, f"{P}/**")
            one = await aget(sb, f"{P}/sensors/s2/info")
            qbl.close()
            return star, everything, one

    star, everything, one = asyncio.run(main())
    expected = [(f"{P}/sensors/{s}/info", info) for s, info in registry.items()]
    assert sorted((r.key, r.payload) for r in star) == expected
    assert sorted((r.key, r.payload) for r in everything) == expected
    assert [(r.key, r.payload) for r in one] == expected[1:]


def test_a_query_evicted_from_a_full_queryable_is_finalised_at_once(mesh_pair: MeshPair):
    async def main():
        async with mesh_pair.open() as (sa, sb):
            gate = asyncio.Event()
            entered: list[str] = []

            async def handler(req: QueryRequest):
                entered.append(req.parameters["n"])
                if req.parameters["n"] != "probe":
                    await gate.wait()
                return [(f"{P}/busy", req.parameters["n"].encode())]

            qbl = AsyncQueryable(sa, f"{P}/busy", handler, maxlen=1)
            await _wait_queryable(sb, f"{P}/busy?n=probe")
            base = qbl.received

            def ask(n: int):
                return asyncio.create_task(aget(sb, f"{P}/busy?n={n}", timeout_s=QUERY_TIMEOUT_S))

            first = ask(1)
            await async_wait_until(lambda: entered[-1] == "1", what="handler busy with query 1")
            second = ask(2)  # waits in the buffer (maxlen=1)
            await async_wait_until(lambda: qbl.received == base + 2, what="query 2 buffered")
            third = ask(3)  # evicts query 2
            await async_wait_until(lambda: qbl.dropped == 1, what="query 2 evicted")
            t0 = time.monotonic()
            evicted = await asyncio.wait_for(second, QUERY_TIMEOUT_S)
            evicted_after = time.monotonic() - t0
            gate.set()
            answers = await asyncio.wait_for(asyncio.gather(first, third), HANG_S)
            qbl.close()
            return evicted, evicted_after, answers

    evicted, evicted_after, (first, third) = asyncio.run(main())
    # An explicit refusal, not an empty reply set (which would read as "no such service").
    assert [(r.ok, r.error.split(" (")[0]) for r in evicted] == [(False, BUSY)]
    assert evicted_after < QUERY_TIMEOUT_S / 2  # finalised at eviction, not at its timeout
    assert [r.payload for r in first] == [b"1"]
    assert [r.payload for r in third] == [b"3"]


def test_a_flood_of_queries_gets_busy_errors_at_once_and_the_queryable_keeps_serving(
    mesh_pair: MeshPair,
):
    """FLOOD queries at once against a queryable whose handler is held busy: the one in the
    handler and the `maxlen` queued are answered once it is released; every other query gets a
    busy error reply while the handler is still held (not at its timeout); none goes
    unanswered, and the queryable answers normally afterwards."""
    flood, maxlen = 200, 8

    async def main():
        async with mesh_pair.open() as (sa, sb):
            gate = asyncio.Event()
            gate.set()

            entered: list[str] = []

            async def handler(req: QueryRequest):
                entered.append(req.parameters.get("n", "-"))
                await gate.wait()
                return [(f"{P}/flooded", req.parameters.get("n", "-").encode())]

            def ask(n: int):
                return asyncio.create_task(
                    aget(sb, f"{P}/flooded?n={n}", timeout_s=QUERY_TIMEOUT_S)
                )

            qbl = AsyncQueryable(sa, f"{P}/flooded", handler, maxlen=maxlen)
            await _wait_queryable(sb, f"{P}/flooded")
            base = qbl.received
            gate.clear()
            asks = [ask(0)]
            await async_wait_until(lambda: entered[-1] == "0", what="the handler held by query 0")
            asks += [ask(n) for n in range(1, flood)]
            refused = flood - 1 - maxlen  # one in the handler, maxlen waiting
            await async_wait_until(
                lambda: qbl.received == base + flood and sum(a.done() for a in asks) == refused,
                HANG_S,
                progress=lambda: (qbl.received, sum(a.done() for a in asks)),
                what=f"{flood} queries in, {refused} of them refused",
            )
            busy_while_held = qbl.busy
            gate.set()
            replies = await asyncio.wait_for(asyncio.gather(*asks), HANG_S)
            after = await aget(sb, f"{P}/flooded?n=after", timeout_s=QUERY_TIMEOUT_S)
            qbl.close()
            return replies, busy_while_held, after, qbl.busy

    replies, busy_while_held, after, busy = asyncio.run(main())
    assert all(len(r) == 1 for r in replies), "a query got no reply, or several"
    refusals = [r[0] for r in replies if not r[0].ok]
    answered = [r[0] for r in replies if r[0].ok]
    assert len(refusals) == busy == busy_while_held == flood - 1 - maxlen
    assert {r.error for r in refusals} == {
        f"{BUSY} ({maxlen} waiting) on {P}/flooded; the service is overloaded, retry later"
    }
    # Drop-oldest: the first query (in the handler) and the newest `maxlen` are answered.
    assert [int(r.payload) for r in answered] == [0, *range(flood - maxlen, flood)]
    assert [r.payload for r in after] == [b"after"]


def test_queries_waiting_when_a_queryable_closes_get_an_unavailable_error(mesh_pair: MeshPair):
    async def main():
        async with mesh_pair.open() as (sa, sb):
            gate = asyncio.Event()

            async def handler(req: QueryRequest):
                await gate.wait()
                return [(f"{P}/closing", b"late")]

            gate.set()
            qbl = AsyncQueryable(sa, f"{P}/closing", handler, maxlen=4)
            await _wait_queryable(sb, f"{P}/closing")
            base = qbl.received
            gate.clear()
            asks = [
                asyncio.create_task(aget(sb, f"{P}/closing?n={n}", timeout_s=QUERY_TIMEOUT_S))
                for n in range(3)
            ]
            await async_wait_until(
                lambda: qbl.received == base + 3, HANG_S, what="3 queries at the queryable"
            )
            t0 = time.monotonic()
            await qbl.aclose()
            replies = await asyncio.wait_for(asyncio.gather(*asks), HANG_S)
            return replies, time.monotonic() - t0

    replies, elapsed = asyncio.run(main())
    # The one in the handler is cancelled with the task (finalised, no reply); the two waiting
    # are told why.
    texts = sorted(r[0].error for r in replies if r)
    assert texts == [f"{CLOSING} on {P}/closing"] * 2
    assert elapsed < QUERY_TIMEOUT_S / 2


def test_aget_with_no_queryable_returns_empty_without_waiting(mesh_pair: MeshPair):
    async def main():
        async with mesh_pair.open() as (_, sb):
            t0 = time.monotonic()
            replies = await aget(sb, f"{P}/nobody/home", timeout_s=QUERY_TIMEOUT_S)
            return replies, time.monotonic() - t0

    replies, elapsed = asyncio.run(main())
    assert replies == []
    assert elapsed < QUERY_TIMEOUT_S / 2


def test_a_query_cancelled_as_it_completes_is_cancelled(mesh_pair: MeshPair):
    """A query that matches nothing completes at once; a task cancelled in that very loop turn
    (a stopping service's clock poll, once the clock host is gone) must end cancelled, not
    return the empty reply set and poll on: with ``asyncio.wait_for`` Python 3.11 swallowed
    the cancellation (CPython gh-86296), and the service hung at its stop."""

    async def main():
        async with mesh_pair.open() as (_, sb):
            outcomes = []
            for _ in range(20):  # the race is deterministic here; a few rounds for certainty
                task = asyncio.ensure_future(aget(sb, f"{P}/nobody/home", timeout_s=5))
                await asyncio.sleep(0)  # the task issues the query: its "done" is queued
                task.cancel()  # in the turn that delivers the "done"
                try:
                    outcomes.append(await task)
                except asyncio.CancelledError:
                    outcomes.append("cancelled")
            return outcomes

    assert asyncio.run(main()) == ["cancelled"] * 20


def test_aget_rejects_a_bad_selector_by_name(mesh_pair: MeshPair):
    async def main():
        async with mesh_pair.open() as (sa, _):
            await aget(sa, f"{P}//bad")

    with pytest.raises(ValueError, match=r"selector: 'fusionkit/test//bad'.*empty chunks"):
        asyncio.run(main())


# ------------------------------------------------------------------------------ latched


def test_a_latched_value_reaches_a_subscriber_declared_after_the_put(mesh_pair: MeshPair):
    async def main():
        async with mesh_pair.open() as (sa, sb):
            with LatchedPublisher(sa, f"{P}/state/registration") as pub:
                pub.put(b'{"v":1}')
                pub.put(b'{"v":2}')
                # no put follows until it has arrived: only the latched value can bring it
                async with latched_subscriber(sb, f"{P}/state/**") as sub:
                    first = await _next(sub)
                    await put_blocking(pub, b'{"v":3}')
                    live = await _next(sub)
                    return first, live, sub.pending

    first, live, pending = asyncio.run(main())
    assert (first.key, first.payload) == (f"{P}/state/registration", b'{"v":2}')  # last only
    assert first.encoding == "application/json"
    assert live.payload == b'{"v":3}'
    assert pending == 0


def test_a_latched_subscriber_fetches_a_publisher_that_appears_later(mesh_pair: MeshPair):
    async def main():
        async with mesh_pair.open() as (sa, sb), latched_subscriber(sb, f"{P}/late/**") as sub:
            with LatchedPublisher(sa, f"{P}/late/model") as pub:
                pub.put(b'"m1"')
                got = await _next(sub)
                return got.payload

    assert asyncio.run(main()) == b'"m1"'


# ------------------------------------------------------------------------------ liveliness


def test_liveliness_join_list_and_leave(mesh_pair: MeshPair):
    key = f"{P}/alive/registrar/1"
    early_key = f"{P}/alive/mesh-clock/1"

    async def main():
        async with mesh_pair.open() as (sa, sb):
            early = declare_alive(sa, early_key)
            # A token that exists before the watcher is reported from history.
            await async_wait_until(
                lambda: list_alive(sb, f"{P}/alive/**"), what="the early token visible"
            )
            async with AliveWatcher(sb, f"{P}/alive/**") as watcher:
                history = await _next(watcher)
                token = declare_alive(sa, key)
                joined = await _next(watcher)
                alive_then = watcher.alive
                listed = await list_alive(sb, f"{P}/alive/**")
                listed_one = await list_alive(sb, f"{P}/alive/registrar/*")
                token.undeclare()
                left = await _next(watcher)
                alive_after = watcher.alive
                early.undeclare()
                await _next(watcher)
                alive_empty = watcher.alive
                listed_empty = await list_alive(sb, f"{P}/alive/**")
            return (
                history,
                joined,
                alive_then,
                listed,
                listed_one,
                left,
                alive_after,
                alive_empty,
                listed_empty,
            )

    (history, joined, alive_then, listed, listed_one, left, alive_after, alive_empty, empty) = (
        asyncio.run(main())
    )
    assert history == AliveEvent("join", early_key)
    assert joined == AliveEvent("join", key)
    assert alive_then == {key, early_key}
    assert listed == sorted([key, early_key])
    assert listed_one == [key]
    assert left == AliveEvent("leave", key)
    assert alive_after == {early_key}
    assert alive_empty == frozenset()
    assert empty == []


def test_declare_alive_refuses_a_wildcard_key(mesh_pair: MeshPair):
    async def main():
        async with mesh_pair.open() as (sa, _):
            declare_alive(sa, f"{P}/alive/*")

    with pytest.raises(ValueError, match=r"key: 'fusionkit/test/alive/\*' contains a wildcard"):
        asyncio.run(main())


# ------------------------------------------------------------------------------ sessions


def test_close_session_is_safe_twice(mesh_pair: MeshPair):
    async def main():
        session = await open_session(mesh_pair.a)
        await close_session(session)
        await close_session(session)
        return session.is_closed()

    assert asyncio.run(main()) is True


_NO_HANG_SCRIPT = textwrap.dedent(
    """
    import asyncio
    from fusionkit.mesh.bridge import (
        AsyncQueryable, AsyncSubscriber, LatchedPublisher, latched_subscriber, stream_publisher,
    )
    from fusionkit.mesh.liveliness import AliveWatcher, declare_alive
    from fusionkit.mesh.session import close_session, open_session
    from tests.integration.meshutil import async_wait_until, loopback_pair, wait_subscribed

    async def main():
        pair = loopback_pair()
        sa = await open_session(pair.a)
        sb = await open_session(pair.b)
        # Everything below is deliberately left open: only the sessions are closed.
        sub = AsyncSubscriber(sb, "fusionkit/nohang/s")
        qbl = AsyncQueryable(sb, "fusionkit/nohang/q", lambda req: [])
        watcher = AliveWatcher(sb, "fusionkit/nohang/alive/**")
        latched = latched_subscriber(sb, "fusionkit/nohang/latched")
        token = declare_alive(sa, "fusionkit/nohang/alive/x")
        lpub = LatchedPublisher(sa, "fusionkit/nohang/latched")
        lpub.put(b"1")
        try:
            pub = stream_publisher(sa, "fusionkit/nohang/s")
            await wait_subscribed(pub)
            for i in range(100):
                pub.put(b"%d" % i)
            await async_wait_until(lambda: sub.received == 100 and watcher.alive)
            print("open", sub.received, sorted(watcher.alive))
        finally:  # without this a failure above would hang the interpreter at exit
            await close_session(sa)
            await close_session(sb)
        print("closed")

    asyncio.run(main())
    print("exited")
    """
)


def test_closing_sessions_with_open_subscribers_does_not_hang():
    proc = subprocess.run(
        [sys.executable, "-c", _NO_HANG_SCRIPT],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,  # a hang (zenoh-notes pitfall 2) fails here instead of blocking the suite
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n") == [
        "open 100 ['fusionkit/nohang/alive/x']",
        "closed",
        "exited",
        "",
    ]
