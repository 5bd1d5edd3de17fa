# syntax=docker/dockerfile:1.7
# The geometric re-ranker (Reranker) service for the GPU pool: CUDA build of torch.
# Build from the repository root:
#   docker build -f deploy/docker/reranker.Dockerfile -t roboeye/reranker:0.1.0 .
# The CUDA base image brings the CUDA runtime and cuDNN; the node's NVIDIA driver is injected at run
# time by the NVIDIA container toolkit (Kubernetes: the NVIDIA device plugin, `nvidia.com/gpu`).
# The project needs Python 3.11 (pyproject: <3.12), which the Ubuntu CUDA images do not ship, so the
# Python 3.11 of the official slim image (built on Debian 12, glibc 2.36) is copied onto the Ubuntu
# 24.04 CUDA runtime (glibc 2.39, so binaries built against the older glibc run), with the shared
# libraries its standard modules link against.
# Mounted, never baked in:
#   /catalog  the publish root the service watches
#   /models   VGGT / matcher checkpoints named by the bundle's scorer options (read-only)

ARG PYTHON_IMAGE=python:3.11.13-slim-bookworm
ARG CUDA_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04

FROM ${PYTHON_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cu128
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# The interpreter is copied to /opt/python so the final stage needs no distribution Python.
RUN cp -a /usr/local /opt/python
ENV PATH=/opt/python/bin:$PATH
RUN /opt/python/bin/python3.11 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"
WORKDIR /src
COPY pyproject.toml setup.py MANIFEST.in README.md ./
COPY proto/ proto/
COPY roboeye/ roboeye/
COPY roboeye_cli/ roboeye_cli/
COPY services/ services/
COPY indexer/ indexer/
# `pip install .` generates the gRPC stubs (setup.py's build hook runs grpcio-tools in pip's isolated
# build environment); none come from the build context (the .dockerignore drops roboeye/v1).
# The text reader: rapidocr with --no-deps (it declares opencv-python-headless, which must not sit beside
# the contrib build), the packages it really imports from the `text` extra.
RUN pip install .[text] \
 && pip install --no-deps rapidocr==3.10.0 \
 && pip uninstall -y setuptools \
 && find /opt/venv /opt/python -name '__pycache__' -prune -exec rm -rf {} +

FROM ${CUDA_IMAGE}
ENV PATH=/opt/venv/bin:/opt/python/bin:$PATH LD_LIBRARY_PATH=/opt/python/lib \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    NVIDIA_VISIBLE_DEVICES=all NVIDIA_DRIVER_CAPABILITIES=compute,utility
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates libgomp1 libssl3t64 libffi8 libexpat1 \
      libsqlite3-0 zlib1g libbz2-1.0 liblzma5 libuuid1 libncursesw6 libreadline8t64 \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 roboeye \
 && useradd --system --uid 10001 --gid roboeye --no-create-home --shell /usr/sbin/nologin roboeye \
 && mkdir -p /catalog /models && chown roboeye:roboeye /catalog /models
COPY --from=build /opt/python /opt/python
COPY --from=build /opt/venv /opt/venv
USER 10001:10001
WORKDIR /tmp
VOLUME ["/catalog", "/models"]
EXPOSE 50052 9100
HEALTHCHECK --interval=10s --timeout=3s --start-period=180s --retries=3 \
  CMD ["python", "-m", "services.common.healthcheck", "--port", "50052", "--service", "roboeye.v1.Reranker"]
ENTRYPOINT ["roboeye", "serve", "rerank"]
CMD ["--bundle", "/catalog", "--host", "0.0.0.0", "--port", "50052", "--metrics-port", "9100", \
     "--watch-seconds", "30", "--drain-seconds", "5", "--grace-seconds", "10"]
