"""The fuser election on real Zenoh sessions (services/fuser/election.py): the oldest live
candidate is active, a younger one waits; the active one's leave makes the next active; a
restarted fuser does not take the role back; a token of the wrong shape is ignored."""

from __future__ import annotations

import asyncio

import pytest

from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.liveliness import declare_alive
from fusionkit_services.fuser.election import FuserElection, epoch_chunk
from tests.integration.meshutil import async_wait_until, loopback_pair, open_sessions

pytestmark = pytest.mark.integration

KEYS = KeySpace()


def test_the_oldest_candidate_is_active_and_the_next_takes_over_when_it_leaves():
    async def run():
        pair = loopback_pair()
        async with open_sessions(pair.a, pair.b) as (sa, sb):
            old = FuserElection(sa, KEYS, 1_000, "z-old")
            await old.settle()
            young = FuserElection(sb, KEYS, 2_000, "a-young")  # its id sorts first: age wins
            await young.settle()
            await async_wait_until(lambda: len(old.candidates()) == 2, 10, what="both tokens")
            assert old.active and not young.active
            assert young.candidates() == [old.key, young.key]
            old.close()  # the active fuser goes
            await async_wait_until(lambda: young.active, 10, what="the takeover")
            back = FuserElection(sa, KEYS, 3_000, "z-old")  # restarted: now the youngest
            await back.settle()
            assert young.active and not back.active
            back.close()
            young.close()

    asyncio.run(run())


def test_a_token_of_the_wrong_shape_is_ignored():
    async def run():
        pair = loopback_pair()
        async with open_sessions(pair.a, pair.b) as (sa, sb):
            # a chunk that sorts before every epoch, but is not 20 digits: not a candidate
            bogus = declare_alive(sb, KEYS.fuser_candidate("0", "evil"))
            me = FuserElection(sa, KEYS, 5_000, "f")
            await me.settle()
            await async_wait_until(lambda: me.ignored, 10, what="the bogus token seen")
            assert me.active and me.candidates() == [me.key]
            assert me.ignored == {KEYS.fuser_candidate("0", "evil")}
            bogus.undeclare()
            me.close()

    asyncio.run(run())


def test_an_epoch_chunk_keeps_the_keys_in_age_order():
    chunks = [epoch_chunk(t) for t in (0, 9, 10, 1_767_225_630_000_000_000, 2**63 - 1)]
    assert chunks == sorted(chunks) and {len(c) for c in chunks} == {20}
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="epoch_ns"):
            epoch_chunk(bad)
