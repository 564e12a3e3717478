"""marker-extract: marker candidates from one sensor's IR and depth images (paper, "Marker
Tracking").

One instance per sensor (``--sensors kinect-0``) or per host (``--sensors '*'``), beside its
kinect-capture instance so that the images stay on the capture host. For each image frame it
runs the marker core (``fusionkit.markers``): amplification and threshold of the IR image, the
mask (manual regions and the one learned from stray reflections), connected components with
area and circularity limits, intensity-weighted sub-pixel centroids; then the corona (valid
depth in an annulus around each blob, outliers rejected, one robust z), back-projection with
the sensor's intrinsics and distortion, the correction to the marker's centre and the
real-world size check; each candidate gets a predicted error (``fusionkit.markers.error_model``).

Subscribes:
  ``{p}/sensors/{sensor}/images``   ``ImageFrameMsg``: one exposure's IR and depth (binary)
  ``{p}/sensors/{sensor}/info``     queried at start for the intrinsics (``SensorInfoMsg``)
Publishes:
  ``{p}/sensors/{sensor}/markers``  ``MarkerFrameMsg``: every image frame, also with no marker
Answers:
  ``{p}/markers/mask``              ``MarkerMaskMsg``: each sensor's mask state; a query whose
                                    payload is a ``learn`` or ``clear`` command applies it first
                                    (learn: the next N frames, no marker meant to be in view)
  ``{p}/markers/debug/{sensor}``    ``ImageFrameMsg`` (binary), on request only: the sensor's last
                                    frame thresholded and masked (IR 0 / 8191) with its depth

Malformed input is counted and dropped, never fatal: undecodable or wrong-size image frames in
``decode_errors``, frames the core fails on in ``frames_refused``. Slow extraction never
queues: the latest frame per sensor is kept and older ones are dropped (``frames_dropped``).
"""
