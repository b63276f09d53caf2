# MOPP on one machine: router, planner, detector and slam, plus the replay publisher (profile "replay").
#   compose/make-secrets.sh router localhost     # certificates + passwords in compose/secrets/
#   sudo chown -R 10001:10001 compose/secrets     # readable by the containers' user only
#   docker compose -f compose/docker-compose.yml up -d --build
#   MOPP_DATA=/path/to/kitti docker compose -f compose/docker-compose.yml --profile replay run --rm replay
# Several machines: see compose/README.md (same image, MOPP_ZENOH_CONNECT pointing at the router host).

name: mopp

x-mopp: &mopp
  image: ${MOPP_IMAGE:-mopp:latest}
  build:
    context: ..
    dockerfile: compose/Dockerfile
  restart: unless-stopped
  init: true  # forwards SIGTERM so that each service stops cleanly and closes its Zenoh session
  depends_on:
    router:
      condition: service_started
  volumes:
    - ${MOPP_SECRETS:-./secrets}:/etc/mopp/zenoh:ro
    - mopp-state:/var/lib/mopp
  environment: &mopp-env
    MOPP_ZENOH_CONNECT: ${MOPP_ZENOH_CONNECT:-tls/router:7447}
    MOPP_STATE_DIR: /var/lib/mopp
  read_only: true
  tmpfs:
    - /tmp
    - /var/cache/mopp  # numba kernel cache (the root file system is read-only)
  security_opt:
    - no-new-privileges:true
  cap_drop:
    - ALL
  logging:
    driver: json-file
    options:
      max-size: 20m
      max-file: "5"

services:
  router:
    <<: *mopp
    depends_on: {}
    command: ["router", "--zenoh-config", "/etc/mopp/zenoh/router.json5"]
    environment:
      MOPP_STATE_DIR: /var/lib/mopp
    ports:
      - "${MOPP_ROUTER_PORT:-7447}:7447"  # TLS only; expose it to the other machines of the deployment
    volumes:
      - ${MOPP_SECRETS:-./secrets}:/etc/mopp/zenoh:ro

  planner:
    <<: *mopp
    command: ["planner"]
    environment:
      <<: *mopp-env
      ZENOH_CONFIG: /etc/mopp/zenoh/client-planner.json5

  detector:
    <<: *mopp
    command: ["detector", "--threads", "${MOPP_DETECTOR_THREADS:-2}"]
    environment:
      <<: *mopp-env
      ZENOH_CONFIG: /etc/mopp/zenoh/client-detector.json5
    deploy:
      resources:
        limits:
          memory: 4g

  slam:
    <<: *mopp
    command: ["slam"]
    environment:
      <<: *mopp-env
      ZENOH_CONFIG: /etc/mopp/zenoh/client-slam.json5
    deploy:
      resources:
        limits:
          memory: 4g

  # One-shot: publishes a KITTI-layout sequence, then exits (docker compose --profile replay run replay).
  replay:
    <<: *mopp
    profiles: ["replay"]
    restart: "no"
    command: ["replay", "--kitti", "/data", "--sequence", "${MOPP_SEQUENCE:-00}", "--rate", "${MOPP_RATE:-1}",
              "--no-progress"]
    environment:
      <<: *mopp-env
      ZENOH_CONFIG: /etc/mopp/zenoh/client-replay.json5
    volumes:
      - ${MOPP_SECRETS:-./secrets}:/etc/mopp/zenoh:ro
      - ${MOPP_DATA:-./data}:/data:ro

  # The live page (mopp web) as the read-only "viewer" user, on the host's loopback only:
  #   docker compose -f compose/docker-compose.yml --profile web up -d web   -> http://127.0.0.1:8321/
  web:
    <<: *mopp
    profiles: ["web"]
    command: ["web", "--host", "0.0.0.0", "--port", "8321"]  # inside the container; published on loopback below
    environment:
      <<: *mopp-env
      ZENOH_CONFIG: /etc/mopp/zenoh/client-viewer.json5
    ports:
      - "127.0.0.1:${MOPP_WEB_PORT:-8321}:8321"
    volumes:
      - ${MOPP_SECRETS:-./secrets}:/etc/mopp/zenoh:ro

volumes:
  mopp-state:
