"""The catalog as a service sees it: the FAISS index, the reference table, reference images and features.

Legend: R references (catalog images), I items, D embedding dimension.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import faiss
import numpy as np

from roboeye.answers import MAX_ITEM_ID_CHARS
from roboeye.backends import GlobalEmbedder, ReferenceData, TextReader, embedder_class, reader_class
from roboeye.bundle import Manifest
from roboeye.errors import BundleError, InvalidInputError
from roboeye.images import ImageLimits, decode_image
from roboeye.index_spec import (
    INDEX_FILE,
    IndexSpec,
    RescoredIndex,
    build_index,
    exact_part,
    kind_of,
    read_index,
    search_among,
)
from roboeye.text import CatalogText

REFERENCES_FILE = "references.json"
IMAGES_FILE = "reference_images.bin"
FEATURES_FILE = "reference_features.npz"
CATALOG_TEXT_FILE = "catalog_text.json"  # ``CatalogText.as_json``: every item's words
MAX_CANDIDATE_IDS = 10_000  # a container gallery; the whole catalog is searched with none
SIBLING_CHUNK_ITEMS = 4096  # items whose views are compared at once: bounds the copy of their vectors


def build_flat_index(vectors: np.ndarray) -> faiss.Index:
    """Exact inner-product index whose ids are the reference ids 0..R-1."""
    return build_index(IndexSpec("exact"), vectors)


class CatalogIndex:
    """Search over reference embeddings, globally or restricted to some items with a FAISS id selector.

    Global search goes through ``index`` (exact or approximate, see ``roboeye.index_spec``); a
    container gallery is always scored exactly, over its own references only, on the exact copy
    every index kind keeps (an IVF or graph search would miss references outside its probes).
    """

    def __init__(
        self,
        index: faiss.Index | RescoredIndex,
        item_of_reference: Sequence[str],
        spec: IndexSpec | None = None,
    ) -> None:
        if index.ntotal != len(item_of_reference):
            raise BundleError(
                f"the index holds {index.ntotal} vectors but the reference table "
                f"{len(item_of_reference)} rows"
            )
        self.index = index
        self.spec = spec or IndexSpec("exact")
        self.exact = exact_part(index)  # owned by self.index, which this object keeps alive
        self.item_of_reference = np.asarray(item_of_reference, dtype=object)  # (R,)
        self.references_of_item: dict[str, np.ndarray] = {}
        for ref_id, item in enumerate(item_of_reference):
            self.references_of_item.setdefault(item, []).append(ref_id)
        self.references_of_item = {k: np.asarray(v, np.int64) for k, v in self.references_of_item.items()}
        self.max_references_per_item = max((len(v) for v in self.references_of_item.values()), default=0)

    @cached_property
    def sibling_similarity(self) -> np.ndarray:
        """(R,) float32: each reference's inner product with the nearest other reference of its item,
        how alike the item's own views are. A reference whose item has no other gets the median of
        the others (0 when no item has two): a typical item's. Computed on first use, so only a
        calibrated catalog pays for it (the embed-gate's warm-up answers a query before it serves)."""
        similarity = np.full(len(self.item_of_reference), np.nan, np.float32)
        by_count: dict[int, list[np.ndarray]] = {}
        for refs in self.references_of_item.values():
            by_count.setdefault(len(refs), []).append(refs)
        for count, groups in by_count.items():
            for start in range(0, len(groups) if count > 1 else 0, SIBLING_CHUNK_ITEMS):
                refs = np.stack(groups[start : start + SIBLING_CHUNK_ITEMS])  # (G, count)
                vectors = self.vectors(refs.ravel()).reshape(*refs.shape, -1)
                gram = np.einsum("gid,gjd->gij", vectors, vectors)
                gram[:, np.arange(count), np.arange(count)] = -np.inf
                similarity[refs] = gram.max(axis=2)
        known = ~np.isnan(similarity)
        similarity[~known] = np.median(similarity[known]) if known.any() else 0.0
        return similarity

    @property
    def item_count(self) -> int:
        return len(self.references_of_item)

    def check_candidates(self, item_ids: Sequence[str]) -> None:
        """Refuse a candidate list that is too long, holds over-long ids or ids not in the catalog."""
        if len(item_ids) > MAX_CANDIDATE_IDS:
            raise InvalidInputError(
                f"got {len(item_ids)} candidate item ids, at most {MAX_CANDIDATE_IDS} allowed"
            )
        longest = max((len(i) for i in item_ids), default=0)
        if longest > MAX_ITEM_ID_CHARS:
            raise InvalidInputError(
                f"a candidate item id has {longest} characters, at most {MAX_ITEM_ID_CHARS} allowed"
            )
        unknown = [i for i in dict.fromkeys(item_ids) if i not in self.references_of_item]
        if unknown:
            shown = ", ".join(repr(i) for i in unknown[:5]) + (" ..." if len(unknown) > 5 else "")
            raise InvalidInputError(f"{len(unknown)} candidate item id(s) are not in the catalog: {shown}")

    def references_for(self, item_ids: Sequence[str]) -> np.ndarray:
        unknown = [i for i in dict.fromkeys(item_ids) if i not in self.references_of_item]
        if unknown:
            shown = ", ".join(repr(i) for i in unknown[:5]) + (" ..." if len(unknown) > 5 else "")
            raise InvalidInputError(f"{len(unknown)} candidate item id(s) are not in the catalog: {shown}")
        return np.concatenate([self.references_of_item[i] for i in dict.fromkeys(item_ids)])

    def search(
        self, query: np.ndarray, k: int, candidate_items: Sequence[str] = ()
    ) -> tuple[np.ndarray, np.ndarray]:
        """Top ``k`` references by inner product: scores (k',) float32, reference ids (k',) int64; k' <= k."""
        query = np.ascontiguousarray(query.reshape(1, -1), dtype=np.float32)
        if candidate_items:
            scores, ids = search_among(self.exact, query, k, self.references_for(candidate_items))
        else:
            k = min(k, self.index.ntotal)
            scores, ids = self.index.search(query, k)
        keep = ids[0] >= 0
        return scores[0][keep], ids[0][keep]

    def vectors(self, reference_ids: np.ndarray | None = None) -> np.ndarray:
        """The stored (exact) vectors of ``reference_ids`` (default: all): (R', D) float32."""
        if reference_ids is None:
            reference_ids = np.arange(self.index.ntotal, dtype=np.int64)
        return self.exact.reconstruct_batch(np.asarray(reference_ids, np.int64))

    def rebuilt(self, vectors: np.ndarray) -> CatalogIndex:
        """The same kind of index with the same parameters over other vectors of the same references
        (re-weighted parts): what calibration should publish instead of an exact index."""
        return CatalogIndex(build_index(self.spec, vectors), list(self.item_of_reference), self.spec)


@dataclass
class ReferenceSegment:
    """One pair of packed files: encoded reference images and the scorer's per-reference arrays.

    A full build writes one segment; ``roboeye index add`` adds a segment for the new
    references and shares the old ones with the previous version by hard link.
    """

    images_file: str
    features_file: str
    image_offsets: np.ndarray  # (n+1,) int64, byte offsets into images_file
    features: dict[str, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict
    )  # key -> (values, (n+1,) row offsets)

    def as_table(self) -> dict:
        return {
            "images": self.images_file,
            "features": self.features_file,
            "image_offsets": self.image_offsets.tolist(),
        }


@dataclass
class ReferenceStore:
    """Reference images (encoded bytes, packed per segment) and the scorer's precomputed arrays.

    Reference ``r`` is row ``row_of[r]`` of segment ``segment_of[r]``.
    """

    item_ids: list[str]
    names: list[str]
    segments: list[ReferenceSegment]
    segment_of: np.ndarray  # (R,) int64
    row_of: np.ndarray  # (R,) int64
    directory: Path | None = None  # where the segment files are; None: loaded without images

    def image_bytes(self, ref_id: int) -> bytes:
        if self.directory is None:
            raise BundleError("this catalog was loaded without reference images")
        segment, row = self.segments[int(self.segment_of[ref_id])], int(self.row_of[ref_id])
        start, end = int(segment.image_offsets[row]), int(segment.image_offsets[row + 1])
        with open(self.directory / segment.images_file, "rb") as handle:
            handle.seek(start)
            return handle.read(end - start)

    def arrays(self, ref_id: int) -> dict[str, np.ndarray]:
        """The scorer's stored arrays of one reference (empty when loaded without features)."""
        segment, row = self.segments[int(self.segment_of[ref_id])], int(self.row_of[ref_id])
        return {
            key: values[offsets[row] : offsets[row + 1]]
            for key, (values, offsets) in segment.features.items()
        }

    def reference(self, ref_id: int) -> ReferenceData:
        if not 0 <= ref_id < len(self.item_ids):
            raise InvalidInputError(f"reference id {ref_id} is out of range [0, {len(self.item_ids)})")
        return ReferenceData(
            ref_id,
            self.arrays(ref_id),
            load_image=lambda: decode_image(self.image_bytes(ref_id), ImageLimits(), "reference"),
        )


def write_segment(
    directory: Path,
    encoded_images: Sequence[bytes],
    features: Sequence[dict[str, np.ndarray]],
    tag: str = "",
) -> ReferenceSegment:
    """Write one segment's packed images and features (``tag`` distinguishes added segments)."""
    suffix = f".{tag}" if tag else ""
    segment = ReferenceSegment(
        IMAGES_FILE.replace(".bin", f"{suffix}.bin"),
        FEATURES_FILE.replace(".npz", f"{suffix}.npz"),
        np.cumsum([0] + [len(b) for b in encoded_images]).astype(np.int64),
    )
    with open(directory / segment.images_file, "wb") as handle:
        for blob in encoded_images:
            handle.write(blob)
    packed: dict[str, np.ndarray] = {}
    for key in features[0] if features else []:
        parts = [f[key] for f in features]
        packed[key] = np.concatenate(parts)
        packed[key + "__offsets"] = np.cumsum([0] + [len(p) for p in parts]).astype(np.int64)
    with open(directory / segment.features_file, "wb") as handle:
        np.savez(handle, **packed)
    return segment


def write_reference_table(directory: Path, store: ReferenceStore) -> None:
    """The reference table: item id, name and (segment, row) of every reference, and the segments."""
    table = {
        "item_ids": list(store.item_ids),
        "names": list(store.names),
        "segments": [s.as_table() for s in store.segments],
        "segment_of": store.segment_of.tolist(),
        "row_of": store.row_of.tolist(),
    }
    (directory / REFERENCES_FILE).write_text(json.dumps(table))


def write_reference_files(
    directory: Path,
    item_ids: Sequence[str],
    names: Sequence[str],
    encoded_images: Sequence[bytes],
    features: Sequence[dict[str, np.ndarray]],
) -> None:
    """Write the reference table, the packed images and the packed per-reference features (one segment)."""
    segment = write_segment(directory, encoded_images, features)
    rows = np.arange(len(item_ids), dtype=np.int64)
    write_reference_table(
        directory, ReferenceStore(list(item_ids), list(names), [segment], np.zeros_like(rows), rows)
    )


def load_reference_store(manifest: Manifest, with_features: bool) -> ReferenceStore:
    table = json.loads(manifest.file(REFERENCES_FILE).read_text())
    if "segments" not in table:  # written before segments: one segment under the default names
        table["segments"] = [
            {"images": IMAGES_FILE, "features": FEATURES_FILE, "image_offsets": table["image_offsets"]}
        ]
        table["segment_of"] = [0] * len(table["item_ids"])
        table["row_of"] = list(range(len(table["item_ids"])))
    segments = [
        ReferenceSegment(s["images"], s["features"], np.asarray(s["image_offsets"], np.int64))
        for s in table["segments"]
    ]
    for segment in segments:
        manifest.file(segment.images_file), manifest.file(segment.features_file)  # listed and plain names
    store = ReferenceStore(
        item_ids=table["item_ids"],
        names=table["names"],
        segments=segments,
        segment_of=np.asarray(table["segment_of"], np.int64),
        row_of=np.asarray(table["row_of"], np.int64),
        directory=manifest.directory,
    )
    if len(store.item_ids) != manifest.content.reference_count:
        raise BundleError(
            f"bundle {manifest.version}: reference table has {len(store.item_ids)} rows, "
            f"manifest says {manifest.content.reference_count}"
        )
    counts = np.asarray([len(s.image_offsets) - 1 for s in segments] + [0])  # [-1]: out of range
    segment_of = np.where((store.segment_of >= 0) & (store.segment_of < len(segments)), store.segment_of, -1)
    if len(store.row_of) != len(store.item_ids) or np.any(
        (store.row_of < 0) | (store.row_of >= counts[segment_of])
    ):
        raise BundleError(f"bundle {manifest.version}: the reference table points outside its segments")
    if with_features:
        for segment in segments:
            with np.load(manifest.file(segment.features_file)) as packed:
                for key in packed.files:
                    if not key.endswith("__offsets"):
                        segment.features[key] = (packed[key], packed[key + "__offsets"])
    return store


def load_index(manifest: Manifest, item_ids: Sequence[str], exact_on_disk: bool = True) -> CatalogIndex:
    """The bundle's index, of the kind its manifest records (``exact_on_disk``: see ``read_index``)."""
    spec = IndexSpec.from_manifest(manifest.content.index)
    index = read_index(manifest.file(INDEX_FILE), spec, exact_on_disk)
    if kind_of(index) != spec.kind:  # an exact index where calibration replaced the recorded kind
        spec = IndexSpec("exact")
    if index.d != manifest.content.dimension:
        raise BundleError(
            f"bundle {manifest.version}: index dimension {index.d} != manifest {manifest.content.dimension}"
        )
    return CatalogIndex(index, item_ids, spec)


def load_embedder(manifest: Manifest) -> GlobalEmbedder:
    spec = manifest.content.embedder
    embedder = embedder_class(spec.backend).load(manifest.directory, spec.config)
    if embedder.dim != manifest.content.dimension:
        raise BundleError(
            f"bundle {manifest.version}: the {spec.backend} embedder gives {embedder.dim}-d vectors, "
            f"the index holds {manifest.content.dimension}-d"
        )
    return embedder


def load_catalog_text(manifest: Manifest) -> CatalogText | None:
    """The items' words (``catalog_text.json``), or None when the bundle knows none."""
    if manifest.content.text is None:
        return None
    path = manifest.file(CATALOG_TEXT_FILE)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise BundleError(f"bundle {manifest.version}: cannot read {CATALOG_TEXT_FILE}: {exc}") from None
    return CatalogText.from_json(data)


def load_text_reader(manifest: Manifest) -> TextReader | None:
    """The reader that read the references' words (and reads the queries'); None if none did."""
    read_with = manifest.content.text.reader if manifest.content.text else None
    return None if read_with is None else reader_class(read_with.backend).from_config(read_with.config)
