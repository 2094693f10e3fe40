# syntax=docker/dockerfile:1
# One image for every process of the stack (wmr router, simulator, camera-sim, vision,
# controller, motor-bridge, dashboard, record, ...): docker/compose.yaml picks the command.
#
#   docker build -t wmr-dob .            # from the repository root
#   docker run --rm wmr-dob wmr --help
#
# Two stages make the image: the first installs the project into a venv exactly as `make install`
# does (the Makefile's $(STAMP) rule; tests/test_docker.py fails if the two drift apart), the
# second (runtime) copies only that venv onto a fresh base. `--target simavr` adds the real
# firmware in simavr (built in the firmware stage) for docker/compose.simavr.yaml. Every dependency is a wheel (OpenCV is
# opencv-python-headless, no libGL): no compiler and no extra system library in either stage.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1
# Where PyPI is reached through a mirror or a TLS-inspecting proxy, the builder passes the
# host's pip settings (docker/podman/host.sh does): the index URLs as these arguments, and the
# CA bundle as the secret pip_cert with PIP_CERT=/run/secrets/pip_cert. Both exist only in this
# throw-away stage, never in the image. Unset, pip uses PyPI and its own certificates.
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ARG PIP_CERT
WORKDIR /src
# Layers from the least to the most often changed, so that a rebuild after a code change
# reuses the dependencies and redoes only the project's own install (seconds, not minutes).
# make install: venv, upgrade pip, install the project (here from '.', not editable, no dev extras)
RUN python3 -m venv /opt/venv
RUN --mount=type=secret,id=pip_cert /opt/venv/bin/python -m pip install --quiet --upgrade pip
# the runtime dependencies alone, as pyproject.toml lists them: `pip install .` below finds them installed
COPY pyproject.toml ./
RUN python3 -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'], sep='\n')" > /tmp/requirements.txt
RUN --mount=type=secret,id=pip_cert /opt/venv/bin/python -m pip install --quiet -r /tmp/requirements.txt
COPY README.md ./
COPY wmr ./wmr
COPY services ./services
COPY dashboard ./dashboard
COPY cli ./cli
RUN --mount=type=secret,id=pip_cert /opt/venv/bin/python -m pip install --quiet '.'

# The Uno build of the firmware and the simavr harness that runs it (firmware/Makefile's `sim`
# target), for the image's simavr variant only: Debian's AVR toolchain, Arduino core and simavr.
FROM ${PYTHON_IMAGE} AS firmware
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      make gcc libc6-dev gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libsimavrparts1 >/dev/null \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY firmware ./firmware
RUN make -C firmware sim && install -D -m 0755 firmware/build/wmr_sim /opt/wmr-firmware/wmr_sim \
 && install -m 0644 firmware/build/avr/wmr_dob_fw.elf /opt/wmr-firmware/wmr_dob_fw.elf

FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="wmr-dob" \
      org.opencontainers.image.description="Differential-drive robot trajectory tracking with a disturbance observer: the live stack over Zenoh" \
      org.opencontainers.image.licenses="MIT"
# A fixed, non-root user. Devices come in with compose's group_add (dialout, video by host gid).
ARG WMR_UID=10001
RUN groupadd --system --gid "${WMR_UID}" wmr \
 && useradd --system --uid "${WMR_UID}" --gid wmr --home-dir /home/wmr --create-home --shell /usr/sbin/nologin wmr \
 && install -d -o wmr -g wmr -m 0755 /recordings /state
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    WMR_CONNECT=tcp/127.0.0.1:7447 \
    WMR_ROBOT=sim
USER wmr
WORKDIR /home/wmr
# 7447 zenoh (plain TCP), 7448 zenoh over TLS (docker/zenoh/router-tls.json5), 8080 dashboard
EXPOSE 7447 7448 8080
# Without a service name `wmr health` checks that the router at $WMR_CONNECT answers (right for
# `wmr router`); compose gives each service its own check on its liveliness token.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 CMD ["wmr", "health", "--timeout", "3"]
CMD ["wmr", "--help"]

# The simavr variant (`--target simavr`, docker/compose.simavr.yaml): the same image plus the
# real firmware and the harness's runtime libraries, so `wmr simulator --mcu simavr` runs the
# Uno build instead of the Python emulator. Nothing here is compiled: the toolchain stays in
# the firmware stage.
FROM runtime AS simavr
USER root
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libsimavr2 libelf1 >/dev/null \
 && rm -rf /var/lib/apt/lists/*
COPY --from=firmware /opt/wmr-firmware /opt/wmr-firmware
ENV WMR_SIMAVR_PREBUILT=/opt/wmr-firmware
USER wmr

# The default image (no --target): the last stage, without the firmware.
FROM runtime
