"""kinect-capture: body frames from a source, stamped in mesh time, one key per sensor.

Sources (``--source``): ``sim`` (the simulated rig, live, paced in real time; default),
``replay`` (a recording, in real time, at a speed factor or as fast as possible), ``ntu``
(NTU RGB+D ``.skeleton`` files) and ``kinect`` (a physical Kinect v2 through pykinect2 on
Windows). One instance serves one sensor or a whole simulated rig.

Publishes:
  ``{p}/sensors/{sensor}/bodies``  ``BodyFrameMsg``, capture time in mesh ns; seq runs on, and
                                   a missing one is a frame skipped as already too late to send
                                   (``max_lateness_s``; counted in ``frames_stale``)
  ``{p}/truth/world``              ``TruthFrameMsg`` (sim source only; evaluation/training only)
  ``{p}/sensors/{sensor}/images``  ``ImageFrameMsg`` (binary): IR + depth of every frame, sim
                                   source with ``--images`` only (for marker-extract)
Answers:
  ``{p}/sensors/{sensor}/info``    ``SensorInfoMsg``: intrinsics, frame rate, source, clock offset
Queries:
  ``{p}/clock``                    the mesh clock, every 10 s, best of 16 samples (docs/clock.md)

Frames are not published until the first clock sync: a frame in the mesh is always stamped in
mesh time.
"""
