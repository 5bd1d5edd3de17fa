"""One catalog build + gate training, run by test_rebuild_reproducible in this process and in another
one on another CPU path (python rebuild_helpers.py ROOT CATALOG TRAIN CALIBRATION)."""

from __future__ import annotations

import sys
from pathlib import Path

# The default backends, small: cnn_vlad with learned whitening of both parts (a 96 px CNN input, 32 VLAD
# words, SIFT at COIL's own 128 px). The build runs the CNN (torch), k-means and PCA (FAISS) and the
# eigen-decompositions of the whitening (numpy); gate training trains the gate (torch).
SIFT = {"long_side": 128}
EMBEDDER_OPTIONS = {
    "cnn": {"img_size": 96, "min_training_photos": 8},
    "vlad": {"codebook_size": 32, "min_training_photos": 8, "sift": SIFT},
}


def build(root: Path, catalog: Path, train: Path, calibration: Path) -> None:
    """The embedder learns from ``train``'s photos, the gate from ``calibration``'s."""
    from indexer.build import build_bundle
    from indexer.csv_files import read_queries_csv
    from indexer.gate_train import train_and_publish
    from roboeye.backends import SiftRansacScorer, embedder_class
    from roboeye.backends.sift_features import SiftSettings
    from roboeye.backends.sift_ransac import SiftRansacConfig
    from roboeye.gate import GateTrainingConfig

    quiet = {"progress": lambda _: None}
    embedder = embedder_class("cnn_vlad").from_options(EMBEDDER_OPTIONS)
    scorer = SiftRansacScorer(SiftRansacConfig(sift=SiftSettings(**SIFT)))
    build_bundle(
        catalog, root, embedder, scorer, pool_size=8, training_queries=read_queries_csv(train), **quiet
    )
    # 24 queries cannot teach a gate by the product's rules; a learned one is what is compared
    config = GateTrainingConfig(max_teachable_recall=1.01, min_changed_queries=0, cross_fit_folds=0)
    train_and_publish(root, read_queries_csv(calibration), config, **quiet)


if __name__ == "__main__":
    sys.path[:0] = [str(Path(__file__).resolve().parents[1])]
    from numerics import use_threads

    use_threads(1)  # ROBOEYE_TEST_THREADS names the count
    build(*(Path(arg) for arg in sys.argv[1:5]))
