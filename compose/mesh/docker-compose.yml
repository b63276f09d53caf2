# One vehicle of a MOPP fleet on its own host: its router meshed with the other hosts' routers, its SLAM,
# detector and camera replay in the namespace mopp/<vehicle>, and optionally a planner replica.
#   MOPP_VEHICLE=car1 MOPP_MESH_PEERS=tcp/10.0.0.2:7447,tcp/10.0.0.3:7447 MOPP_MESH_IFACE=eth0 \
#     docker compose -f compose/mesh/docker-compose.yml up -d
#   MOPP_DATA=/path/to/kitti ... docker compose -f compose/mesh/docker-compose.yml --profile replay run --rm replay
# Each host names the *other* hosts in MOPP_MESH_PEERS (one host may leave it empty: the others connect to it).
# Camera frames never leave the host: the router denies camera keys on MOPP_MESH_IFACE (docs/mesh.md).

name: mopp-vehicle

x-vehicle: &vehicle
  image: ${MOPP_IMAGE:-mopp:latest}
  build:
    context: ../..
    dockerfile: compose/Dockerfile
  restart: unless-stopped
  init: true
  network_mode: host  # the router must see the host's own interface to keep frames off it
  depends_on:
    router:
      condition: service_started
  environment: &vehicle-env
    MOPP_ZENOH_CONNECT: tcp/127.0.0.1:7447  # the services talk to their own host's router only, on loopback
    MOPP_NAMESPACE: mopp/${MOPP_VEHICLE:?set MOPP_VEHICLE to this vehicle's name}
    MOPP_STATE_DIR: /var/lib/mopp
  volumes:
    - mopp-state:/var/lib/mopp
  read_only: true
  tmpfs:
    - /tmp
    - /var/cache/mopp
  security_opt:
    - no-new-privileges:true
  cap_drop:
    - ALL

services:
  router:
    <<: *vehicle
    depends_on: {}
    # one listener for both: the services on loopback (never the mesh interface), the other routers on eth0
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--connect", "${MOPP_MESH_PEERS:-}", "--mesh-interface", "${MOPP_MESH_IFACE:-eth0}",
              "--namespace", "mopp/${MOPP_VEHICLE:?set MOPP_VEHICLE to this vehicle's name},mopp/fleet"]

  slam:
    <<: *vehicle
    command: ["slam"]
    deploy:
      resources:
        limits:
          memory: 4g

  detector:
    <<: *vehicle
    command: ["detector", "--threads", "${MOPP_DETECTOR_THREADS:-2}"]
    deploy:
      resources:
        limits:
          memory: 4g

  # A planner replica of the fleet's map (profile "planner"): two hosts running it answer mopp/fleet/plan both.
  planner:
    <<: *vehicle
    profiles: ["planner"]
    command: ["planner", "--namespace", "mopp/fleet", "--replica"]

  replay:
    <<: *vehicle
    profiles: ["replay"]
    restart: "no"
    command: ["replay", "--kitti", "/data", "--sequence", "${MOPP_SEQUENCE:-00}", "--rate", "${MOPP_RATE:-1}",
              "--no-progress"]
    volumes:
      - ${MOPP_DATA:-./data}:/data:ro

volumes:
  mopp-state:
