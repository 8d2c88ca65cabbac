# pathmod services image: the repair service, the recorder and the scripted operator.
# UNTESTED here (no Docker engine on the build machines); see docker/README.md.
# Build from the repository root:  docker build -f docker/Dockerfile -t pathmod .
FROM python:3.11-slim

# MuJoCo's wheel needs no GL for collision checking; libgomp is not needed either.
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/pathmod
COPY pyproject.toml README.md ./
COPY pathmod ./pathmod
COPY services ./services
COPY recorder ./recorder
RUN pip install . && useradd --create-home pathmod
USER pathmod
WORKDIR /home/pathmod

# SIGTERM (docker stop) shuts the services down cleanly: in-flight work finishes or is rejected
STOPSIGNAL SIGTERM
ENTRYPOINT ["pathmod"]
CMD ["serve", "repair", "-m", "client", "-e", "tcp/router:7447", "--no-multicast-scouting", "--cfg", "connect/timeout_ms:30000"]
