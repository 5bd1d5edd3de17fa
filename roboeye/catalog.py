"""The catalog as a service sees it: the FAISS index, the reference table, reference images and features.

Legend: R references (catalog images), I items, D embedding dimension.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import faiss
import numpy as np

from roboeye.backends import GlobalEmbedder, ReferenceData, embedder_class
from roboeye.bundle import Manifest
from roboeye.errors import BundleError, InvalidInputError
from roboeye.images import ImageLimits, decode_image

INDEX_FILE = "index.faiss"
REFERENCES_FILE = "references.json"
IMAGES_FILE = "reference_images.bin"
FEATURES_FILE = "reference_features.npz"
MAX_CANDIDATE_IDS = 10_000  # a container gallery; the whole catalog is searched with none
MAX_ITEM_ID_CHARS = 256


def build_flat_index(vectors: np.ndarray) -> faiss.Index:
    """Exact inner-product index whose ids are the reference ids 0..R-1."""
    index = faiss.IndexIDMap2(faiss.IndexFlatIP(vectors.shape[1]))
    index.add_with_ids(
        np.ascontiguousarray(vectors, dtype=np.float32), np.arange(len(vectors), dtype=np.int64)
    )
    return index


class CatalogIndex:
    """Search over reference embeddings, globally or restricted to some items with a FAISS id selector."""

    def __init__(self, index: faiss.Index, item_of_reference: Sequence[str]) -> None:
        if index.ntotal != len(item_of_reference):
            raise BundleError(
                f"the index holds {index.ntotal} vectors but the reference table "
                f"{len(item_of_reference)} rows"
            )
        self.index = index
        self.item_of_reference = np.asarray(item_of_reference, dtype=object)  # (R,)
        self.references_of_item: dict[str, np.ndarray] = {}
        for ref_id, item in enumerate(item_of_reference):
            self.references_of_item.setdefault(item, []).append(ref_id)
        self.references_of_item = {k: np.asarray(v, np.int64) for k, v in self.references_of_item.items()}
        self.max_references_per_item = max((len(v) for v in self.references_of_item.values()), default=0)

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
            allowed = self.references_for(candidate_items)
            params = faiss.SearchParameters(sel=faiss.IDSelectorBatch(allowed))
            k = min(k, len(allowed))
            scores, ids = self.index.search(query, k, params=params)
        else:
            k = min(k, self.index.ntotal)
            scores, ids = self.index.search(query, k)
        keep = ids[0] >= 0
        return scores[0][keep], ids[0][keep]


@dataclass
class ReferenceStore:
    """Reference images (encoded bytes, one packed file) and the scorer's precomputed arrays."""

    item_ids: list[str]
    names: list[str]
    image_offsets: np.ndarray  # (R+1,) int64
    images_path: Path | None
    features: dict[str, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict
    )  # key -> (values, offsets)

    def image_bytes(self, ref_id: int) -> bytes:
        if self.images_path is None:
            raise BundleError("this catalog was loaded without reference images")
        start, end = int(self.image_offsets[ref_id]), int(self.image_offsets[ref_id + 1])
        with open(self.images_path, "rb") as handle:
            handle.seek(start)
            return handle.read(end - start)

    def reference(self, ref_id: int) -> ReferenceData:
        if not 0 <= ref_id < len(self.item_ids):
            raise InvalidInputError(f"reference id {ref_id} is out of range [0, {len(self.item_ids)})")
        arrays = {
            key: values[offsets[ref_id] : offsets[ref_id + 1]]
            for key, (values, offsets) in self.features.items()
        }
        return ReferenceData(
            ref_id,
            arrays,
            load_image=lambda: decode_image(self.image_bytes(ref_id), ImageLimits(), "reference"),
        )


def write_reference_files(
    directory: Path,
    item_ids: Sequence[str],
    names: Sequence[str],
    encoded_images: Sequence[bytes],
    features: Sequence[dict[str, np.ndarray]],
) -> None:
    """Write the reference table, the packed images and the packed per-reference features."""
    offsets = np.cumsum([0] + [len(b) for b in encoded_images]).tolist()
    table = {"item_ids": list(item_ids), "names": list(names), "image_offsets": offsets}
    (directory / REFERENCES_FILE).write_text(json.dumps(table))
    with open(directory / IMAGES_FILE, "wb") as handle:
        for blob in encoded_images:
            handle.write(blob)
    packed: dict[str, np.ndarray] = {}
    for key in features[0] if features else []:
        parts = [f[key] for f in features]
        packed[key] = np.concatenate(parts)
        packed[key + "__offsets"] = np.cumsum([0] + [len(p) for p in parts]).astype(np.int64)
    with open(directory / FEATURES_FILE, "wb") as handle:
        np.savez(handle, **packed)


def load_reference_store(manifest: Manifest, with_features: bool) -> ReferenceStore:
    table = json.loads(manifest.file(REFERENCES_FILE).read_text())
    store = ReferenceStore(
        item_ids=table["item_ids"],
        names=table["names"],
        image_offsets=np.asarray(table["image_offsets"], np.int64),
        images_path=manifest.file(IMAGES_FILE),
    )
    if len(store.item_ids) != manifest.data["reference_count"]:
        raise BundleError(
            f"bundle {manifest.version}: reference table has {len(store.item_ids)} rows, "
            f"manifest says {manifest.data['reference_count']}"
        )
    if with_features:
        with np.load(manifest.file(FEATURES_FILE)) as packed:
            for key in packed.files:
                if not key.endswith("__offsets"):
                    store.features[key] = (packed[key], packed[key + "__offsets"])
    return store


def load_index(manifest: Manifest, item_ids: Sequence[str]) -> CatalogIndex:
    index = faiss.read_index(str(manifest.file(INDEX_FILE)))
    if index.d != manifest.data["dimension"]:
        raise BundleError(
            f"bundle {manifest.version}: index dimension {index.d} != manifest {manifest.data['dimension']}"
        )
    return CatalogIndex(index, item_ids)


def load_embedder(manifest: Manifest) -> GlobalEmbedder:
    spec = manifest.data["embedder"]
    embedder = embedder_class(spec["backend"]).load(manifest.directory, spec["config"])
    if embedder.dim != manifest.data["dimension"]:
        raise BundleError(
            f"bundle {manifest.version}: the {spec['backend']} embedder gives {embedder.dim}-d vectors, "
            f"the index holds {manifest.data['dimension']}-d"
        )
    return embedder
