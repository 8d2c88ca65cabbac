# pathmod services image: the repair service, the recorder and the scripted operator.
# Build from the repository root:  docker build -f docker/Dockerfile -t pathmod .
# Any Debian-based image with Python 3.11 (python3, venv) serves as the base; docker/smoke.sh
# builds one locally with debootstrap (no image registry needed) and passes it as BASE.
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH
# A C compiler: pathmod's install builds its collision, distance, feedback and retiming loops
# (pathmod/validity/cbuild.py); without one the MuJoCo checker falls back to mujoco.batch at
# about 40% of the speed and the teleop feedback to Python. python:3.11-slim has none, so it is
# installed here (about 60 MB) and the loops are built below, once, by `pip install .`.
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
# (the build environment fetches setuptools and mujoco-core, the headers the loops compile against)
RUN pip install --no-deps -c constraints.txt . && rm -rf build
USER pathmod
WORKDIR /home/pathmod
# owned by pathmod, so the compose file's named volumes mounted here start writable by it
RUN mkdir -p /home/pathmod/secure /home/pathmod/recordings
# the C loops load as pip built them, with no compiler at first use (CC=false); fails the build
# if the install did not build them
RUN CC=false python -c "from pathmod.validity import cbuild, cloop, distance; from pathmod import feedback, topp; \
assert all(cbuild.prebuilt(src, stem) for stem, src in cbuild.SOURCES.items()), 'the install built no C loops'; \
assert cloop.load() is not None, cloop.load.error; distance._load(); feedback._load(); assert topp.available(), topp.error; \
print('C loops built at install')"

# SIGTERM (docker stop) shuts the services down cleanly: in-flight work finishes or is rejected
STOPSIGNAL SIGTERM
ENTRYPOINT ["pathmod"]
# what to run is the compose file's business (it runs every service in secure mode)
CMD ["--help"]
