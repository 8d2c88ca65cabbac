# A router, a repair service, the recorder and a scripted operator on one Docker network.
# UNTESTED here (no Docker engine on the build machines); see docker/README.md.
# Run from the repository root:  docker compose -f docker/compose.yaml up --build
#
# Docker has no UDP multicast, so every pathmod process is a zenoh *client* of the router with
# an explicit tcp endpoint and multicast scouting off. depends_on orders the starts but does not
# wait for the router to listen: connect/timeout_ms makes each client retry for 30 s instead of
# failing at once. tests/test_docker_files.py runs these commands as written (router mapped to
# loopback, all started together): keep them in step with the CLI.

services:
  router:
    # pin the tag to the zenoh 1.x release matching the eclipse-zenoh wheel you install
    image: eclipse/zenoh:latest
    command: ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447/tcp"   # so `pathmod request -e tcp/localhost:7447 ...` works from the host
    restart: unless-stopped

  repair:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: pathmod:latest
    # add --scene-dir /scenes and a volume to serve your own scenes; --workers defaults to one per core
    command: ["serve", "repair", "-m", "client", "-e", "tcp/router:7447", "--no-multicast-scouting",
              "--cfg", "connect/timeout_ms:30000"]
    depends_on: [router]
    restart: unless-stopped
    stop_grace_period: 15s

  recorder:
    image: pathmod:latest
    command: ["serve", "recorder", "--nice", "-10", "-m", "client", "-e", "tcp/router:7447", "--no-multicast-scouting",
              "--cfg", "connect/timeout_ms:30000"]
    volumes:
      - recordings:/home/pathmod/recordings
    depends_on: [router, repair]
    restart: unless-stopped

  operator:
    image: pathmod:latest
    # --wait-recorder: the route starts once the recorder is up, or its first seconds are missed
    command: ["teleop", "--device", "scripted", "--scene", "walls", "--wait-recorder", "60", "-m", "client",
              "-e", "tcp/router:7447", "--no-multicast-scouting", "--cfg", "connect/timeout_ms:30000"]
    depends_on: [router, recorder]

volumes:
  recordings:
