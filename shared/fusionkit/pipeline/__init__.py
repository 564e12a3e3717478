"""The pipeline (layer 2 of DESIGN.md): *when* the cores run, written once.

The fuser service, ``fusionkit eval`` (offline) and ``fusionkit eval --online`` all drive these
with a clock they own (the event loop's, or simulated time), so a stage added later is
scheduled in one place:

* :mod:`.schedule` — :class:`~.schedule.TickSchedule`, the output ticks (rate, missed ticks,
  re-anchoring on a new rate), :func:`~.schedule.fuse_time_ns` (a tick's fused time, the delay
  behind it), :func:`~.schedule.in_arrival_order` / :func:`~.schedule.ticks_with_arrivals`
  (an offline run: the ticks among the events, each after what had arrived by it) and
  :class:`~.schedule.SolveSchedule`, when the registrar solves.
* :mod:`.placement` — :func:`~.placement.usable_transform`, which registrations place a sensor
  in the world (registered -> its transform, the main sensor -> the identity, else none).
* :mod:`.offline` — :func:`~.offline.fuse_frames`, the live mesh's pipeline in one process over
  captured body frames (rating, registrar, fuser on the output ticks): ``fusionkit export``.

Pure and synchronous: no I/O, no mesh, no environment (``tests/unit/test_architecture.py``).
"""
