"""registrar: every sensor's transform to the main sensor, from the users' skeletons over time.

It feeds every rated body frame (the error model's predicted error per joint weights each
joint) to the registration core (``fusionkit.registration.registrar``), solves every sensor
pair's point cloud every ``--solve-interval`` seconds and publishes each sensor's
``sensor2main`` transform whenever it changes. A sensor is published the moment it is first
heard of (``unregistered``; the main sensor ``registered`` with the identity), so ``fusionkit
get 'fusionkit/registration/**'`` lists every sensor.

Subscribes:
  ``{p}/sensors/{sensors}/rated``   ``RatedFrameMsg`` (capture times are mesh time)
  ``{p}/sensors/{sensors}/markers`` ``MarkerFrameMsg``: frames with exactly one marker register
                                    too (``markers.py``; ``--method``/``--methods`` choose
                                    skeleton, marker or both per sensor)
Publishes:
  ``{p}/registration/{sensor}``     ``RegistrationMsg`` (latched): on every change
  ``{p}/registrar/state``           ``RegistrationStateMsg`` (latched): after every change
Answers:
  ``{p}/registration/{sensor}``     ``RegistrationMsg`` of each sensor the key matches
  ``{p}/registrar/state``           ``RegistrationStateMsg``
  ``{p}/registrar/command``         query payload ``RegistrationCommandMsg`` (reset, set, main,
                                    freeze, unfreeze): applied, answered with the new
                                    ``RegistrationStateMsg``, or a reply error naming the problem

Persistence: the state (transforms, not point clouds) is saved atomically to the state file
after every solve that changed something, after every command and at shutdown, and restored
at start, so a restarted registrar publishes its registrations at once. The file is
``--state-file``, else ``$FUSIONKIT_STATE_DIR/registration.json``, else
``$XDG_STATE_HOME/fusionkit/registration.json``, else
``~/.local/state/fusionkit/registration.json``. A file left by a previous run therefore makes
the sensors ``registered`` immediately (the intended behaviour: cameras that did not move need
no new registration); ``fusionkit registration reset`` starts over. The file's main sensor
wins over ``--main-sensor`` (it is the more recent choice, a ``fusionkit registration main``
command). A file that cannot be used (not JSON, or refused by the core) is moved aside to
``<file>.corrupt-<UTC time>`` with an error in the log, and the registrar starts empty.

Threading: the core is not thread-safe, so frames, commands, saves and the two ends of a solve
run on the event loop; only a solve's pure middle runs in a worker thread (a daemon thread per
solve: a stop never waits for a solve in flight, which is abandoned). The solve loop follows
the core's schedule (``Registrar.solve_due``) on the mesh clock (the newest capture time,
advanced by the loop's clock): it copies the clouds on the loop
(``Registrar.begin_solve``), computes in the worker while frames keep being taken, and applies
the result on the loop (``Registrar.finish_solve``; a pair reset or restarted meanwhile is left
alone). At most one solve is in flight; one that fell due meanwhile waits for the next schedule
point (``solves_skipped``). ``solve_ms_max`` keeps the longest solve; docs/registration.md has
the event loop's lag under a solve, before and after.
"""
