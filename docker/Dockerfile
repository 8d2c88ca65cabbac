# pathmod services image: the repair service, the recorder and the scripted operator.
# UNTESTED here (no Docker engine on the build machines); see docker/README.md.
# Build from the repository root:  docker build -f docker/Dockerfile -t pathmod .
FROM python:3.11-slim

# MuJoCo's wheel needs no GL for collision checking; libgomp is not needed either.
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/pathmod
COPY pyproject.toml README.md constraints.txt ./
COPY pathmod ./pathmod
COPY services ./services
COPY recorder ./recorder
RUN pip install -c constraints.txt . && useradd --create-home pathmod
USER pathmod
WORKDIR /home/pathmod
# owned by pathmod, so the compose file's named volumes mounted here start writable by it
RUN mkdir -p /home/pathmod/secure /home/pathmod/recordings

# SIGTERM (docker stop) shuts the services down cleanly: in-flight work finishes or is rejected
STOPSIGNAL SIGTERM
ENTRYPOINT ["pathmod"]
# what to run is the compose file's business (it runs every service in secure mode)
CMD ["--help"]
