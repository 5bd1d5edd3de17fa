# syntax=docker/dockerfile:1.7
# The Ray image of the distributed re-index (deploy/k8s/addons/kuberay): head, workers and submitter of
# the RayJob run it. It starts from Ray's own image, which has what KubeRay's pods expect (the `ray`
# CLI with its dashboard for job submission, bash and wget for the probes), and adds this package
# with the CPU torch. Build from the repository root:
#   docker build -f deploy/docker/reindex-ray.Dockerfile -t roboeye/reindex-ray:0.1.0 .

ARG RAY_IMAGE=rayproject/ray:2.40.0-py311-cpu

FROM ${RAY_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# torch first, from the CPU index: an unpinned torch from the default index pulls CUDA.
RUN pip install --user "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"
WORKDIR /tmp/src
COPY --chown=1000:100 pyproject.toml setup.py MANIFEST.in README.md ./
COPY --chown=1000:100 proto/ proto/
COPY --chown=1000:100 roboeye/ roboeye/
COPY --chown=1000:100 roboeye_cli/ roboeye_cli/
COPY --chown=1000:100 services/ services/
COPY --chown=1000:100 indexer/ indexer/
# `pip install .` generates the gRPC stubs (setup.py's build hook); none come from the build context.
RUN pip install --user .[ray]
# The text reader as in the services' images: rapidocr with --no-deps, its imports from the `text` extra.
RUN pip install --user .[text] && pip install --user --no-deps rapidocr==3.10.0

FROM ${RAY_IMAGE}
COPY --from=build /home/ray/.local /home/ray/.local
ENV PATH=/home/ray/.local/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
USER 1000:100
WORKDIR /tmp
