# a2pm service image: installs exactly as README.md does, then runs `a2pm serve`.
# The same image is every node of a Ray cluster (Ray 2.61.0 is in requirements.lock): KubeRay
# runs `ray start` in it (deploy/rayservice.yaml), `serve run deploy/serve.yaml` deploys on it.
#   CPU (default):  docker build -t a2pm . && docker run -p 8000:8000 a2pm
#                   (python:3.11-slim: a python.org CPython 3.11 on Debian 12; libglib2.0-0 from apt)
#   CUDA base:      docker build --build-arg BASE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu22.04 -t a2pm:cuda .
#                   docker run --gpus all -p 8000:8000 a2pm:cuda   (workers use the GPU: A2PM_DEVICE=auto)
#                   (Ubuntu 22.04's python3.11, a 3.11.0, and python3.11-venv from apt; the lock
#                   installs on 3.11.0: tests/a2pm/test_lock.py)
#   No registry, no Docker engine (buildah, Debian 12 made by mmdebstrap, python3.11 3.11.2):
#                   scripts/build-image.sh [TAG]   (BASE=... for another base; how to run it: its header)
# Settings come from A2PM_* variables (service/settings.py), e.g. -e A2PM_WORKERS=4 -e A2PM_API_KEY=...
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 A2PM_CACHE_DIR=/cache A2PM_ONNX_DIR=/app/onnx \
    PATH=/app/.venv/bin:$PATH
# The building machine's pip settings (index, find-links, constraints, certificate, ...): build
# arguments, so install.sh's pip sees them as environment variables while the image is built and
# the image keeps none (no ENV, no pip.conf). They are written in the build history unless it is
# omitted (`buildah bud --omit-history`, as scripts/build-image.sh does): pass no secret this way.
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ARG PIP_FIND_LINKS
ARG PIP_NO_INDEX
ARG PIP_TRUSTED_HOST
ARG PIP_CERT
ARG PIP_CONSTRAINT
ARG PIP_DEFAULT_TIMEOUT
ARG PIP_RETRIES
ARG PIP_PROXY
# what the base lacks, from its distribution: a CUDA base has no Python 3.11 (Ubuntu 22.04's
# python3.11 and python3.11-venv), python:3.11-slim no libglib2.0-0; a base that has all of it
# (the one scripts/build-image.sh makes) runs no apt at all
RUN need=""; \
    { command -v python3.11 >/dev/null && python3.11 -c 'import ensurepip, venv'; } 2>/dev/null \
        || need="python3.11 python3.11-venv"; \
    ldconfig -p | grep -q 'libglib-2\.0\.so\.0' || need="$need libglib2.0-0"; \
    [ -e /etc/ssl/certs/ca-certificates.crt ] || need="$need ca-certificates"; \
    if [ -n "$need" ]; then \
        apt-get update && apt-get install -y --no-install-recommends $need \
        && rm -rf /var/lib/apt/lists/*; fi

WORKDIR /app
# only what the install needs (never a local .venv)
COPY pyproject.toml requirements.lock README.md ./
COPY scripts scripts
COPY a2pm a2pm
COPY service service
COPY clients clients
# no pip cache in the image (the wheels, torch's among them, are GBs)
RUN PIP_NO_CACHE_DIR=1 PYTHON=python3.11 bash scripts/install.sh
# MobileSAM's ONNX graphs (the CPU preset's runtime), exported from the installed weights
RUN .venv/bin/python -m a2pm.segmentation.onnx_runtime
COPY deploy deploy

VOLUME /cache
# 8000: the API (embedded or Serve's proxy); Ray nodes also use 6379 (GCS), 8265 (dashboard)
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s \
    CMD .venv/bin/python -c "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"
CMD [".venv/bin/a2pm", "serve", "--host", "0.0.0.0", "--port", "8000"]
