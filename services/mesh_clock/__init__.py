"""mesh-clock: the standalone mesh clock host.

Answers: ``{p}/clock`` (queryable) with ``ClockReplyMsg`` — this host's clock, read when the
query arrives. Publishes: nothing but its own ``{p}/stats/mesh-clock/{instance}``.
Subscribes: nothing.

Every capture node measures its offset to this clock by half round trip (docs/clock.md). It is
also the default seed of a mesh: ``fusionkit up`` and docker-compose start it first, listening
on port 7447, and the other nodes connect to it; gossip then links them to each other. The
fuser will host the clock in the full mesh (issue 6); until then this is the clock.
"""
