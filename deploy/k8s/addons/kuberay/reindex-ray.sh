#!/bin/bash
# The RayJob's entrypoint (runs on the Ray head as the job's driver; RAY_ADDRESS is set, so
# `index build --ray` with no address joins this cluster). The steps and flags are the base CronJob's
# (deploy/k8s/base/reindex.yaml), with the build's decoding, embedding and feature extraction spread
# over the workers' actors; the values come from the roboeye-reindex ConfigMap.
set -euo pipefail
roboeye bundle clean /catalog
roboeye --log-level=INFO index build --catalog="${CATALOG_CSV}" --out=/catalog --stage --embedder="${EMBEDDER}" --scorer="${SCORER}" --pool-size="${POOL_SIZE}" --fusion-weight="${FUSION_WEIGHT}" --ray --ray-actors="${RAY_ACTORS}"
roboeye --log-level=INFO gate train --bundle=/catalog/STAGED --stage --queries="${QUERIES_CSV}" --max-queries="${MAX_QUERIES}"
roboeye bundle promote /catalog --keep="${KEEP_VERSIONS}"
