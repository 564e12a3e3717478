"""A partition longer than Zenoh's lease, healed: every pair of peers hears each other again.

Peers do not route for each other: each pair needs its own link, and when a partition past the
10 s lease breaks the links across it, gossip must make them again. With single-hop gossip
(Zenoh's default) it often did not: some pairs stayed unlinked for good (in 6 of 8 runs of a
scene like the fault test's; there the test's subscriber never heard the fuser again). What
we saw is consistent with a race: one peer still holds a stale link to the other when it
reconnects to the seed and is told about it, and nobody tells it again once that link dies.
The mesh's sessions use multi-hop gossip (``fusionkit.mesh.session.zenoh_config``), which
passes link changes on through the mesh: no pair stayed unlinked since.

Six subscribers on host A (the seed among them: the registrar, the fusers, a user's program),
four publishers on host B (the cameras, a fuser): after the heal, each subscriber must hear
every publisher again.
"""

from __future__ import annotations

import json
import sys
import time

import pytest

from tests.integration.meshutil import wait_until
from tests.multihost.netns import SEED, diagnostics

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: Past Zenoh's lease (10 s): each side drops its links across the cut.
PARTITION_S = 15.0
#: Seconds without a new pair heard before a wait fails (a hang, not a slow machine): Zenoh
#: retries a lost connect every 4 s at most.
STALL_S = 60.0
PUBLISHERS = ("b1", "b2", "b3", "b4")
#: The mesh running a while before the cut, as in a deployment: cut within a second or two of
#: the start, the links came back even with single-hop gossip.
SETTLE_S = 6.0
#: Partitions in turn: with single-hop gossip one left a pair unlinked in 2 of 7 runs, so two
#: catch it about half the time; with multi-hop gossip none did in 9 (docs/reliability.md).
CYCLES = 2


def test_every_pair_of_peers_hears_each_other_again_after_a_healed_partition(hosts, processes):
    def peer(name: str, role: str, host, listen: str, connect: str | None):
        argv = [sys.executable, "-m", "tests.multihost.gossip_peer", name, role, listen]
        return processes(name, host, argv + ([connect] if connect else []))

    subs = {"seed": peer("seed", "sub", hosts.a, SEED, None)}
    wait_until(lambda: hosts.a.listening(7447), STALL_S, 0.1, what="the seed")
    for name in ("a1", "a2", "a3", "a4", "a5"):
        subs[name] = peer(name, "sub", hosts.a, f"tcp/{hosts.a.address}:0", SEED)
    pubs = {n: peer(n, "pub", hosts.b, f"tcp/{hosts.b.address}:0", SEED) for n in PUBLISHERS}
    peers = {**subs, **pubs}

    def heard_since(t_ns: int) -> dict[str, set[str]]:
        """Whom each subscriber heard in its reports after ``t_ns`` (the latest counts)."""
        out = {}
        for name, proc in subs.items():
            last = [json.loads(line) for t, line in proc.timed if t >= t_ns][-1:]
            out[name] = set(last[0]["heard"]) if last else set()
        return out

    def pairs_heard(t_ns: int) -> int:
        return sum(len(h) for h in heard_since(t_ns).values())

    everyone = len(subs) * len(PUBLISHERS)

    def all_pairs(t_ns: int):
        def check() -> bool:
            return pairs_heard(t_ns) == everyone

        try:
            wait_until(check, STALL_S, 0.2, what="every pair", progress=lambda: pairs_heard(t_ns))
        except AssertionError as exc:
            missing = {n: sorted(set(PUBLISHERS) - h) for n, h in heard_since(t_ns).items()}
            raise AssertionError(
                f"{exc}\nnot heard: {missing}\n{diagnostics(peers.values())}"
            ) from None

    all_pairs(0)
    for _ in range(CYCLES):
        time.sleep(SETTLE_S)
        hosts.set_link(up=False)
        time.sleep(PARTITION_S)
        t_heal = time.time_ns()
        hosts.set_link(up=True)
        all_pairs(t_heal)
    for proc in peers.values():
        assert proc.running(), proc.tail()
