# syntax=docker/dockerfile:1
# The rfid-pose service image. Build context: the repository root (docker-compose.yml says so):
#   docker build -f docker/Dockerfile -t rfid-pose .
#
# Two stages: the first installs the package and its dependencies into a virtualenv, the second is a
# clean slim base with only that virtualenv and a non-root user. No compiler, no apt packages: every
# dependency ships as a manylinux wheel (opencv-python-headless needs no X or GL libraries).
# Keep the RUN pip lines simple: tests/test_docker_install.py replays them in a fresh virtualenv.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1
RUN python -m venv /opt/rfid-pose
ENV PATH=/opt/rfid-pose/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md constraints.txt ./
COPY app ./app
COPY drivers ./drivers
# constraints.txt pins every dependency to the set CI tests (docs/deployment.md, "Dependencies").
RUN pip install --no-cache-dir -c constraints.txt .

FROM ${PYTHON_IMAGE}
# dialout: serial readers (/dev/ttyUSB*, /dev/ttyACM*); video: V4L2 cameras (/dev/video*). The group
# ids are Debian's (20, 44), the same as on Debian/Ubuntu hosts; see docs/deployment.md otherwise.
RUN useradd --system --uid 10001 --user-group --groups dialout,video \
        --home-dir /var/lib/rfid-pose --create-home --shell /usr/sbin/nologin rfid
COPY --from=build /opt/rfid-pose /opt/rfid-pose
ENV PATH=/opt/rfid-pose/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    RFID_POSE_HTTP__HOST=0.0.0.0 \
    RFID_POSE_HTTP__PORT=8000
WORKDIR /var/lib/rfid-pose
# Numeric, so that a runtime that checks "runAsNonRoot" can tell; it is the rfid user above, whose
# supplementary groups (dialout, video) come with it (compose also adds them with group_add).
USER 10001
EXPOSE 8000
# No curl in a slim image: the venv's Python asks /healthz (urlopen raises on anything but 2xx).
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request as u; u.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('RFID_POSE_HTTP__PORT', '8000'), timeout=4)"]
CMD ["rfid-pose", "serve"]
