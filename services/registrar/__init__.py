"""registrar: every sensor's transform to the main sensor, from the users' skeletons over time.

It feeds every rated body frame (the error model's predicted error per joint weights each
joint) to the registration core (``fusionkit.registration.registrar``), solves every sensor
pair's point cloud every ``--solve-interval`` seconds and publishes each sensor's
``sensor2main`` transform whenever it changes. A sensor is published the moment it is first
heard of (``unregistered``; the main sensor ``registered`` with the identity), so ``fusionkit
get 'fusionkit/registration/**'`` lists every sensor.

Subscribes:
  ``{p}/sensors/{sensors}/rated``   ``RatedFrameMsg`` (capture times are mesh time)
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

Threading: the core is not thread-safe, so everything (frames, the periodic solve, commands,
saves) runs on the event loop. Measured on the 2-core test machine under load: a frame takes
0.3-1.5 ms, a solve of 6 pairs 5 ms at the start and 50-120 ms once the clouds hold ~5000
pairs each; meanwhile frames wait in the subscriber's buffer (4096 frames, over 30 s of 4
sensors at 30 fps), and the ``solve_ms_max`` counter keeps the longest solve.
"""
