# Tuning both services read as $(VARIABLE)s in their args. --drain-seconds and --grace-seconds are not
# here: they are written next to the preStop hook and terminationGracePeriodSeconds they must agree with.
apiVersion: v1
kind: ConfigMap
metadata:
  name: roboeye-serving
data:
  WATCH_SECONDS: "30"          # poll /catalog/CURRENT this often; a new version is loaded, checked, swapped
  # No EG_/RR_MAX_BATCH: each service batches by its backend (services/common/batching.for_backend):
  # 8 for an embedder that gains from batches (BEiT-3), 1 for the VLAD embedder and the SIFT re-ranker,
  # which lost throughput to batching (bench: python -m bench.run --only batching).
  EG_MAX_DELAY_MS: "2"
  EG_MAX_QUEUE: "64"
  EG_MAX_CONCURRENT_RPCS: "64"
  EG_DEADLINE_SECONDS: "2"     # deadline of Identify calls that carry none
  RR_MAX_DELAY_MS: "5"
  RR_MAX_QUEUE: "64"
  RR_MAX_CONCURRENT_RPCS: "64"
---
# What the re-index CronJob builds: the catalog and training queries CSVs on the source volume, and the
# backends (cnn_vlad's weights ship in the image, inside its efficientnet-lite0 wheel; rootsift_vlad and
# sift_ransac need none; beit3 and vggt read /models checkpoints).
apiVersion: v1
kind: ConfigMap
metadata:
  name: roboeye-reindex
data:
  CATALOG_CSV: /source/catalog.csv        # item_id,image (paths relative to the CSV)
  QUERIES_CSV: /source/queries_train.csv  # query_id,item_id,image: labelled queries for the gate
  MAX_QUERIES: "2000"
  EMBEDDER: cnn_vlad
  SCORER: sift_ransac
  POOL_SIZE: "16"
  FUSION_WEIGHT: "0.5"
  KEEP_VERSIONS: "5"                      # published versions kept on the volume (CURRENT always kept)
