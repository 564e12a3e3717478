"""Which fuser publishes: the oldest live fuser is active, the others are warm standbys.

The rule (no broker; every fuser applies it to the same set of keys, so they agree): each
fuser holds a liveliness token ``{p}/fuser/candidates/{epoch}/{instance}``, epoch its run's
start in mesh ns as 20 decimal digits, so that the keys sort by age. The **active** fuser is
the one whose key sorts first: the oldest run, then the instance id. A standby fuses the same
inputs (its tracks, filters and bone lengths warm) but publishes no fused key; it follows the
active one's frames to take their user ids (``Fuser.adopt_ids``). When the active fuser's
token goes (a process that exits or is killed: within milliseconds, its TCP link closes; a
frozen one or a cut link: after Zenoh's lease, 10 s by default) the next oldest is active from
its next tick, with the same user ids. A restarted fuser is the youngest: it does not take
the role back.

A partition elects one fuser on each side; when it heals, the younger steps down (its keys are
withdrawn). A token whose key is not a candidate's shape is ignored (and listed). Until secure
mode, any peer can declare a token and win (as it could publish fused frames of its own);
docs/mesh.md, "Standby fuser".
"""

from __future__ import annotations

import asyncio
import re

import zenoh

from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.liveliness import AliveWatcher, declare_alive, list_alive

__all__ = ["EPOCH_DIGITS", "FuserElection", "epoch_chunk"]

#: A mesh time in ns (int64) fits in 19 digits; 20 keeps the keys' order the ages' order.
EPOCH_DIGITS = 20
_EPOCH_RE = re.compile(rf"[0-9]{{{EPOCH_DIGITS}}}")


def epoch_chunk(epoch_ns: int) -> str:
    """The key chunk of a run started at ``epoch_ns`` (mesh ns, >= 0)."""
    if type(epoch_ns) is not int or epoch_ns < 0:
        raise ValueError(f"epoch_ns: must be an int >= 0, got {epoch_ns!r}")
    return f"{epoch_ns:0{EPOCH_DIGITS}d}"


class FuserElection:
    """One fuser's part in the election (see the module docstring). Construct on the event
    loop; :meth:`settle` once before the first tick; :attr:`active` at each tick."""

    def __init__(self, session: zenoh.Session, keys: KeySpace, epoch_ns: int, instance: str):
        self.keys, self._session, self.epoch_ns = keys, session, epoch_ns
        self.key = keys.fuser_candidate(epoch_chunk(epoch_ns), instance)
        self._prefix = keys.fuser_candidate("x", "x")[: -len("x/x")]
        self._watch = AliveWatcher(session, keys.fuser_candidate())
        self._token = declare_alive(session, self.key)
        self._settled = False
        self._alive_seen: frozenset[str] | None = None
        self._candidates = [self.key]

    async def settle(self, timeout_s: float = 1.0) -> None:
        """Wait for the candidates already on the mesh (a liveliness query), so that a new
        fuser never publishes before it knows whether an older one is active."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        queried = await list_alive(self._session, self.keys.fuser_candidate(), timeout_s)
        # the watcher's history brings the same tokens, maybe a moment later: wait for them
        # (one that left meanwhile never comes: the deadline ends that wait)
        while not set(queried) <= self._watch.alive and loop.time() < deadline:
            await asyncio.sleep(0.01)
        self._settled = True

    def _valid(self, key: str) -> bool:
        rest = key[len(self._prefix) :] if key.startswith(self._prefix) else ""
        epoch, _, instance = rest.partition("/")
        return bool(_EPOCH_RE.fullmatch(epoch)) and bool(instance) and "/" not in instance

    @property
    def ignored(self) -> frozenset[str]:
        """The live tokens under the candidates' key whose key is not a candidate's."""
        return frozenset(k for k in self._watch.alive if not self._valid(k))

    def candidates(self) -> list[str]:
        """The live candidates' keys, oldest first (this fuser's among them); recomputed only
        when the live set changed (it is read at every tick)."""
        alive = self._watch.alive  # a new frozenset at each join or leave
        if alive is not self._alive_seen:
            self._alive_seen = alive
            self._candidates = sorted({self.key, *(k for k in alive if self._valid(k))})
        return self._candidates

    @property
    def active(self) -> bool:
        """Whether this fuser is the one that publishes now."""
        return self._settled and self.candidates()[0] == self.key

    def close(self) -> None:
        self._token.undeclare()
        self._watch.close()
