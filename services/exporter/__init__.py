"""exporter: the fused output for the tools people already use (REST, WebSocket, UDP, VMC, BVH).

One asyncio process (aiohttp for HTTP and WebSocket: one well-kept library for server and
client, asyncio-native, no ASGI layer) that subscribes the fused frames and serves them:

- ``--fusionkit-port`` (8082; the original FusionKit's 82): the compatible fused WebSocket,
  letters ``"s"`` (skeletons, type 32) and ``"m"`` (markers, type 4);
- ``--sensor-port`` (8081; the original SensorServer's 81): one sensor's raw data,
  ``/sensor/<id>`` or ``?sensor=<id>``, letters ``"s"``, ``"m"``, ``"b"``, ``"t"``, ``"d"``;
- ``--http-port`` (8083): ``GET /frame`` (the skeleton reply), the REST API ``/api/v1/...``,
  the push stream ``ws://.../api/v1/stream`` and the viewer at ``/``;
- and every output of ``service.build_outputs`` (UDP, VMC, captures), each offered every
  fused frame (latest-frame, drop-old, counted).

Every server listens on ``--bind`` (127.0.0.1 unless given). docs/exporter.md has the formats.

Subscribes:
  ``{p}/fused/frame``               ``FusedFrameMsg``: every output's input
  ``{p}/fused/markers``             ``FusedMarkersMsg``: the markers that go with each frame
  ``{p}/fused/rigid/*``             ``RigidBodyMsg`` (latched): the rigid bodies found
  ``{p}/sensors/*/bodies|rated|markers`` the newest of each sensor, for the per-sensor port
                                    (kept undecoded until a client asks)
  ``{p}/sensors/{id}/images``       while a per-sensor client asks for that sensor's images
  ``{p}/registrar/state``           ``RegistrationStateMsg`` (latched): ``/api/v1/registration``
  ``{p}/stats/*/*``                 ``ServiceStatsMsg``: the fuser's figures in ``/api/v1/health``
  ``{p}/models/error/status``       the error model in ``/api/v1/health`` (latched)
  ``{p}/alive/**``                  liveliness: who is alive
Publishes:
  nothing on the mesh but its stats and liveliness (its outputs are sockets and files)
Answers:
  ``{p}/stats/exporter/{instance}`` its counters: ``frames_in``, ``compat_requests``,
                                    ``bad_requests``, ``compat_clients``, ``sensor_clients``,
                                    ``refused`` (over --max-clients), ``ws_clients``,
                                    ``ws_sent``, ``ws_dropped``, ... and each
                                    output's as ``{output}_{counter}``; latency: the time to
                                    hand a frame to every output
Queries:
  ``{p}/registrar/state``           once, when asked before the latched state arrived
  ``{p}/sensors/*/info``            for ``/api/v1/sensors``
  ``{p}/models/error/active``       for ``/api/v1/health`` while no model status has arrived
"""
