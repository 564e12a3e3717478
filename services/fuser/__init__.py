"""fuser: one skeleton per person from every sensor's rated skeletons, at a steady output rate.

It feeds every rated body frame to the fusion core (``fusionkit.fusion.fuser.Fuser``: sync and
interpolation to a common time, user correspondence, filters, the joint or bone data model and
the best / weighted / outlier approach) and, ``rate_hz`` times a second on a drift-free
schedule (tick k at start + k / rate; a tick that is missed is skipped and counted), fuses at
the mesh time of the tick minus ``delay_s`` and publishes the result: the whole frame on
``{p}/fused/frame`` at every tick (also when nobody is seen), and each user on its own latched
key. Each sensor's transform to the main sensor comes from the registrar: a sensor is used in
the world frame once its registration is ``registered`` (the main sensor always, with the
identity); before any registration the core fuses in single-user mode (``registered`` false).

Subscribes:
  ``{p}/sensors/{sensors}/rated``   ``RatedFrameMsg`` (capture times are mesh time)
  ``{p}/registration/*``            ``RegistrationMsg`` (latched; also queried once at start)
  ``{p}/config/fuser``              ``FuserConfigMsg``: a partial settings dict to apply
  ``{p}/sensors/{sensors}/markers`` ``MarkerFrameMsg``: marker candidates (``markers.py``)
Publishes:
  ``{p}/fused/frame``               ``FusedFrameMsg``: every tick
  ``{p}/fused/users/{user_id}``     ``FusedUserMsg`` (latched; ``user_id`` in decimal): every
                                    tick the user is fused; the key goes away (its publisher
                                    and cached value with it) once the user has been gone
                                    ``user_timeout_s``
  ``{p}/fused/markers``             ``FusedMarkersMsg``: every tick (markers with stable ids)
  ``{p}/fused/rigid/{name}``        ``RigidBodyMsg`` (latched): every tick the body is found
  ``{p}/rigid/definitions``         ``RigidDefinitionsMsg`` (latched): at start, after changes
Answers:
  ``{p}/fused/frame``               the last ``FusedFrameMsg``
  ``{p}/fused/users/{user_id}``     the last ``FusedUserMsg`` of each current user the key matches
  ``{p}/config/fuser``              ``FuserConfigMsg`` with every current setting; a query whose
                                    payload is a ``FuserConfigMsg`` applies it first (a refusal
                                    is a reply error naming the field)
  ``{p}/fused/markers``, ``{p}/fused/rigid/{name}``, ``{p}/rigid/definitions``: the last ones
  ``{p}/rigid/command``             a ``RigidCommandMsg`` payload (define / remove / list) applied
                                    to the definitions (``--rigid-file``, TOML), the reply the
                                    ``RigidDefinitionsMsg`` after it or an error naming what is
                                    wrong
  ``{p}/clock``                     ``ClockReplyMsg``: the mesh clock (unless ``--no-clock``)
Queries (with ``--no-clock``):
  ``{p}/clock``                     every ``--clock-period`` s, best of 8 (docs/clock.md)

Mesh time: the fuser stamps its output in mesh time and fuses the sensors' capture times,
which are mesh time. By default it hosts the mesh clock itself (its own clock is mesh time:
the clock host of a standalone mesh). In ``fusionkit up`` and docker compose, mesh-clock stays
the clock host and the seed and the fuser runs with ``--no-clock``, mapping its clock to mesh
time by polling like a capture node: a mesh must have exactly one clock host (two would answer
the same query with different clocks), and the seed, which every node connects to, must not
restart when the fuser does, e.g. to change a start-time option.

Run-time configuration: a ``FuserConfigMsg`` put on ``{p}/config/fuser`` (``fusionkit fuser
config --set rate_hz=60``) changes the settings through ``FuserSettings.updated``; it takes
effect at the next tick (a new rate re-anchors the schedule there), users and buffers are
kept. A bad one (unknown field, value out of range) is refused with an error in the log naming
the field, counted in ``config_errors``, and the old settings stay.

Malformed input is counted and dropped, never fatal: undecodable frames, registrations and
configs in ``decode_errors``, frames the core refuses (``ValueError``) in ``frames_refused``.
Counters: ``frames_in``, ``frames_out``, ``users_out``, ``ticks_missed``, ``registrations_in``,
``config_changes``, ``config_errors``, ``fuse_ms_max``; the latency window is the time of each
``fuse()`` call. Threading: the core is not thread-safe, so frames, ticks, registrations and
configs all run on the event loop; a tick waits for a frame being added, never the reverse.
"""
