"""mesh-clock: the standalone mesh clock host.

Answers: ``{p}/clock`` (queryable) with ``ClockReplyMsg`` — this host's clock, read when the
query arrives. Publishes: nothing but its own ``{p}/stats/mesh-clock/{instance}``.
Subscribes: nothing.

Every capture node measures its offset to this clock by half round trip (docs/clock.md). It is
also the default seed of a mesh: ``fusionkit up`` and docker-compose start it first, listening
on port 7447, and the other nodes connect to it; gossip then links them to each other. There
the fuser runs with ``--no-clock`` (it polls this clock): one clock host per mesh, and a seed
that does not restart when the fuser does. A fuser run on its own hosts the clock instead.
"""
