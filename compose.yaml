# graspq on one lab PC with the real devices (docker compose up). Not run in CI (no Docker engine
# there); tests/test_compose.py parses it. Multicast scouting is off everywhere: services find the
# router by its address.
#
# Secure by default (docs/security.md): the one-shot `credentials` service writes a password per
# role and the configs into the `graspq-secrets` volume (kept across restarts); zenohd requires the
# usrpwd login and applies the access control in /secrets/router.json5; each service logs in with
# its own role's file. Read a login for another machine with
#   docker compose run --rm credentials cat /secrets/viewer.json5
x-graspq: &graspq
  build:
    context: .
    dockerfile_inline: |
      FROM python:3.11-slim
      WORKDIR /app
      COPY . /app
      RUN pip install --no-cache-dir .
  image: graspq:latest
  restart: unless-stopped
  volumes:
    - graspq-secrets:/secrets:ro
  depends_on:
    - router

x-environment: &environment
  GRASPQ_CONNECT: tcp/router:7447
  GRASPQ_RIG: default

services:
  credentials:
    <<: *graspq
    restart: "no"
    volumes:
      - graspq-secrets:/secrets
    depends_on: []
    command: ["graspq", "router", "--init-only", "--rig", "default", "--secrets", "/secrets"]

  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/secrets/router.json5", "--cfg=scouting/multicast/enabled:false", "-l", "tcp/0.0.0.0:7447"]
    volumes:
      - graspq-secrets:/secrets:ro
    depends_on:
      credentials:
        condition: service_completed_successfully
    ports:
      - "7447:7447"
    restart: unless-stopped

  hand:
    <<: *graspq
    # SocketCAN interfaces live in the host's network namespace.
    network_mode: host
    environment:
      <<: *environment
      GRASPQ_CONNECT: tcp/127.0.0.1:7447
      GRASPQ_ZENOH_CONFIG: /secrets/hand.json5
    command: ["graspq", "hand", "--interface", "socketcan", "--channel", "can0"]
    stop_signal: SIGTERM
    stop_grace_period: 5s

  tactile:
    <<: *graspq
    environment:
      <<: *environment
      GRASPQ_ZENOH_CONFIG: /secrets/tactile.json5
    devices:
      - /dev/ttyACM0:/dev/ttyACM0
    command: ["graspq", "tactile", "--port", "/dev/ttyACM0"]

  tracker:
    <<: *graspq
    environment:
      <<: *environment
      GRASPQ_ZENOH_CONFIG: /secrets/tracker.json5
    devices:
      - /dev/ttyUSB0:/dev/ttyUSB0
    command: ["graspq", "tracker", "--port", "/dev/ttyUSB0"]

  quality:
    <<: *graspq
    environment:
      <<: *environment
      GRASPQ_ZENOH_CONFIG: /secrets/quality.json5
    command: ["graspq", "quality", "--config", "config/quality.yaml"]

volumes:
  graspq-secrets:
