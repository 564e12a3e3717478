"""error-predict: rates every joint of every body frame with a predicted error in cm.

For each body frame it computes the paper's 8 heuristics per joint (``fusionkit.heuristics``),
runs the error model (ONNX, through onnxruntime: one batch per frame) and publishes the frame
with a predicted error per joint and the version of the model that rated it. Several instances
can split the sensors (``--sensors 'kinect-0'``, a key chunk or wildcard).

Subscribes:
  ``{p}/sensors/{sensors}/bodies``  ``BodyFrameMsg``
  ``{p}/models/error/upload``       raw ONNX bytes: serve this model (attachment: its name)
  ``{p}/models/error/swap``         ``ModelSwapMsg``: serve this file under the models directory
Publishes:
  ``{p}/sensors/{sensor}/rated``    ``RatedFrameMsg``
  ``{p}/models/error/status``       ``ModelStatusMsg`` (latched): each swap's outcome
Answers:
  ``{p}/models/error/active``       ``ModelInfoMsg``: name, kind, version, hash, metrics
  ``{p}/models/error/status``       ``ModelStatusMsg``: the last swap's outcome, or before any
                                    swap the model loaded at start ("since start")
Queries:
  ``{p}/clock``                     the mesh clock (for ``t_rated_ns``)

Rating runs off the event loop, in one worker thread (``worker``): the loop hands each frame
over through a bounded drop-oldest queue (drops counted in ``dropped``), the thread rates and
encodes the frames in arrival order, and the loop publishes them.

Hot-swap: a new model is validated off the event loop (ONNX checks, input and output shapes,
metadata, the golden probe, finite outputs on edge rows) and then swapped between two frames
(the rating thread reads the served model once per frame); a frame is rated by exactly one
model, named in its message. A bad model is refused with the reason on the status key and in
the log, and the old model keeps serving. An accepted model is saved in the state directory
and served again after a restart (``active``).
"""
