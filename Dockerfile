# a2pm service image: installs exactly as README.md does, then runs `a2pm serve`.
# The same image is every node of a Ray cluster (Ray 2.61.0 is in requirements.lock): KubeRay
# runs `ray start` in it (deploy/rayservice.yaml), `serve run deploy/serve.yaml` deploys on it.
#   CPU (default):  docker build -t a2pm . && docker run -p 8000:8000 a2pm
#   CUDA base:      docker build --build-arg BASE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu22.04 -t a2pm:cuda .
#                   docker run --gpus all -p 8000:8000 a2pm:cuda   (workers use the GPU: A2PM_DEVICE=auto)
# Settings come from A2PM_* variables (service/settings.py), e.g. -e A2PM_WORKERS=4 -e A2PM_API_KEY=...
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 A2PM_CACHE_DIR=/cache A2PM_ONNX_DIR=/app/onnx \
    PATH=/app/.venv/bin:$PATH
# a CUDA base has no Python 3.11: take it from the distribution (python:3.11-slim has it already)
RUN if ! command -v python3.11 >/dev/null; then \
        apt-get update && apt-get install -y --no-install-recommends python3.11 python3.11-venv \
        && rm -rf /var/lib/apt/lists/*; fi \
    && apt-get update && apt-get install -y --no-install-recommends libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# only what the install needs (never a local .venv)
COPY pyproject.toml requirements.lock README.md ./
COPY scripts scripts
COPY a2pm a2pm
COPY service service
COPY clients clients
RUN PYTHON=python3.11 bash scripts/install.sh
# MobileSAM's ONNX graphs (the CPU preset's runtime), exported from the installed weights
RUN .venv/bin/python -m a2pm.segmentation.onnx_runtime
COPY deploy deploy

VOLUME /cache
# 8000: the API (embedded or Serve's proxy); Ray nodes also use 6379 (GCS), 8265 (dashboard)
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s \
    CMD .venv/bin/python -c "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"
CMD [".venv/bin/a2pm", "serve", "--host", "0.0.0.0", "--port", "8000"]
