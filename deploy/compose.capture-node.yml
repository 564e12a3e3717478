# FusionKit mesh, one camera PC of a multi-machine mesh: the capture of its one Kinect v2.
# A file of its own (not an overlay), run on the camera PC from the repository root:
#
#   export FUSIONKIT_HUB=192.168.1.10        # the hub (the seed, mesh-clock on port 7447)
#   export FUSIONKIT_NODE_IP=192.168.1.21    # this PC's address on the same network
#   export FUSIONKIT_SENSOR_ID=kinect-1      # this camera's sensor id, unique in the mesh
#   docker compose -f deploy/compose.capture-node.yml up -d --build
#
# A missing variable is refused before anything starts, with the message below.
#
# Without a camera (trying the wiring), replay one sensor of a recording instead:
#   docker compose -f deploy/compose.capture-node.yml run --rm \
#     -v "$PWD/out:/recordings:ro" kinect-capture \
#     python -m fusionkit_services.kinect_capture --source replay \
#       --recording /recordings/run.jsonl.gz --loop
# (FUSIONKIT_SENSOR_ID then picks which sensor of the recording this node publishes.)
#
# Host networking: the hub and the other nodes must reach this node's listener directly
# (Zenoh peers do not forward for each other, and a compose bridge address is not reachable
# from other machines). Open 7447/tcp on this PC. Multicast stays off: nodes find each other
# through the hub (gossip), not by scouting the LAN.

services:
  kinect-capture:
    image: fusionkit-mesh:latest
    build:
      # Relative to this file: the repository root.
      context: ..
      dockerfile: deploy/Dockerfile
    network_mode: host
    init: true
    stop_grace_period: 15s
    restart: unless-stopped
    # under `fusionkit supervise`: a capture that dies is replaced at once by a warm spare
    # (docs/reliability.md), not after a container restart
    command:
      - fusionkit
      - supervise
      - --name
      - kinect-capture
      - fusionkit_services.kinect_capture
      - --source
      - kinect
    environment:
      FUSIONKIT_ZENOH_CONFIG: /etc/fusionkit/zenoh.json5
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to the hub machine's IP}:7447
      # This PC's own address: the only locator gossip hands to the other nodes (a wildcard
      # would also advertise docker0 and other addresses they cannot reach).
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_NODE_IP:?set FUSIONKIT_NODE_IP to this camera PC's IP on the network the hub reaches}:7447
      FUSIONKIT_SENSOR_ID: ${FUSIONKIT_SENSOR_ID:?set FUSIONKIT_SENSOR_ID to this camera's sensor id, unique in the mesh (e.g. kinect-1)}
      FUSIONKIT_MULTICAST: "0"
      FUSIONKIT_LOG_LEVEL: ${FUSIONKIT_LOG_LEVEL:-info}
      FUSIONKIT_LOG_FORMAT: ${FUSIONKIT_LOG_FORMAT:-text}
    volumes:
      - ./zenoh/peer.json5:/etc/fusionkit/zenoh.json5:ro
    # A real Kinect v2 on Linux (libfreenect2) needs the USB device in the container:
    # devices:
    #   - /dev/bus/usb:/dev/bus/usb
