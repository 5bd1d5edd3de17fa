"""``roboeye index build --ray [ADDRESS]``: decode, embed and extract re-ranking features on Ray Data.

The driver reads the catalog, fits the embedder (the fit sees every reference, as in
the single-process build) and passes the fitted embedder to the actors as the files
``GlobalEmbedder.save`` writes into a bundle, so the actors run exactly what a
service will load. The catalog rows become a Ray dataset; ``map_batches`` actors,
each holding the fitted embedder and the scorer, decode, embed and precompute
features; the driver puts the rows back in catalog order and writes the same bundle
as ``build_bundle`` does. Workers must see the catalog's image paths (a shared
volume on a cluster). Needs ``pip install 'roboeye[ray]'``.
"""

from __future__ import annotations

import io
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from indexer.build import CatalogImages, EmbedStep, decode_catalog_image, embed_references
from roboeye.backends import (
    GeometricScorer,
    GlobalEmbedder,
    TextReader,
    embedder_class,
    reader_class,
    scorer_class,
)

_REPO = Path(__file__).resolve().parents[1]  # put first on local workers' path: this checkout's code


@dataclass(frozen=True)
class RaySettings:
    address: str | None = None  # None: start a local Ray on this machine (and stop it after)
    actors: int = 2  # map_batches actors, one CPU and one thread each
    batch_size: int = 16  # images per batch

    def __post_init__(self) -> None:
        if self.actors < 1 or self.batch_size < 1:
            raise ValueError(
                f"--ray-actors and --ray-batch-size must be >= 1, got {self.actors}, {self.batch_size}"
            )

    def describe(self) -> str:
        return f"ray ({self.address or 'local'}, {self.actors} actors)"


def _import_ray() -> Any:
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError:
        raise ValueError("--ray needs Ray Data: pip install 'roboeye[ray]'") from None
    return ray


def _pack_features(features: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **features)
    return buffer.getvalue()


def _unpack_features(blob: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(blob)) as packed:
        return {key: packed[key] for key in packed.files}


class _EmbedActor:
    """A map_batches actor holding the fitted embedder (rebuilt from its saved files), the scorer and
    the text reader, if any."""

    def __init__(
        self, embedder_spec: dict[str, Any], scorer_spec: dict[str, Any], reader_spec: dict[str, Any] | None
    ) -> None:
        import cv2
        import faiss
        import torch

        # One actor per CPU: a thread pool in each would only fight the other actors.
        torch.set_num_threads(1)
        cv2.setNumThreads(1)
        faiss.omp_set_num_threads(1)
        with tempfile.TemporaryDirectory(prefix="roboeye-embedder-") as folder:
            for name, blob in embedder_spec["files"].items():
                (Path(folder) / name).write_bytes(blob)
            cls = embedder_class(embedder_spec["backend"])
            self.embedder = cls.load(Path(folder), embedder_spec["config"])
        self.scorer = scorer_class(scorer_spec["backend"]).from_config(scorer_spec["config"])
        self.reader = None
        if reader_spec is not None:
            self.reader = reader_class(reader_spec["backend"]).from_config(reader_spec["config"])

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        images = [
            decode_catalog_image(Path(path).read_bytes(), f"catalog row {row} ({Path(path).name})")
            for row, path in zip(batch["row"].tolist(), batch["path"].tolist(), strict=True)
        ]
        vectors, features = embed_references(images, self.embedder, self.scorer, self.reader)
        packed = np.empty(len(features), dtype=object)
        packed[:] = [_pack_features(f) for f in features]
        return {"row": batch["row"], "vector": vectors, "features": packed}


def _embedder_spec(embedder: GlobalEmbedder) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="roboeye-embedder-") as folder:
        names = embedder.save(Path(folder))
        files = {name: (Path(folder) / name).read_bytes() for name in names}
    return {"backend": embedder.backend_id, "config": embedder.config(), "files": files}


def embed_on_ray(
    catalog: CatalogImages,
    embedder: GlobalEmbedder,
    scorer: GeometricScorer,
    reader: TextReader | None,
    settings: RaySettings,
) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """(R, D) vectors and per-reference features (read lines included) of the catalog rows, computed
    by Ray actors."""
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        local = {"runtime_env": {"env_vars": {"PYTHONPATH": str(_REPO)}}} if settings.address is None else {}
        ray.init(address=settings.address, include_dashboard=False, log_to_driver=False, **local)
    try:
        rows = [{"row": i, "path": str(p)} for i, p in enumerate(catalog.paths)]
        dataset = ray.data.from_items(rows).map_batches(
            _EmbedActor,
            fn_constructor_args=(
                _embedder_spec(embedder),
                {"backend": scorer.backend_id, "config": scorer.config()},
                None if reader is None else {"backend": reader.backend_id, "config": reader.config()},
            ),
            batch_size=settings.batch_size,
            batch_format="numpy",
            concurrency=settings.actors,
            num_cpus=1,
        )
        order, vectors, features = [], [], []
        for batch in dataset.iter_batches(batch_size=None, batch_format="numpy"):
            order.append(batch["row"])
            vectors.append(batch["vector"])
            features += [_unpack_features(b) for b in batch["features"]]
    finally:
        if started_here:
            ray.shutdown()
    rows_done = np.concatenate(order) if order else np.zeros(0, np.int64)
    if sorted(rows_done.tolist()) != list(range(len(catalog.paths))):
        raise RuntimeError(f"Ray returned {len(rows_done)} rows for a catalog of {len(catalog.paths)}")
    position = np.argsort(rows_done)
    stacked = (
        np.concatenate(vectors).astype(np.float32) if vectors else np.zeros((0, embedder.dim), np.float32)
    )
    return stacked[position], [features[i] for i in position]


def ray_embed_step(settings: RaySettings) -> EmbedStep:
    """The ``build_bundle(embed_step=...)`` that runs on Ray with ``settings``."""
    _import_ray()  # fail before reading the catalog when Ray is missing

    def step(
        catalog: CatalogImages, embedder: GlobalEmbedder, scorer: GeometricScorer, reader: TextReader | None
    ) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
        return embed_on_ray(catalog, embedder, scorer, reader, settings)

    return step
