# graspq on one lab PC with the real devices (docker compose up). Not run in CI (no Docker engine
# there); tests/test_compose.py parses it. Multicast scouting is off everywhere: services find the
# router by its address.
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
  environment:
    GRASPQ_CONNECT: tcp/router:7447
    GRASPQ_RIG: default
  depends_on:
    - router

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--cfg=scouting/multicast/enabled:false", "-l", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"
    restart: unless-stopped

  hand:
    <<: *graspq
    # SocketCAN interfaces live in the host's network namespace.
    network_mode: host
    environment:
      GRASPQ_CONNECT: tcp/127.0.0.1:7447
      GRASPQ_RIG: default
    command: ["graspq", "hand", "--interface", "socketcan", "--channel", "can0"]
    stop_signal: SIGTERM
    stop_grace_period: 5s

  tactile:
    <<: *graspq
    devices:
      - /dev/ttyACM0:/dev/ttyACM0
    command: ["graspq", "tactile", "--port", "/dev/ttyACM0"]

  tracker:
    <<: *graspq
    devices:
      - /dev/ttyUSB0:/dev/ttyUSB0
    command: ["graspq", "tracker", "--port", "/dev/ttyUSB0"]

  quality:
    <<: *graspq
    command: ["graspq", "quality", "--config", "config/quality.yaml"]
