# Local two-container demo: the executor and the commander on a compose network,
# started with the same CLI as on two hosts. The GUI recording and the session
# recording land in ./runs on the host.
#
#   docker compose up --build            # or: docker-compose up --build
#   # watch the robot's camera from the host: the video is keyed like the commands, so
#   # video-view authenticates (same TELEGRASP_KEY) and re-serves it plain on loopback
#   telegrasp video-view 127.0.0.1:47801 --serve 127.0.0.1:47811 &
#   ffplay tcp://127.0.0.1:47811
#
# The command link is authenticated with TELEGRASP_KEY (a fixed demo default on
# this private network; set your own for anything else, e.g. from
# `openssl rand -base64 32`: a key needs at least 16 distinct bytes). The executor
# binds 0.0.0.0 inside its container, which it does only with a key.
x-key: &key
  TELEGRASP_KEY: ${TELEGRASP_KEY:-local-compose-demo-key-change-me-0123456789}

services:
  executor:
    build: .
    image: telegrasp:local
    command: ["executor", "--bind", "0.0.0.0:47800", "--video-bind", "0.0.0.0:47801"]
    environment: *key
    ports:
      - "127.0.0.1:47801:47801/tcp"   # video, for ffplay on the host
    networks: [telegrasp]

  commander:
    image: telegrasp:local
    depends_on: [executor]
    # the virtual subject and the simulated operator stand in for a person (paper settings:
    # standard CCA, 4 s gaze); with a real amplifier use --eeg lsl --calibration FILE instead
    command: ["commander", "--executor", "executor:47800", "--record", "/runs",
              "--operator", "standing_cylinder"]
    environment: *key
    volumes:
      - ./runs:/runs
    networks: [telegrasp]

networks:
  telegrasp: {}
