# syntax=docker/dockerfile:1
# swarm: one image for the router, the world and every agent.
#   docker build -f docker/Dockerfile -t swarm:latest .
#   docker run --rm swarm:latest --help
# Stage 1 builds the project wheel and collects the wheels of its
# dependencies; stage 2 installs them offline into a clean slim image that has
# no compiler, no pip cache and no source tree, and runs as a non-root user.

ARG PYTHON_IMAGE=python:3.12-slim-bookworm

FROM ${PYTHON_IMAGE} AS builder
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY swarm ./swarm
COPY agents ./agents
COPY world ./world
COPY viz ./viz
# The project wheel plus every dependency as a wheel (all ship manylinux
# wheels for CPython 3.12, so nothing is compiled here either).
RUN pip wheel --wheel-dir /wheels .

FROM ${PYTHON_IMAGE} AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    ZENOH_RUNTIME="(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), rx: (handover: app), net: (handover: app))"
# Install from the builder's wheels without copying them into a layer.
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels swarm \
 && groupadd --gid 10001 swarm \
 && useradd --uid 10001 --gid 10001 --create-home --shell /usr/sbin/nologin swarm \
 && mkdir -p /runs \
 && chown swarm:swarm /runs
USER 10001:10001
WORKDIR /home/swarm
VOLUME ["/runs"]
EXPOSE 7447
ENTRYPOINT ["swarm"]
CMD ["--help"]
