"""The drop-oldest buffer of the asyncio bridge, without Zenoh."""

import asyncio
import time

from fusionkit.mesh.bridge import DropOldestBuffer


def _drain(n: int, work_s: float = 0.0) -> tuple[list[int], int]:
    """n items pushed at once, then taken by a consumer that works ``work_s`` on each while
    holding the loop, beside a task that counts its turns: (items taken, turns it got)."""

    async def run():
        buf: DropOldestBuffer[int] = DropOldestBuffer(2 * n)
        for i in range(n):
            buf.push(i)
        turns = 0

        async def other():
            nonlocal turns
            while True:
                turns += 1
                await asyncio.sleep(0)

        task = asyncio.ensure_future(other())
        await asyncio.sleep(0)
        start = turns
        got = []
        for _ in range(n):
            got.append(await buf.get())
            if work_s:
                time.sleep(work_s)  # the item's work, holding the loop
        task.cancel()
        return got, turns - start

    return asyncio.run(run())


def test_a_consumer_with_a_backlog_does_not_starve_the_loop():
    got, turns = _drain(5_000)
    assert got == list(range(5_000))
    assert turns >= 5_000 // 64 - 1  # the other task ran while the backlog was drained


def test_a_consumer_of_slow_items_gives_the_loop_a_turn_every_few_milliseconds():
    # A registrar's body frame costs milliseconds: 64 of them between turns held a Ctrl-C for
    # seconds on a loaded machine. The consumer yields after 20 ms of items too, so with
    # 5 ms items the loop gets a turn every 4 items or sooner, however loaded the machine.
    _, turns = _drain(60, work_s=0.005)
    assert turns >= 60 // 5


def test_drop_oldest_keeps_the_newest_and_counts():
    async def run():
        buf: DropOldestBuffer[int] = DropOldestBuffer(3)
        for i in range(10):
            buf.push(i)
        return [await buf.get() for _ in range(3)], buf.dropped, buf.received

    items, dropped, received = asyncio.run(run())
    assert items == [7, 8, 9] and dropped == 7 and received == 10


def test_latest_per_key_keeps_the_newest_per_key_and_serves_the_oldest_key_first():
    import asyncio

    from fusionkit.mesh.buffer import LatestPerKey

    async def run():
        box: LatestPerKey[str, int] = LatestPerKey()
        replaced = [box.put("a", 1), box.put("b", 1), box.put("a", 2)]  # a's 1 is stale
        first, second = await box.get(), await box.get()
        waiting = asyncio.ensure_future(box.get())  # empty: waits for the next put
        await asyncio.sleep(0)
        assert not waiting.done()
        box.put("c", 3)
        return replaced, first, second, await waiting, len(box)

    replaced, first, second, third, left = asyncio.run(run())
    assert replaced == [False, False, True]
    # "b" waited longest once "a" was put again
    assert (first, second, third, left) == (("b", 1), ("a", 2), ("c", 3), 0)
