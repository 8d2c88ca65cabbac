# A router, a repair service, the recorder and a scripted operator on one Docker network, in
# secure mode: TLS with client certificates, a password per identity, and the router's
# default-deny access control (docs/security.md).
# Run from the repository root:  docker compose -f docker/compose.yaml up --build
# (or podman-compose). docker/smoke.sh builds the image and runs this file as written, with podman
# on a locally built base image, and checks the operator's episode comes back repaired and valid
# (docker/README.md has what it printed).
#
# `secure-init` writes the CA, the identities and their zenoh configs into the `secure` volume
# once (run again, it keeps what exists); every other service mounts it read-only and starts
# with nothing but `-c /home/pathmod/secure/<identity>.json5`. Every pathmod process is a zenoh
# *client* of the router with multicast and gossip scouting off (peers that scout each other
# would bypass the router's access control). depends_on orders the starts but does not wait for
# the router to listen: connect/timeout_ms makes each client retry for 30 s instead of failing at
# once. tests/test_docker_files.py runs these commands as written (router mapped to loopback, the
# volume to a directory): keep them in step with the CLI.

services:
  secure-init:
    # BASE: any Debian-based image with Python 3.11 (docker/Dockerfile)
    build: {context: .., dockerfile: docker/Dockerfile, args: {BASE: "${BASE:-python:3.11-slim}"}}
    image: pathmod:latest
    # --operator NAME (repeatable) for more operators; the router's certificate names `router`
    # (what the containers connect to) and localhost (the published port, from the host)
    command: ["secure", "init", "/home/pathmod/secure", "--listen", "tls/0.0.0.0:7447",
              "--connect", "tls/router:7447", "--operator", "operator"]
    volumes:
      - secure:/home/pathmod/secure
    restart: "no"

  router:
    image: pathmod:latest
    command: ["router", "-c", "/home/pathmod/secure/router.json5"]
    volumes:
      - secure:/home/pathmod/secure:ro
    ports:
      - "7447:7447/tcp"   # so `pathmod remote list -c viewer.json5 -e tls/localhost:7447` works from the host
    depends_on:
      secure-init: {condition: service_completed_successfully}
    restart: unless-stopped

  repair:
    image: pathmod:latest
    # add --scene-dir /scenes and a volume to serve your own scenes; --workers defaults to one per core
    command: ["serve", "repair", "-c", "/home/pathmod/secure/repair.json5", "--cfg", "connect/timeout_ms:30000"]
    volumes:
      - secure:/home/pathmod/secure:ro
    depends_on: [router]
    restart: unless-stopped
    stop_grace_period: 15s

  recorder:
    image: pathmod:latest
    command: ["serve", "recorder", "--nice", "-10", "-c", "/home/pathmod/secure/recorder.json5",
              "--cfg", "connect/timeout_ms:30000"]
    volumes:
      - secure:/home/pathmod/secure:ro
      - recordings:/home/pathmod/recordings
    depends_on: [router, repair]
    restart: unless-stopped

  operator:
    image: pathmod:latest
    # --wait-recorder: the route starts once the recorder is up, or its first seconds are missed
    command: ["teleop", "--device", "scripted", "--scene", "walls", "--wait-recorder", "60",
              "-c", "/home/pathmod/secure/operator.json5", "--cfg", "connect/timeout_ms:30000"]
    volumes:
      - secure:/home/pathmod/secure:ro
    depends_on: [router, recorder]

volumes:
  secure:
  recordings:
