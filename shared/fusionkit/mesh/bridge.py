"""asyncio bridge over zenoh-python's synchronous callback API (eclipse-zenoh 1.10).

Threading model (why it looks like this: the project's zenoh-notes.md, §1.10 and pitfalls):

* Zenoh calls our Python callbacks on its own threads — subscriber/queryable callbacks on the
  "indirect" Python thread zenoh starts per entity, `get` reply callbacks (``indirect=False``)
  on a Zenoh network thread. A callback only converts/appends to a `DropOldestBuffer` and, once
  per burst, schedules a wake-up with ``loop.call_soon_threadsafe``. It never calls Zenoh
  (replying, dropping a query, undeclaring) — that happens on the event loop.
* Everything else in these modules (constructors, ``close()``, iteration, ``aget``) runs on the
  event loop thread. Blocking Zenoh work (a BLOCK put) goes to a worker thread.
* Buffers are bounded and drop the OLDEST item when full, so a slow consumer loses stale
  samples instead of stalling Zenoh's receive thread (a full FIFO channel would starve every
  other subscription of the session).

The pieces live in small modules, re-exported here (import from ``fusionkit.mesh.bridge``):
`.buffer` (the drop-oldest hand-over), `.entity` (what every buffered entity shares),
`.subscriber`, `.queries` (`aget` and `AsyncQueryable`) and `.publishers`.
"""

from __future__ import annotations

from .buffer import BufferClosed, DropOldestBuffer
from .publishers import (
    LatchedPublisher,
    control_publisher,
    put_blocking,
    stream_publisher,
    wait_matching,
)
from .queries import AsyncQueryable, QueryHandler, QueryRequest, Reply, aget
from .subscriber import AsyncSubscriber, Received, latched_subscriber

__all__ = [
    "AsyncQueryable",
    "AsyncSubscriber",
    "BufferClosed",
    "DropOldestBuffer",
    "LatchedPublisher",
    "QueryHandler",
    "QueryRequest",
    "Received",
    "Reply",
    "aget",
    "control_publisher",
    "latched_subscriber",
    "put_blocking",
    "stream_publisher",
    "wait_matching",
]
