# FusionKit mesh on one host: every service in its own container, all from one image.
#
#   docker compose up --build                  # the seed + the whole simulated rig (4 sensors)
#   docker compose --profile per-sensor up --scale kinect-capture=0 --scale kinect-capture-node=4
#                                              # capture in separate containers (see below)
#   docker compose down
#
# (docker-compose v1.28+ reads this file too: `docker-compose up`.)
# Several machines: deploy/compose.hub.yml (overlay for the hub) and
# deploy/compose.capture-node.yml (one per camera PC); docs/deployment.md explains both.
#
# Discovery: every container is a Zenoh peer listening on its own tcp/0.0.0.0:7447; all
# connect to the seed, mesh-clock, by its compose DNS name and learn the others from it by
# gossip. Multicast is off (the mounted config and FUSIONKIT_MULTICAST=0), so nothing outside
# this compose network joins by accident. The container addresses are mutually reachable on
# the compose network, which a peer mesh needs: peers do not forward for each other.

# Settings every FusionKit service shares.
x-fusionkit-service: &fusionkit-service
  image: fusionkit-mesh:latest
  build:
    context: .
    dockerfile: deploy/Dockerfile
  # tini as PID 1: forwards SIGTERM to Python (a PID 1 without handlers would ignore it) and
  # reaps children, so `docker compose stop` shuts the service down cleanly.
  init: true
  # Time between SIGTERM and SIGKILL: a service closes its Zenoh session and flushes state.
  stop_grace_period: 15s
  restart: unless-stopped
  volumes:
    - ./deploy/zenoh/peer.json5:/etc/fusionkit/zenoh.json5:ro

# Zenoh settings of every node that is not the seed.
x-mesh-env: &mesh-env
  FUSIONKIT_ZENOH_CONFIG: /etc/fusionkit/zenoh.json5
  FUSIONKIT_CONNECT: tcp/mesh-clock:7447
  FUSIONKIT_MULTICAST: "0"
  FUSIONKIT_LOG_LEVEL: ${FUSIONKIT_LOG_LEVEL:-info}
  FUSIONKIT_LOG_FORMAT: ${FUSIONKIT_LOG_FORMAT:-text}

services:
  # The seed of the mesh and its clock: every node connects here first (port 7447) and every
  # capture node measures its clock offset against it. It connects to nobody itself.
  mesh-clock:
    <<: *fusionkit-service
    command: ["python", "-m", "fusionkit_services.mesh_clock"]
    environment:
      FUSIONKIT_ZENOH_CONFIG: /etc/fusionkit/zenoh.json5
      FUSIONKIT_LISTEN: tcp/0.0.0.0:7447
      FUSIONKIT_MULTICAST: "0"
      FUSIONKIT_INSTANCE: mesh-clock
      FUSIONKIT_LOG_LEVEL: ${FUSIONKIT_LOG_LEVEL:-info}
      FUSIONKIT_LOG_FORMAT: ${FUSIONKIT_LOG_FORMAT:-text}

  # The whole simulated rig in one process: 4 Kinect v2 around a 4 x 4 m area, one person in
  # natural movement, body frames on fusionkit/sensors/kinect-{0..3}/bodies, ground truth on
  # fusionkit/truth/world; with --images also each frame's IR + depth images on
  # fusionkit/sensors/kinect-{0..3}/images for marker-extract (the props carried by the
  # people; rendered on a worker thread 5 nicer than the body frames' loop: the images thin
  # out first when the CPU is short). The embedded default.
  # Rates every joint of every body frame with the ONNX error model (models/ in the image:
  # the shipped error-boosting.onnx). Scalable: instances can split the sensors with --sensors.
  # error-predict keeps the model of its last accepted swap in the named volume
  # error-predict-state (FUSIONKIT_STATE_DIR): a restarted container serves it again.
  error-predict:
    <<: *fusionkit-service
    command: ["python", "-m", "fusionkit_services.error_predict"]
    environment:
      <<: *mesh-env
      FUSIONKIT_MODELS_DIR: /opt/fusionkit/models
      FUSIONKIT_STATE_DIR: /var/lib/fusionkit
    volumes:
      - ./deploy/zenoh/peer.json5:/etc/fusionkit/zenoh.json5:ro
      - error-predict-state:/var/lib/fusionkit
    depends_on:
      - mesh-clock

  # Under `fusionkit supervise` (docs/reliability.md): a capture that dies is replaced at once
  # by a warm spare in the same container (publishing in 0.04 s), not after a container
  # restart and a fresh interpreter's imports.
  kinect-capture:
    <<: *fusionkit-service
    command:
      - fusionkit
      - supervise
      - --name
      - kinect-capture
      - fusionkit_services.kinect_capture
      - --source
      - sim
      - --sensors
      - "4"
      - --images
      - --worker-nice
      - "5"
    environment:
      <<: *mesh-env
      FUSIONKIT_INSTANCE: rig
    depends_on:
      - mesh-clock

  # Marker candidates from every sensor's IR + depth images (docs/markers.md): threshold,
  # components, sub-pixel centroids, corona depth, on fusionkit/sensors/kinect-{0..3}/markers.
  # The images (850 kB each) cross this host's compose network only; on several machines run
  # it beside its capture node. Its worker thread runs 5 nicer than its loop.
  marker-extract:
    <<: *fusionkit-service
    command: ["python", "-m", "fusionkit_services.marker_extract", "--worker-nice", "5"]
    environment:
      <<: *mesh-env
    depends_on:
      - mesh-clock

  # One capture process per sensor (profile per-sensor, off by default), scalable:
  #   docker compose --profile per-sensor up --scale kinect-capture=0 --scale kinect-capture-node=4
  # Replicas must differ, so nothing here names them: no container_name, no hostname, no
  # published port. What the service makes of that (docs/deployment.md):
  #   instance id = --instance, else FUSIONKIT_INSTANCE, else the container's host name (the
  #                 container id: unique per replica);
  #   sensor ids  = --sensor-id, else FUSIONKIT_SENSOR_ID, else every sensor of the rig
  #                 (not derived from the instance id).
  # FUSIONKIT_SENSOR_ID and FUSIONKIT_INSTANCE are passed through from the shell only when
  # set there, and then every replica gets the same value: today one replica per sensor id
  # (`FUSIONKIT_SENSOR_ID=kinect-2 docker compose --profile per-sensor up kinect-capture-node`).
  # Unscaled kinect-capture above publishes the same rig: run one or the other.
  kinect-capture-node:
    <<: *fusionkit-service
    profiles: ["per-sensor"]
    command:
      - fusionkit
      - supervise
      - --name
      - kinect-capture
      - fusionkit_services.kinect_capture
      - --source
      - sim
      - --sensors
      - "4"
    environment:
      <<: *mesh-env
      # Bare names: copied from the shell running compose when set there, absent otherwise.
      FUSIONKIT_SENSOR_ID:
      FUSIONKIT_INSTANCE:
    depends_on:
      - mesh-clock

  # Every sensor's transform to the main sensor (kinect-0), from the users' skeletons
  # (docs: services/registrar/__init__.py). The registration persists in the named volume
  # registrar-state (FUSIONKIT_STATE_DIR, the service user's home in the image, so the volume
  # starts owned by it): a restarted container publishes it at once;
  # `fusionkit registration reset` starts over.
  registrar:
    <<: *fusionkit-service
    command: ["python", "-m", "fusionkit_services.registrar", "--main-sensor", "kinect-0"]
    environment:
      <<: *mesh-env
      FUSIONKIT_STATE_DIR: /var/lib/fusionkit
    volumes:
      - ./deploy/zenoh/peer.json5:/etc/fusionkit/zenoh.json5:ro
      - registrar-state:/var/lib/fusionkit
    depends_on:
      - mesh-clock

  # One skeleton per person from every sensor's rated skeletons, on fusionkit/fused/frame
  # (every tick, 30 Hz by default) and fusionkit/fused/users/<id> (latched); docs:
  # services/fuser/__init__.py. --no-clock: mesh-clock stays the one clock host and the seed
  # (a restarted fuser, e.g. with other options, must not take the seed or a second clock with
  # it); the fuser polls the clock like a capture node. Start-time options as flags here or
  # FUSIONKIT_RATE_HZ, FUSIONKIT_DELAY_S, ... in `environment`; at run time
  # `fusionkit fuser config --set rate_hz=60`. Its rigid-body definitions (`fusionkit rigid
  # define NAME`, rigid_bodies.toml) persist in the named volume fuser-state.
  fuser:
    <<: *fusionkit-service
    command: ["python", "-m", "fusionkit_services.fuser", "--no-clock"]
    environment:
      <<: *mesh-env
      FUSIONKIT_STATE_DIR: /var/lib/fusionkit
    volumes:
      - ./deploy/zenoh/peer.json5:/etc/fusionkit/zenoh.json5:ro
      - fuser-state:/var/lib/fusionkit
    depends_on:
      - mesh-clock

  # A warm standby fuser (`docker compose --profile standby up`; docs/mesh.md, "Standby
  # fuser"): it fuses the same inputs and publishes nothing while the fuser above lives (the
  # oldest live fuser is the active one), and takes over within a tick of its death with the
  # same user ids. Run it on another machine for a mesh without a single point of failure.
  fuser-standby:
    <<: *fusionkit-service
    profiles: ["standby"]
    command: ["python", "-m", "fusionkit_services.fuser", "--no-clock", "--instance", "standby"]
    environment:
      <<: *mesh-env
      FUSIONKIT_STATE_DIR: /var/lib/fusionkit
    volumes:
      - ./deploy/zenoh/peer.json5:/etc/fusionkit/zenoh.json5:ro
      - fuser-standby-state:/var/lib/fusionkit
    depends_on:
      - mesh-clock

  # The fused output for non-Zenoh clients (docs/exporter.md): the viewer, GET /frame and the
  # REST API /api/v1 on 8083, the original FusionKit's WebSockets on 82 (fused) and 81 (per
  # sensor). Inside the container it listens on every interface (--bind 0.0.0.0: the
  # container's loopback is unreachable through a port mapping); the host publishes the ports
  # on its own loopback only. To serve other machines, drop the "127.0.0.1:" of a mapping.
  exporter:
    <<: *fusionkit-service
    command: ["python", "-m", "fusionkit_services.exporter", "--bind", "0.0.0.0"]
    environment:
      <<: *mesh-env
    ports:
      - "127.0.0.1:8083:8083"   # viewer, REST, v1 stream: http://127.0.0.1:8083/
      - "127.0.0.1:82:8082"     # FusionKit fused WebSocket (the original's port 82)
      - "127.0.0.1:81:8081"     # FusionKit per-sensor WebSocket (the original's port 81)
    volumes:
      - ./deploy/zenoh/peer.json5:/etc/fusionkit/zenoh.json5:ro
      - exporter-captures:/var/lib/fusionkit
    depends_on:
      - mesh-clock

volumes:
  registrar-state:
  fuser-state:                        # the fuser's rigid-body definitions, its user-id block
  fuser-standby-state:                # the same, of the standby fuser
  error-predict-state:                # the model of error-predict's last accepted swap
  exporter-captures:                  # the exporter's captures
