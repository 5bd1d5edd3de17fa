"""Which FAISS index a bundle serves, how it is built from reference vectors, and how well it recalls.

Every kind keeps an exact inner-product copy of the vectors beside its search
structure, so container galleries (a few items, by id selector) and exact
re-scoring never depend on the approximation:

- ``exact``: ``IDMap2,Flat``, a linear scan (the only kind of the first bundles, whose manifest
  ``index`` block names no kind).
- ``ivfpq``: ``IVF{nlist},PQ{m}x{nbits},RFlat``: an inverted file of PQ codes picks
  ``k * k_factor`` candidates, re-scored exactly from the flat copy. The bundle stores the
  two apart: ``INDEX_FILE`` holds the IVF-PQ part, ``VECTORS_FILE`` the exact copy as raw
  float32 rows. A service holds the codes in memory and reads only the rows it re-scores,
  with ``pread`` (``StoredRows``): a memory map would not do, as the kernel maps the cached
  pages around every touched row, and the mapped copy soon counts in full against the
  service's resident memory. Offline jobs read both back into one ``IndexRefineFlat``.
- ``hnsw``: ``HNSW{M},Flat``, a graph over the full vectors (fast, not compressed).

Legend: R references, D dimension, Q sampled queries, K neighbours.
"""

from __future__ import annotations

import logging
import math
import os
import weakref
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import faiss
import numpy as np

from roboeye.errors import BundleError

log = logging.getLogger(__name__)

IndexKind = Literal["exact", "ivfpq", "hnsw"]
INDEX_KINDS: tuple[IndexKind, ...] = get_args(IndexKind)
IndexChoice = IndexKind | Literal["auto"]  # what a build asks for: "auto" picks by reference count
AUTO_EXACT_BELOW = 100_000  # references; below this a linear scan is fast enough (bench/catalogs.py at 10^5)
LEGACY_EXACT_TYPE = "IndexIDMap2(IndexFlatIP)"  # the "index.type" of bundles whose index names no kind
INDEX_FILE = "index.faiss"
VECTORS_FILE = "index_vectors.f32"  # ivfpq: the exact copy, (R, D) little-endian float32 rows
# Every file an index may occupy: a version whose index is rewritten shares none of them from its parent.
INDEX_FILES = frozenset({INDEX_FILE, VECTORS_FILE})


@dataclass(frozen=True)
class IndexSpec:
    """An index kind and its parameters, as recorded in the manifest's ``index`` block."""

    kind: IndexKind = "exact"
    # ivfpq
    nlist: int = 0  # inverted lists (about sqrt(R))
    m: int = 0  # PQ sub-vectors (about D/4, a divisor of D)
    nbits: int = 8  # bits per sub-vector code
    nprobe: int = 32  # lists visited per query (choose_spec: an eighth of nlist, at least 32)
    k_factor: int = 16  # candidates re-scored exactly = k * k_factor
    # hnsw
    hnsw_m: int = 32  # graph links per node
    ef_construction: int = 64
    ef_search: int = 128
    extra: dict[str, Any] = field(default_factory=dict, compare=False)  # measured figures, not parameters

    def __post_init__(self) -> None:
        if self.kind not in INDEX_KINDS:
            raise ValueError(f"unknown index kind {self.kind!r}; known: {', '.join(INDEX_KINDS)} (or auto)")

    @property
    def factory(self) -> str:
        """The ``faiss.index_factory`` string of this kind."""
        if self.kind == "ivfpq":
            return f"IVF{self.nlist},PQ{self.m}x{self.nbits},RFlat"
        if self.kind == "hnsw":
            return f"HNSW{self.hnsw_m},Flat"
        return "IDMap2,Flat"

    @property
    def exact_on_disk(self) -> bool:
        """Whether the bundle keeps the exact copy in ``VECTORS_FILE`` for a service to read row by row."""
        return self.kind == "ivfpq"

    def params(self) -> dict[str, int]:
        if self.kind == "ivfpq":
            names = ("nlist", "m", "nbits", "nprobe", "k_factor")
        elif self.kind == "hnsw":
            names = ("hnsw_m", "ef_construction", "ef_search")
        else:
            names = ()
        values = asdict(self)
        return {n: int(values[n]) for n in names}

    def as_manifest(self) -> dict[str, Any]:
        return {"kind": self.kind, "type": self.factory, "params": self.params(), **self.extra}

    @classmethod
    def from_manifest(cls, block: dict[str, Any] | None) -> IndexSpec:
        """Read a manifest ``index`` block; one that names no kind (the first bundles') is exact."""
        block = block or {}
        if "kind" not in block:
            if block.get("type", LEGACY_EXACT_TYPE) != LEGACY_EXACT_TYPE:
                raise BundleError(
                    f"manifest index type {str(block.get('type'))[:80]!r} is not one this build reads"
                )
            return cls("exact")
        known = set(cls.__dataclass_fields__) - {"kind", "extra"}
        params = block.get("params") or {}
        unknown = sorted(set(params) - known)
        if unknown:
            raise BundleError(f"manifest index params {unknown} are unknown; known: {sorted(known)}")
        try:
            return cls(block["kind"], **params)
        except ValueError as exc:  # a kind this build does not know
            raise BundleError(f"manifest index: {exc}") from None

    def with_figures(self, **figures: Any) -> IndexSpec:
        return IndexSpec(**{**asdict(self), "extra": {**self.extra, **figures}})


def choose_spec(kind: IndexChoice, references: int, dim: int, **overrides: int) -> IndexSpec:
    """The spec for ``kind`` ("auto" picks by reference count) with parameters sized for R and D."""
    if kind == "auto":
        kind = "exact" if references < AUTO_EXACT_BELOW else "ivfpq"
    if kind == "ivfpq":
        if references < 1000:
            raise ValueError(
                f"an ivfpq index needs at least 1000 references to train, the catalog has {references}; "
                "use --index exact"
            )
        # sqrt(R) lists keep k-means training to minutes at 10^6; FAISS wants >= 39 points per list.
        nlist = max(1, min(int(math.sqrt(references)), references // 39))
        m = max(x for x in range(1, max(1, dim // 4) + 1) if dim % x == 0)
        # An eighth of the lists: at 10^6 (1000 lists) nprobe 32 recalled 0.964@16, 128 0.997
        # (bench/catalogs.py ivfpq_sweep); exact re-scoring of more candidates did not help.
        nprobe = max(32, nlist // 8)
        base = {"nlist": nlist, "m": m, "nbits": 8 if references >= 4 * 256 else 6, "nprobe": nprobe}
        return IndexSpec("ivfpq", **{**base, **overrides})
    return IndexSpec(kind, **overrides)


def build_index(spec: IndexSpec, vectors: np.ndarray, seed: int = 0) -> faiss.Index:
    """Train (when the kind needs it) and fill an index whose ids are the row numbers 0..R-1."""
    vectors = np.ascontiguousarray(vectors, dtype=np.float32)  # (R, D)
    index = faiss.index_factory(vectors.shape[1], spec.factory, faiss.METRIC_INNER_PRODUCT)
    if spec.kind == "exact":
        index.add_with_ids(vectors, np.arange(len(vectors), dtype=np.int64))
        return index
    if spec.kind == "ivfpq":
        # 30 points per list is enough for the coarse k-means and keeps training minutes, not hours.
        sample = min(len(vectors), max(30 * spec.nlist, 64 * 2**spec.nbits))
        rows = np.sort(np.random.default_rng(seed).choice(len(vectors), sample, replace=False))
        ivf = faiss.downcast_index(faiss.extract_index_ivf(index))
        ivf.do_polysemous_training = False  # its Hamming filter is never used here; it costs most of training
        index.train(vectors[rows])
    else:
        faiss.downcast_index(index).hnsw.efConstruction = spec.ef_construction
    index.add(vectors)
    apply_search_params(spec, index)
    return index


def apply_search_params(spec: IndexSpec, index: faiss.Index | RescoredIndex) -> None:
    """Set the query-time parameters (nprobe, k_factor, efSearch) a loaded index should use."""
    if isinstance(index, RescoredIndex):
        index.k_factor = spec.k_factor
        faiss.extract_index_ivf(index.base).nprobe = spec.nprobe
        return
    concrete = faiss.downcast_index(index)
    if spec.kind == "ivfpq":
        concrete.k_factor = float(spec.k_factor)
        faiss.extract_index_ivf(concrete.base_index).nprobe = spec.nprobe
    elif spec.kind == "hnsw":
        concrete.hnsw.efSearch = spec.ef_search


class StoredRows:
    """The exact copy of an ivfpq index's vectors, read from ``VECTORS_FILE`` a row at a time with
    ``pread`` (thread-safe, nothing mapped): a service's resident memory holds none of it."""

    def __init__(self, path: Path, dim: int) -> None:
        self.path, self.d = path, dim
        self._row_bytes = 4 * dim
        if not path.is_file():
            raise BundleError(f"the ivfpq index's exact vectors ({path.name}) are missing")
        size = path.stat().st_size
        if size % self._row_bytes:
            raise BundleError(f"{path.name} holds {size} bytes, not whole rows of {dim} float32")
        self.ntotal = size // self._row_bytes
        self._fd = os.open(path, os.O_RDONLY)
        weakref.finalize(self, os.close, self._fd)

    def reconstruct_batch(self, ids: np.ndarray) -> np.ndarray:
        """Rows ``ids``: (N, D) float32 (the name and contract of FAISS's, so every kind reads alike)."""
        ids = np.asarray(ids, np.int64)
        if len(ids) == self.ntotal and np.array_equal(ids, np.arange(self.ntotal)):  # all: one read
            return self.all()
        out = np.empty((len(ids), self.d), np.float32)
        for i, row in enumerate(ids.tolist()):
            if not 0 <= row < self.ntotal:
                raise IndexError(f"row {row} of {self.ntotal}")
            out[i] = np.frombuffer(os.pread(self._fd, self._row_bytes, row * self._row_bytes), "<f4")
        return out

    def all(self) -> np.ndarray:
        """Every row: (R, D) float32, read in one go (offline jobs)."""
        return np.fromfile(self.path, "<f4").reshape(self.ntotal, self.d)


class RescoredIndex:
    """What ``IndexRefineFlat`` answers (the IVF-PQ part's ``k * k_factor`` candidates, re-scored by
    exact inner product), with the exact copy read from disk (``StoredRows``)."""

    def __init__(self, base: faiss.Index, rows: StoredRows, k_factor: int) -> None:
        if base.ntotal != rows.ntotal or base.d != rows.d:
            raise BundleError(
                f"the IVF-PQ part holds {base.ntotal} {base.d}-d vectors, {rows.path.name} "
                f"{rows.ntotal} {rows.d}-d"
            )
        self.base, self.rows, self.k_factor = base, rows, k_factor
        self.d, self.ntotal = base.d, base.ntotal

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, k) scores and reference ids, -1 where fewer than k were found."""
        queries = np.ascontiguousarray(queries, dtype=np.float32)  # (Q, D)
        _, candidates = self.base.search(queries, k * self.k_factor)  # (Q, k * k_factor)
        scores = np.full((len(queries), k), -np.inf, np.float32)
        ids = np.full((len(queries), k), -1, np.int64)
        for q, row in enumerate(candidates):
            found = row[row >= 0]
            exact = self.rows.reconstruct_batch(found) @ queries[q]  # (C,)
            best = np.argsort(-exact, kind="stable")[:k]
            scores[q, : len(best)], ids[q, : len(best)] = exact[best], found[best]
        return scores, ids


def search_among(
    exact: faiss.Index | StoredRows, query: np.ndarray, k: int, allowed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact top ``k`` among the ``allowed`` reference ids (a container gallery): (1, k') scores and ids."""
    query = np.ascontiguousarray(query.reshape(1, -1), dtype=np.float32)
    k = min(k, len(allowed))
    if isinstance(exact, StoredRows):
        scores = exact.reconstruct_batch(allowed) @ query[0]
        best = np.argsort(-scores, kind="stable")[:k]
        return scores[best][None], np.asarray(allowed, np.int64)[best][None]
    return exact.search(query, k, params=faiss.SearchParameters(sel=faiss.IDSelectorBatch(allowed)))


def exact_part(index: faiss.Index | RescoredIndex) -> faiss.Index | StoredRows:
    """The exact inner-product copy of every vector (ids = reference ids) inside any of the kinds.

    The caller must keep ``index`` alive: the part is owned by it.
    """
    if isinstance(index, RescoredIndex):
        return index.rows
    concrete = faiss.downcast_index(index)
    if isinstance(concrete, faiss.IndexRefine):
        return faiss.downcast_index(concrete.refine_index)
    if isinstance(concrete, faiss.IndexHNSW):
        return faiss.downcast_index(concrete.storage)
    return concrete


def kind_of(index: faiss.Index | RescoredIndex) -> IndexKind:
    if isinstance(index, RescoredIndex):
        return "ivfpq"
    concrete = faiss.downcast_index(index)
    if isinstance(concrete, faiss.IndexRefine | faiss.IndexIVF):
        return "ivfpq"
    if isinstance(concrete, faiss.IndexHNSW):
        return "hnsw"
    return "exact"


def write_index(index: faiss.Index, directory: Path) -> list[str]:
    """Write ``index`` (as ``build_index`` makes it) into a staging directory the way a bundle stores
    it; returns the file names. Each file is written under a temporary name and renamed, so a file
    hard-linked from a published version is replaced, never written through."""
    concrete = faiss.downcast_index(index)
    parts: dict[str, faiss.Index | np.ndarray] = {INDEX_FILE: index}
    if isinstance(concrete, faiss.IndexRefine):
        refine = faiss.downcast_index(concrete.refine_index)
        parts = {INDEX_FILE: concrete.base_index, VECTORS_FILE: refine.reconstruct_n(0, refine.ntotal)}
    for name, part in parts.items():
        partial = directory / f".{name}.partial"
        if isinstance(part, np.ndarray):
            part.astype("<f4", copy=False).tofile(partial)
        else:
            faiss.write_index(part, str(partial))
        os.replace(partial, directory / name)
    return list(parts)


def read_index(path: Path, spec: IndexSpec, exact_on_disk: bool = True) -> faiss.Index | RescoredIndex:
    """Read the index a bundle stores at ``path`` (its ``INDEX_FILE``; an ivfpq index's exact copy is
    ``VECTORS_FILE`` beside it): as a service serves it (``exact_on_disk``: the copy is read row by
    row) or, for offline jobs that change it, all in memory."""
    index = faiss.read_index(str(path))
    if kind_of(index) == "exact" and spec.kind != "exact":
        # Gate training's part-weight calibration re-publishes an exact index of the re-weighted
        # vectors: its answers are exact, only larger than recorded. Serve it and say so.
        log.warning(
            "%s holds an exact index although the manifest records %s (replaced by calibration?): "
            "serving it exactly; re-run roboeye index build for the recorded kind",
            path,
            spec.kind,
        )
        return index
    if kind_of(index) != spec.kind:
        raise BundleError(
            f"{path.name} holds a {kind_of(index)} index but the manifest records {spec.kind}: "
            "rebuild the bundle with roboeye index build"
        )
    if spec.exact_on_disk and not isinstance(faiss.downcast_index(index), faiss.IndexRefine):
        rows = StoredRows(path.with_name(VECTORS_FILE), index.d)
        if exact_on_disk:
            index = RescoredIndex(index, rows, spec.k_factor)
        else:
            flat = faiss.IndexFlatIP(index.d)
            flat.add(rows.all())
            index = faiss.IndexRefine(index, flat)
    apply_search_params(spec, index)
    return index


def recall_against_exact(index: faiss.Index, k: int = 16, sample: int = 500, seed: int = 0) -> float:
    """Recall@k of ``index`` against exact search, with Q sampled references as queries.

    A found reference counts when its exact score reaches the k-th exact score (so ties
    between duplicate references are not counted as misses).
    """
    exact = exact_part(index)
    total = index.ntotal
    k = min(k, total)
    rows = np.sort(np.random.default_rng(seed).choice(total, min(sample, total), replace=False))
    queries = exact.reconstruct_batch(rows.astype(np.int64))  # (Q, D)
    truth, _ = exact.search(queries, k)  # (Q, K) exact scores
    _, found = index.search(queries, k)  # (Q, K)
    vectors = exact.reconstruct_batch(np.maximum(found, 0).ravel()).reshape(*found.shape, -1)  # (Q, K, D)
    found_scores = np.einsum("qkd,qd->qk", vectors, queries)
    hits = (found >= 0) & (found_scores >= truth[:, -1:] - 1e-5)
    return float(hits.sum(axis=1).clip(max=k).mean() / k)


def extend_index(index: faiss.Index, spec: IndexSpec, vectors: np.ndarray) -> None:
    """Append vectors as references ntotal..ntotal+N-1 (trained parts kept; ``index`` read unmapped)."""
    vectors = np.ascontiguousarray(vectors, dtype=np.float32)  # (N, D)
    if spec.kind == "exact":
        index.add_with_ids(vectors, np.arange(index.ntotal, index.ntotal + len(vectors), dtype=np.int64))
    else:
        index.add(vectors)


def refill_index(index: faiss.Index, spec: IndexSpec, vectors: np.ndarray) -> faiss.Index:
    """An index of ``spec``'s kind over ``vectors`` as references 0..R-1, keeping what ``index`` was
    trained on (IVF centroids, PQ codebooks); a graph or a flat index is simply rebuilt."""
    if spec.kind != "ivfpq":
        return build_index(spec, vectors)
    index.reset()
    index.add(np.ascontiguousarray(vectors, dtype=np.float32))
    return index
