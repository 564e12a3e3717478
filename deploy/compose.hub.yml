# FusionKit mesh, overlay for the hub machine of a multi-machine mesh (docs/deployment.md).
#
#   FUSIONKIT_HUB=192.168.1.10 \
#     docker compose -f docker-compose.yml -f deploy/compose.hub.yml up -d --build
#
# The hub runs the seed (mesh-clock) and the pipeline services (error-predict, the registrar,
# the fuser); the cameras are on other machines (deploy/compose.capture-node.yml, one per camera PC).
#
# Host networking: container addresses on a compose bridge are not reachable from other
# machines, and Zenoh peers gossip the addresses they listen on, so the hub's services listen
# on the hub's own LAN address instead. They share the host's ports, so each one gets a port
# of its own: 7447 is the seed; the others take the next ones (7448 the simulated rig,
# 7449 error-predict, 7450 the registrar, 7451 the fuser, 7452 the exporter, 7453
# marker-extract, 7454 a standby fuser; open 7447-7457/tcp on the hub).
# Camera PCs need only 7447/tcp open.
#
# Paths in an overlay are relative to the project directory (the first file's), so this file
# mounts nothing new; the configuration mount comes from docker-compose.yml.

services:
  mesh-clock:
    network_mode: host
    environment:
      # The hub's address on the network the camera PCs share: the locator that gossip hands
      # to every node. A wildcard (0.0.0.0) would also advertise docker0 and other addresses
      # that the camera PCs cannot reach and would try one by one.
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447

  # The simulated rig stays off on the hub (the cameras are the capture nodes); start it to
  # try the multi-machine wiring without cameras:
  #   docker compose -f docker-compose.yml -f deploy/compose.hub.yml --profile hub-sim up
  kinect-capture:
    profiles: ["hub-sim"]
    network_mode: host
    depends_on:
      - mesh-clock
    environment:
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7448
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447

  # Markers from the simulated rig's images, beside it (profile hub-sim too: the images stay on
  # this host). With cameras, marker-extract runs on each camera PC beside its capture.
  marker-extract:
    profiles: ["hub-sim"]
    network_mode: host
    depends_on:
      - mesh-clock
    environment:
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7453
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447

  # Scaled replicas on one host share its ports: each listens on a port the system picks.
  # Remote nodes may not reach those ports through a firewall; the links still form from the
  # replica's side (outgoing), since a Zenoh link between two peers needs only one of them to
  # reach the other.
  kinect-capture-node:
    network_mode: host
    environment:
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:0
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447

  # The pipeline services, each on a port of its own.
  error-predict:
    network_mode: host
    depends_on:
      - mesh-clock
    environment:
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7449
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447

  # The registrar's state volume (registrar-state) comes from docker-compose.yml.
  registrar:
    network_mode: host
    depends_on:
      - mesh-clock
    environment:
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7450
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447

  # The fuser polls mesh-clock (--no-clock in docker-compose.yml) and publishes the fused
  # users to every node, e.g. user programs on other machines.
  fuser:
    network_mode: host
    depends_on:
      - mesh-clock
    environment:
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7451
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447

  # The standby fuser (--profile standby), when it runs on the hub too; on a machine of its
  # own it needs only the seed's address (docs/mesh.md, "Standby fuser").
  fuser-standby:
    network_mode: host
    depends_on:
      - mesh-clock
    environment:
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7454
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447

  # The exporter on the hub's own ports (host networking: docker-compose.yml's port mappings
  # do not apply): 8083 (viewer, REST), 8082 and 8081 (the FusionKit WebSockets), on the
  # hub's loopback only. To serve the other machines, e.g. a game engine on a camera PC, use
  # "--bind", "${FUSIONKIT_HUB}" in the command instead (and open 8081-8083/tcp).
  exporter:
    network_mode: host
    command: ["python", "-m", "fusionkit_services.exporter", "--bind", "127.0.0.1"]
    depends_on:
      - mesh-clock
    environment:
      FUSIONKIT_LISTEN: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7452
      FUSIONKIT_CONNECT: tcp/${FUSIONKIT_HUB:?set FUSIONKIT_HUB to this hub machine's IP address on the network the camera PCs reach}:7447
