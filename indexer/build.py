"""``roboeye index build``: embed a catalog into a new bundle version and publish (or stage) it.

The steps, each a function the incremental update (``indexer.incremental``) and
the Ray build (``indexer.ray_build``) share: read and decode the catalog, fit the
embedder, embed and extract re-ranking features (``embed_references``, or Ray
actors), index the vectors with the chosen kind and measure its recall against
exact search (``index_vectors``), write and publish (or stage) the version (``write_version``).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from indexer.csv_files import ItemTexts, LabelledQuery, read_catalog_csv
from roboeye.backends import GeometricScorer, GlobalEmbedder, TextReader
from roboeye.bundle import Backend, Content, Embedder, Fit, Manifest, Rerank, Text, release
from roboeye.bundle import store as bundle_store
from roboeye.catalog import CATALOG_TEXT_FILE, write_reference_files
from roboeye.files import write_atomic
from roboeye.images import ImageLimits, decode_image
from roboeye.index_spec import (
    INDEX_FILES,
    IndexChoice,
    IndexSpec,
    build_index,
    choose_spec,
    recall_against_exact,
    write_index,
)
from roboeye.ranking import Fusion
from roboeye.text import CatalogText, Word, words_of

CATALOG_IMAGE_LIMITS = ImageLimits(max_bytes=64 * 1024 * 1024, max_pixels=100_000_000, max_side=16384)
EMBED_BATCH = 64
# Entries of a reference's extracted features that are not the scorer's: the lines its words were read
# from and what reading them cost. The build takes them out into the catalog's words.
TEXT_LINES, TEXT_SECONDS = "text_lines", "text_seconds"


@dataclass
class CatalogImages:
    """The rows of a catalog CSV: item ids, names (paths relative to the CSV), encoded bytes, and
    the decoded images when asked for."""

    item_ids: list[str]
    names: list[str]
    paths: list[Path]
    blobs: list[bytes]
    images: list[np.ndarray]
    text: ItemTexts = field(default_factory=ItemTexts)  # the items' catalog text columns and brands


def read_catalog(
    catalog_csv: Path, decode: bool = True, skip: Callable[[str, bytes], bool] | None = None
) -> CatalogImages:
    """Read (and decode) every reference image; a bad one fails the build naming its row. ``skip``
    (item id, encoded bytes) leaves a row out; with it, a CSV of no rows reads as an empty catalog."""
    rows = read_catalog_csv(catalog_csv, allow_empty=skip is not None)
    out = CatalogImages([], [], [], [], [])
    for line, row in enumerate(rows, start=2):
        try:
            blob = row.image.read_bytes()
        except OSError as exc:
            raise ValueError(f"{catalog_csv}:{line}: cannot read {row.image}: {exc.strerror}") from None
        if skip is not None and skip(row.item_id, blob):
            continue
        if decode:
            out.images.append(decode_catalog_image(blob, f"{catalog_csv}:{line} ({row.image.name})"))
        out.item_ids.append(row.item_id)
        out.names.append(os.path.relpath(row.image, catalog_csv.parent))
        out.paths.append(row.image)
        out.blobs.append(blob)
        out.text.add(row.item_id, row.text, row.brand, f"{catalog_csv}:{line}")
    return out


def decode_catalog_image(blob: bytes, label: str) -> np.ndarray:
    return decode_image(blob, CATALOG_IMAGE_LIMITS, label)


def load_catalog_images(catalog_csv: Path) -> tuple[list[str], list[str], list[bytes], list[np.ndarray]]:
    """(item ids, names, encoded bytes, decoded images) of every row of a catalog CSV."""
    catalog = read_catalog(catalog_csv)
    return catalog.item_ids, catalog.names, catalog.blobs, catalog.images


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


def embed_references(
    images: Sequence[np.ndarray],
    embedder: GlobalEmbedder,
    scorer: GeometricScorer,
    reader: TextReader | None = None,
) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """(R, D) embeddings and the scorer's per-reference arrays, in this process; with a ``reader``,
    each reference's read lines too (TEXT_LINES, TEXT_SECONDS: see ``take_text_lines``)."""
    features = [scorer.precompute_reference(image) for image in images]
    if reader is not None:
        for image, extracted in zip(images, features, strict=True):
            start = time.perf_counter()
            extracted[TEXT_LINES] = np.array(reader.read(image), dtype=np.str_)
            extracted[TEXT_SECONDS] = np.array([time.perf_counter() - start])
    return embed_images(images, embedder), features


def take_text_lines(features: Sequence[dict[str, np.ndarray]]) -> tuple[list[list[str]], float]:
    """Each reference's read lines ([] where none were read), taken out of its extracted features,
    and what reading them cost in all."""
    lines = [[str(line) for line in f.pop(TEXT_LINES, ())] for f in features]
    return lines, float(sum(f.pop(TEXT_SECONDS, np.zeros(1))[0] for f in features))


def catalog_words(
    item_ids: Sequence[str], lines: Sequence[Sequence[str]], texts: dict[str, list[str]]
) -> dict[str, list[Word]]:
    """Every item's words: those read off its references and those of its catalog text."""
    per_item: dict[str, list[str]] = {item: [] for item in item_ids}
    for item, read in zip(item_ids, lines, strict=True):
        per_item[item].extend(read)
    for item, written in texts.items():
        if item in per_item:
            per_item[item].extend(written)
    return {item: words_of(found) for item, found in per_item.items()}


def printed_items(item_ids: Sequence[str], lines: Sequence[Sequence[str]]) -> set[str]:
    """The items some of whose references showed words (``words_of`` their read lines)."""
    return {item for item, read in zip(item_ids, lines, strict=True) if words_of(read)}


def text_block(
    words: dict[str, list[Word]],
    brands: dict[str, str],
    reader: TextReader | None,
    sources: Sequence[str],
    read_seconds: float,
    printed: set[str],
) -> tuple[CatalogText, Text] | None:
    """The catalog's words (and its items' brands, and which items' references showed words) and
    the manifest's record of them; None when no item has any words."""
    items_with_words = sum(1 for found in words.values() if found)
    if not items_with_words:
        return None
    text = CatalogText(words, brands, printed)
    read_with = None if reader is None else Backend(reader.backend_id, reader.config())
    record = Text(read_with, tuple(sources), items_with_words, round(read_seconds, 3), len(text.brands()))
    return text, record


def write_catalog_text(directory: Path, text: CatalogText) -> None:
    write_atomic(directory / CATALOG_TEXT_FILE, json.dumps(text.as_json()).encode())


def embed_images(images: Sequence[np.ndarray], embedder: GlobalEmbedder) -> np.ndarray:
    """(N, D) embeddings of ``images``, EMBED_BATCH at a time."""
    vectors = [embedder.embed(images[i : i + EMBED_BATCH]) for i in range(0, len(images), EMBED_BATCH)]
    return np.concatenate(vectors) if vectors else np.zeros((0, embedder.dim), np.float32)


# What embeds a decoded catalog: (catalog, fitted embedder, scorer, reader) -> (vectors, features).
EmbedStep = Callable[
    [CatalogImages, GlobalEmbedder, GeometricScorer, TextReader | None], tuple[np.ndarray, list[dict]]
]


def embed_locally(
    catalog: CatalogImages, embedder: GlobalEmbedder, scorer: GeometricScorer, reader: TextReader | None
) -> tuple[np.ndarray, list[dict]]:
    return embed_references(catalog.images, embedder, scorer, reader)


@dataclass(frozen=True)
class IndexSettings:
    """Which index to build and how good it must be."""

    kind: IndexChoice = "auto"  # auto: exact below AUTO_EXACT_BELOW references, else ivfpq
    min_recall: float = 0.95  # refuse an index whose recall@recall_k against exact search is lower
    recall_k: int = 16
    recall_sample: int = 500  # references used as queries for the recall measurement
    params: tuple[tuple[str, int], ...] = ()  # overrides of the kind's sized parameters

    def __post_init__(self) -> None:
        if self.kind != "auto":
            IndexSpec(self.kind)  # names the known kinds
        if not 0.0 <= self.min_recall <= 1.0:
            raise ValueError(f"the recall floor must be in [0, 1], got {self.min_recall}")


def checked_recall(index: faiss.Index, spec: IndexSpec, k: int, sample: int, floor: float) -> float:
    """Recall@k against exact search on ``sample`` references (1 for exact); ValueError below ``floor``."""
    recall = 1.0 if spec.kind == "exact" else recall_against_exact(index, k, sample)
    if recall < floor:
        raise ValueError(
            f"the {spec.kind} index ({spec.factory}, {spec.params()}) of {index.ntotal} references has "
            f"recall@{k} {recall:.4f} against exact search on {sample} sampled references, below the "
            f"floor {floor}: raise nprobe/k_factor (ivfpq) or ef_search (hnsw), rebuild, or use --index exact"
        )
    return recall


def index_vectors(
    vectors: np.ndarray, settings: IndexSettings, spec: IndexSpec | None = None
) -> tuple[faiss.Index, IndexSpec]:
    """Build the index (``spec``, or one chosen by ``settings``), measure its recall against exact
    search on sampled references, and refuse it below the floor; the spec carries the figures."""
    spec = spec or choose_spec(settings.kind, len(vectors), vectors.shape[1], **dict(settings.params))
    start = time.perf_counter()
    index = build_index(spec, vectors)
    seconds = time.perf_counter() - start
    sample = min(settings.recall_sample, len(vectors))
    recall = checked_recall(index, spec, settings.recall_k, sample, settings.min_recall)
    figures = {
        "recall": {"k": settings.recall_k, "value": round(recall, 5), "sample": sample},
        "min_recall": settings.min_recall,
        "build_seconds": round(seconds, 3),
    }
    return index, spec.with_figures(**figures)


def manifest_content(
    embedder: GlobalEmbedder,
    scorer: GeometricScorer,
    item_ids: Sequence[str],
    spec: IndexSpec,
    fitted_on_queries: Sequence[str] = (),
    pool_size: int = 16,
    fusion_weight: float = 0.5,
    **extra: Any,
) -> Content:
    """The manifest of a freshly built catalog: fitted on itself, not yet calibrated (no gate)."""
    items = len(set(item_ids))
    return Content(
        embedder=Embedder(embedder.backend_id, embedder.config(), tuple(sorted(fitted_on_queries))),
        scorer=Backend(scorer.backend_id, scorer.config()),
        dimension=int(embedder.dim),
        reference_count=len(item_ids),
        item_count=items,
        index=spec.as_manifest(),
        rerank=Rerank(pool_size, Fusion("linear", weight=fusion_weight).as_dict()),
        fit=Fit(len(item_ids), items),
        **extra,
    )


def write_version(
    out_root: Path,
    index: faiss.Index,
    content: Content,
    write_files: Callable[[Path], None],
    shared: Manifest | None = None,
    replaced: frozenset[str] = frozenset(),
    version: str | None = None,
    staged: bool = False,
) -> Manifest:
    """Write a version (``write_files`` writes the catalog's own files; the files of ``shared`` but
    the ``replaced`` ones are hard-linked with their recorded checksums), add the index and the
    manifest, then publish it, or with ``staged`` stage it for ``roboeye bundle promote``."""

    def write_all(staging: Path) -> None:
        write_files(staging)
        write_index(index, staging)

    manifest = bundle_store.write_version(
        out_root, content, write_all, shared, replaced | INDEX_FILES, version
    )
    release(manifest, staged)
    return manifest


def build_bundle(
    catalog_csv: Path,
    out_root: Path,
    embedder: GlobalEmbedder,
    scorer: GeometricScorer,
    pool_size: int = 16,
    fusion_weight: float = 0.5,
    progress: Callable[[str], None] = print,
    training_queries: Sequence[LabelledQuery] = (),
    index: IndexSettings = IndexSettings(),
    embed_step: EmbedStep = embed_locally,
    engine: str = "local",
    staged: bool = False,
    reader: TextReader | None = None,
    item_texts: ItemTexts | None = None,
    read_references: bool = True,
) -> Manifest:
    """Fit and run the embedder, precompute re-ranking features, index, write a bundle version and
    publish it (``staged``: stage it, for gate training to calibrate before ``promote``).

    ``training_queries``: labelled photos the embedder may learn from (recorded in the manifest,
    so that gate training leaves them out). ``embed_step`` runs the embedding and feature
    extraction (``indexer.ray_build`` passes one that runs them on Ray; ``engine`` names it).
    ``reader`` reads each reference's words in the same step (not with ``read_references`` False:
    the catalog's text alone, the reader recorded for the queries); ``item_texts`` (texts and
    brands) add to the catalog CSV's own text columns. The items' words go into ``catalog_text.json``.
    """
    if training_queries and not embedder.learns_from_photos:
        raise ValueError(f"the {embedder.backend_id} embedder does not learn from training queries")
    bundle_store.check_publish_root(out_root)  # these before any image is read
    if pool_size < 1:
        raise ValueError(f"the pool size (K) must be at least 1, got {pool_size}")
    Fusion("linear", weight=fusion_weight)  # refuses a weight outside [0, 1]
    start = time.perf_counter()
    catalog = read_catalog(catalog_csv)
    progress(f"read {len(catalog.images)} reference images of {len(set(catalog.item_ids))} items")
    training = load_training_photos(training_queries)
    if training:
        progress(f"read {len(training)} photos of {len(training_queries)} training queries")
    embedder.fit(catalog.images, catalog.item_ids, training)
    progress(f"fitted the {embedder.backend_id} embedder ({time.perf_counter() - start:.1f} s)")
    vectors, features = embed_step(catalog, embedder, scorer, reader if read_references else None)
    lines, read_seconds = take_text_lines(features)
    reading = reader is not None and read_references
    read = f", read {reader.backend_id} words ({read_seconds:.1f} s)" if reading else ""
    progress(
        f"embedded {len(vectors)} references to {vectors.shape[1]}-d and precomputed "
        f"{scorer.backend_id} features{read} on {engine} ({time.perf_counter() - start:.1f} s)"
    )
    own = catalog.text
    if item_texts:
        own.join(item_texts, "--item-text")
    sources = (["references"] if reading else []) + (["catalog"] if own else [])
    words = catalog_words(catalog.item_ids, lines, own.texts)
    printed = printed_items(catalog.item_ids, lines)
    text = text_block(words, own.brands, reader, sources, read_seconds, printed)
    if text is not None:
        record, items = text[1], len(set(catalog.item_ids))
        progress(f"{record.items_with_words} of {items} items have words, {record.items_with_brand} a brand")
    faiss_index, spec = index_vectors(vectors, index)
    recall = spec.extra["recall"]
    progress(f"indexed with {spec.kind} ({spec.factory}): recall@{recall['k']} {recall['value']:.4f}")
    content = manifest_content(
        embedder,
        scorer,
        catalog.item_ids,
        spec,
        [q.query_id for q in training_queries],
        pool_size,
        fusion_weight,
        source=str(catalog_csv),
        built_with=engine,
        text=None if text is None else text[1],
    )

    def write_files(staging: Path) -> None:
        embedder.save(staging)
        write_reference_files(staging, catalog.item_ids, catalog.names, catalog.blobs, features)
        if text is not None:
            write_catalog_text(staging, text[0])

    manifest = write_version(out_root, faiss_index, content, write_files, staged=staged)
    done = "staged" if staged else "published"
    progress(f"{done} {manifest.directory} ({time.perf_counter() - start:.1f} s)")
    return manifest
