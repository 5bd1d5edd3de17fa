# syntax=docker/dockerfile:1.7
# The embed-gate (Identifier) service on CPU nodes: CPU-only torch, no CUDA libraries.
# Build from the repository root:
#   docker build -f deploy/docker/embed-gate.Dockerfile -t roboeye/embed-gate:0.1.0 .
# The catalog (publish root) and any model checkpoints are mounted, never baked in:
#   /catalog  the publish root the service watches (CURRENT + version directories)
#   /models   deep-backend checkpoints named by the bundle's backend options (read-only)

ARG PYTHON_IMAGE=python:3.11.13-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, from the CPU index: an unpinned torch from the default index pulls CUDA.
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
# psycopg (the postgres extra): the deployment's shared feedback store (deploy/k8s/base/feedback-db.yaml).
RUN pip install .[text,postgres] \
 && pip install --no-deps rapidocr==3.10.0 \
 && pip uninstall -y setuptools \
 && find /opt/venv -name '__pycache__' -prune -exec rm -rf {} +

FROM ${PYTHON_IMAGE}
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    GRPC_PORT=50051 METRICS_PORT=9100
# faiss-cpu and torch use OpenMP at run time; nothing else is installed, and no compiler.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 roboeye \
 && useradd --system --uid 10001 --gid roboeye --no-create-home --shell /usr/sbin/nologin roboeye \
 && mkdir -p /catalog /models && chown roboeye:roboeye /catalog /models
COPY --from=build /opt/venv /opt/venv
USER 10001:10001
WORKDIR /tmp
VOLUME ["/catalog", "/models"]
EXPOSE 50051 9100
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
  CMD ["python", "-m", "services.common.healthcheck", "--port", "50051", "--service", "roboeye.v1.Identifier"]
ENTRYPOINT ["roboeye", "serve", "embed-gate"]
CMD ["--bundle", "/catalog", "--host", "0.0.0.0", "--port", "50051", "--metrics-port", "9100", \
     "--reranker", "reranker:50052", "--watch-seconds", "30", "--drain-seconds", "5", "--grace-seconds", "10"]
