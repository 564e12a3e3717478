"""Fusion: from rated sensor skeletons to one skeleton per person (paper, "Fusion").

Pure numpy cores, no I/O; the fuser service and ``fusionkit eval`` run the same objects.

* :mod:`.settings` — every knob, typed and validated (rate, delay, data model, approach, filters).
* :mod:`.sync` — per-sensor buffers; linear interpolation / bounded extrapolation to a time.
* :mod:`.users` — user correspondence across sensors and stable user ids.
* :mod:`.filters` — Kalman filters, bone lengths, shoulder alignment, velocity limit, mirroring.
* :mod:`.fuse` — the joint and bone data models x best / weighted / outlier (equation 2).
* :mod:`.fuser` — :class:`~.fuser.Fuser`, the whole per-frame pipeline.

Its evaluation against the simulator's truth (``fusionkit eval``, the baselines, the online
comparison) lives in :mod:`fusionkit.evaluation`.
"""
