# syntax=docker/dockerfile:1
# The sqpd prediction service: HTTP on 8000, Zenoh on 7447 (peer mode by default; the compose file
# switches it to client mode against an eclipse/zenoh router). CPU-only torch.
#
#   docker build -t sqpd .
#   docker run --rm -e SQPD_AUTH_TOKEN=<a long random secret> -p 8000:8000 -p 7447:7447 sqpd
#
# The CMD binds all interfaces, so the service refuses to start without SQPD_AUTH_TOKEN (one
# line on stderr, exit 2); run with --insecure only on an isolated network. The base image is
# pinned by tag; to pin it by digest, pass --build-arg
# PYTHON_IMAGE=python:3.11-slim-bookworm@sha256:<digest> (docker buildx imagetools inspect
# python:3.11-slim-bookworm shows it; not done here: built offline).
#
# Settings are SQPD_* environment variables (service/settings.py); list settings take JSON, e.g.
# SQPD_ZENOH_CONNECT='["tcp/router:7447"]'. Command-line flags in CMD win over the environment,
# so CMD sets only what the container itself needs (bind addresses and ports).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------------------- build stage
FROM ${PYTHON_IMAGE} AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# torch first, from the CPU wheel index, in its own layer (about 200 MB, changes rarely).
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# The project: src/sqpd holds relative symlinks to models/, client/ and service/, so all four
# folders are copied; a non-editable install resolves them and bundles models/weights.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY src ./src
COPY client ./client
COPY models ./models
COPY service ./service
# DL3013 ("pin versions in pip") is ignored on purpose: this installs the local project by
# path; torch is pinned above and the other dependencies follow pyproject.toml's ranges.
# hadolint ignore=DL3013
RUN pip install --no-cache-dir ".[service]"

# The numba kernels (repulsion, measurement) compile once, here: warming the bundled models
# fills the cache, which the runtime user reads (it cannot write site-packages).
ENV NUMBA_CACHE_DIR=/opt/venv/numba-cache
RUN python -c "from sqpd.service.core import ModelCore; ModelCore.load(None).warm_up()"

# -------------------------------------------------------------------------- runtime stage
FROM ${PYTHON_IMAGE} AS runtime

LABEL org.opencontainers.image.title="sqpd" \
      org.opencontainers.image.description="Pushing-dynamics prediction service (FastAPI + Zenoh)" \
      org.opencontainers.image.licenses="Apache-2.0"

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    SQPD_TORCH_THREADS=1 \
    NUMBA_CACHE_DIR=/opt/venv/numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib

RUN groupadd --system --gid 10001 sqpd \
    && useradd --system --uid 10001 --gid sqpd --home-dir /home/sqpd --create-home \
       --shell /usr/sbin/nologin sqpd

COPY --from=build /opt/venv /opt/venv

USER 10001:10001
WORKDIR /home/sqpd

# 8000: HTTP (FastAPI). 7447: Zenoh (peer-mode listen endpoint).
EXPOSE 8000 7447

# Ready = models loaded and warm (/readyz answers 503 before). No curl in the slim image.
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]

CMD ["sqpd", "serve", "--host", "0.0.0.0", "--port", "8000", "--zenoh-listen", "tcp/0.0.0.0:7447", "--log-level", "info"]
