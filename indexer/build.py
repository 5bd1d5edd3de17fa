"""``roboeye index build``: embed a catalog into a new bundle version and publish it."""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import faiss
import numpy as np

from indexer.csv_files import LabelledQuery, read_catalog_csv
from roboeye.backends import GeometricScorer, GlobalEmbedder
from roboeye.bundle import Manifest, publish, staged_version, write_manifest
from roboeye.catalog import INDEX_FILE, build_flat_index, write_reference_files
from roboeye.images import ImageLimits, decode_image
from roboeye.ranking import Fusion

CATALOG_IMAGE_LIMITS = ImageLimits(max_bytes=64 * 1024 * 1024, max_pixels=100_000_000, max_side=16384)


def load_catalog_images(catalog_csv: Path) -> tuple[list[str], list[str], list[bytes], list[np.ndarray]]:
    """Read and decode every reference image; a bad one fails the build naming its row."""
    rows = read_catalog_csv(catalog_csv)
    item_ids, names, blobs, images = [], [], [], []
    for line, row in enumerate(rows, start=2):
        try:
            blob = row.image.read_bytes()
        except OSError as exc:
            raise ValueError(f"{catalog_csv}:{line}: cannot read {row.image}: {exc.strerror}") from None
        images.append(decode_image(blob, CATALOG_IMAGE_LIMITS, f"{catalog_csv}:{line} ({row.image.name})"))
        item_ids.append(row.item_id)
        names.append(os.path.relpath(row.image, catalog_csv.parent))
        blobs.append(blob)
    return item_ids, names, blobs, images


def load_training_photos(queries: Sequence[LabelledQuery]) -> list[tuple[np.ndarray, str]]:
    """Every view of every labelled training query, decoded, as (photo, item id)."""
    photos = []
    for query in queries:
        for i, path in enumerate(query.images):
            try:
                blob = path.read_bytes()
            except OSError as exc:
                raise ValueError(
                    f"training query {query.query_id}: cannot read {path}: {exc.strerror}"
                ) from None
            label = f"training query {query.query_id} view {i + 1} ({path.name})"
            photos.append((decode_image(blob, CATALOG_IMAGE_LIMITS, label), query.item_id))
    return photos


_shared: dict[str, object] = {}  # what forked workers inherit: the fitted backends and the images


def _embed_chunk(bounds: tuple[int, int]) -> np.ndarray:
    return _shared["embedder"].embed(_shared["images"][bounds[0] : bounds[1]])


def _reference_features(index: int) -> dict[str, np.ndarray]:
    return _shared["scorer"].precompute_reference(_shared["images"][index])


def _map(fn: Callable, items: list, workers: int) -> list:
    """``fn`` over ``items`` here, or in ``workers`` forked processes that share the fitted backends."""
    if workers <= 1:
        return [fn(item) for item in items]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        return list(pool.map(fn, items, chunksize=max(1, len(items) // (4 * workers))))


def build_bundle(
    catalog_csv: Path,
    out_root: Path,
    embedder: GlobalEmbedder,
    scorer: GeometricScorer,
    pool_size: int = 16,
    fusion_weight: float = 0.5,
    progress: Callable[[str], None] = print,
    workers: int = 1,
    training_queries: Sequence[LabelledQuery] = (),
) -> Manifest:
    """Fit and run the embedder, precompute re-ranking features, write a bundle version and publish it.

    ``training_queries``: labelled photos the embedder may learn from (recorded in the manifest,
    so that gate training leaves them out). With ``workers`` > 1, embedding and feature
    extraction run in that many forked processes.
    """
    if training_queries and not embedder.learns_from_photos:
        raise ValueError(f"the {embedder.backend_id} embedder does not learn from training queries")
    start = time.perf_counter()
    item_ids, names, blobs, images = load_catalog_images(catalog_csv)
    progress(f"read {len(images)} reference images of {len(set(item_ids))} items")
    training = load_training_photos(training_queries)
    if training:
        progress(f"read {len(training)} photos of {len(training_queries)} training queries")
    embedder.fit(images, item_ids, training)
    progress(f"fitted the {embedder.backend_id} embedder ({time.perf_counter() - start:.1f} s)")
    vectors = np.concatenate([embedder.embed(images[i : i + 64]) for i in range(0, len(images), 64)])
    progress(
        f"embedded {len(vectors)} references to {vectors.shape[1]}-d ({time.perf_counter() - start:.1f} s)"
    )
    features = [scorer.precompute_reference(image) for image in images]
    progress(f"precomputed {scorer.backend_id} reference features ({time.perf_counter() - start:.1f} s)")
    fusion = Fusion("linear", weight=fusion_weight)

    with staged_version(out_root) as (staging, version):
        embedder.save(staging)
        faiss.write_index(build_flat_index(vectors), str(staging / INDEX_FILE))
        write_reference_files(staging, item_ids, names, blobs, features)
        manifest = write_manifest(
            staging,
            version,
            {
                "embedder": {
                    "backend": embedder.backend_id,
                    "config": embedder.config(),
                    "fitted_on_queries": sorted(q.query_id for q in training_queries),
                },
                "scorer": {"backend": scorer.backend_id, "config": scorer.config()},
                "dimension": int(vectors.shape[1]),
                "metric": "inner_product",
                "reference_count": len(item_ids),
                "item_count": len(set(item_ids)),
                "index": {"type": "IndexIDMap2(IndexFlatIP)", "params": {}},
                "rerank": {"pool_size": pool_size, "fusion": fusion.as_dict()},
                "gate": None,
                "source": str(catalog_csv),
            },
        )
    publish(out_root, version)
    progress(f"published {out_root / version} ({time.perf_counter() - start:.1f} s)")
    return Manifest(out_root / version, manifest)
