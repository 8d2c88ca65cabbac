# pathmod services image: the repair service, the recorder and the scripted operator.
# Build from the repository root:  docker build -f docker/Dockerfile -t pathmod .
# Any Debian-based image with Python 3.11 (python3, venv) serves as the base; docker/smoke.sh
# builds one locally with debootstrap (no image registry needed) and passes it as BASE.
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH
# A C compiler: pathmod compiles its collision, distance and feedback loops on first use
# (pathmod/validity/cloop.py); without one the MuJoCo checker falls back to mujoco.batch at
# about 40% of the speed and the teleop feedback to Python. python:3.11-slim has none, so it is
# installed here (about 60 MB) and the loops are built below, once, at image build time.
RUN command -v cc >/dev/null || (apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*)
WORKDIR /opt/pathmod
# the dependencies first, from pyproject.toml and the lock alone: a layer that a change to the
# code does not invalidate (a rebuild after one takes seconds, not minutes).
# A venv: Debian's own python3 (the debootstrap base) refuses system-wide pip installs (PEP 668).
COPY pyproject.toml constraints.txt ./
RUN python3 -m venv /opt/venv && python -c "import tomllib; \
print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" >requirements.txt \
    && pip install -c constraints.txt -r requirements.txt && useradd --create-home pathmod
COPY README.md ./
COPY pathmod ./pathmod
COPY services ./services
COPY recorder ./recorder
COPY benchmarks ./benchmarks
RUN pip install --no-deps -c constraints.txt . && rm -rf build
USER pathmod
WORKDIR /home/pathmod
# owned by pathmod, so the compose file's named volumes mounted here start writable by it
RUN mkdir -p /home/pathmod/secure /home/pathmod/recordings
# the C loops, compiled into pathmod's cache (~/.cache/pathmod) now rather than in every
# container's first check; fails the build if the compiler cannot build them
RUN python -c "from pathmod.validity import cloop, distance; from pathmod import feedback; \
assert cloop.load() is not None, cloop.load.error; assert distance._load() is not None; assert feedback._load() is not None; print('C loops built')"

# SIGTERM (docker stop) shuts the services down cleanly: in-flight work finishes or is rejected
STOPSIGNAL SIGTERM
ENTRYPOINT ["pathmod"]
# what to run is the compose file's business (it runs every service in secure mode)
CMD ["--help"]
