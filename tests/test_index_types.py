"""Index kinds on small synthetic vectors: recall against exact, container galleries, manifest records."""

import faiss
import numpy as np
import pytest

from indexer.build import IndexSettings, index_vectors
from roboeye.catalog import CatalogIndex
from roboeye.errors import BundleError
from roboeye.index_spec import (
    INDEX_FILE,
    VECTORS_FILE,
    IndexSpec,
    RescoredIndex,
    build_index,
    choose_spec,
    read_index,
    recall_against_exact,
    write_index,
)

DIM = 32


def _clustered(n: int, seed: int = 0) -> np.ndarray:
    """Unit vectors in clusters on a 8-d latent space (real embeddings are not uniform)."""
    rng = np.random.default_rng(seed)
    mixing = rng.normal(size=(8, DIM)).astype(np.float32)
    centres = rng.normal(size=(40, 8)).astype(np.float32)
    latent = centres[rng.integers(40, size=n)] + 0.3 * rng.normal(size=(n, 8)).astype(np.float32)
    vectors = latent @ mixing + 0.05 * rng.normal(size=(n, DIM)).astype(np.float32)
    faiss.normalize_L2(vectors)
    return vectors


VECTORS = _clustered(4000)
ITEMS = [f"item-{i // 4}" for i in range(len(VECTORS))]  # 4 references per item


@pytest.fixture(scope="module", params=["exact", "ivfpq", "ivfpq as served", "hnsw"])
def built(request, tmp_path_factory) -> tuple[CatalogIndex, IndexSpec]:
    kind, _, served = request.param.partition(" as ")
    index, spec = index_vectors(VECTORS, IndexSettings(kind=kind, min_recall=0.9))
    if served:  # written as a bundle stores it and read back as a service reads it
        folder = tmp_path_factory.mktemp("served")
        write_index(index, folder)
        index = read_index(folder / INDEX_FILE, spec)
        assert isinstance(index, RescoredIndex)
    return CatalogIndex(index, ITEMS, spec), spec


def test_each_kind_records_its_recall_against_exact(built):
    catalog, spec = built
    recall = spec.extra["recall"]
    assert recall["k"] == 16 and recall["sample"] == 500
    assert recall["value"] >= 0.9
    block = spec.as_manifest()
    assert block["kind"] == spec.kind and block["type"] == spec.factory and block["recall"] == recall
    assert IndexSpec.from_manifest(block) == spec  # parameters round-trip, figures are not parameters
    scores, ids = catalog.search(VECTORS[7], 16)
    assert scores.shape == (16,) and ids.shape == (16,)
    assert ids[0] == 7  # a reference finds itself first


def test_container_search_is_exact_on_every_kind(built):
    catalog, _ = built
    rng = np.random.default_rng(3)
    for _ in range(5):
        container = [f"item-{i}" for i in rng.choice(1000, 7, replace=False)]
        query = _clustered(1, seed=int(rng.integers(1 << 30)))[0]
        scores, ids = catalog.search(query, 10, candidate_items=container)
        allowed = catalog.references_for(container)
        expected = allowed[np.argsort(-(VECTORS[allowed] @ query), kind="stable")[:10]]
        assert set(ids.tolist()) <= set(allowed.tolist())
        # exact re-scoring of 32-d unit vectors: rounding <= 32 ulp (2e-6), measured 4.5e-8
        np.testing.assert_allclose(scores, np.sort(VECTORS[expected] @ query)[::-1], atol=1e-5)


def test_stored_vectors_are_exact_on_every_kind(built):
    catalog, _ = built
    np.testing.assert_array_equal(catalog.vectors(np.array([0, 99, 3999])), VECTORS[[0, 99, 3999]])
    rebuilt = catalog.rebuilt(VECTORS * 1.0)
    assert rebuilt.spec == catalog.spec and rebuilt.index.ntotal == len(VECTORS)


def test_ivfpq_is_stored_apart_and_served_and_read_back_alike(tmp_path):
    index, spec = index_vectors(VECTORS, IndexSettings(kind="ivfpq", min_recall=0.9))
    assert sorted(write_index(index, tmp_path)) == sorted(p.name for p in tmp_path.iterdir())
    assert (tmp_path / VECTORS_FILE).stat().st_size == VECTORS.nbytes  # the exact copy, raw
    served = read_index(tmp_path / INDEX_FILE, spec)
    offline = read_index(tmp_path / INDEX_FILE, spec, exact_on_disk=False)
    expected = index.search(VECTORS[:20], 16)
    for got in (served.search(VECTORS[:20], 16), offline.search(VECTORS[:20], 16)):
        np.testing.assert_array_equal(got[1], expected[1])
        np.testing.assert_allclose(got[0], expected[0], atol=1e-5)  # the same exact re-scoring: 1.2e-7
    assert served.k_factor == spec.k_factor and faiss.extract_index_ivf(served.base).nprobe == spec.nprobe
    assert faiss.downcast_index(offline).k_factor == spec.k_factor
    offline.add(VECTORS[:3])  # offline jobs (index add) extend it in memory
    assert offline.ntotal == len(VECTORS) + 3
    with pytest.raises(BundleError, match="holds a ivfpq index but the manifest records hnsw"):
        read_index(tmp_path / INDEX_FILE, IndexSpec("hnsw"))


def test_a_rewritten_index_replaces_a_shared_file_and_never_writes_through_it(tmp_path):
    index, _ = index_vectors(VECTORS, IndexSettings(kind="ivfpq", min_recall=0.9))
    published, staging = tmp_path / "v1", tmp_path / "v2"
    published.mkdir()
    staging.mkdir()
    write_index(index, published)
    before = {name: (published / name).read_bytes() for name in (INDEX_FILE, VECTORS_FILE)}
    for name in before:
        (staging / name).hardlink_to(published / name)  # as a new version shares unchanged files
    write_index(build_index(IndexSpec("ivfpq", nlist=20, m=8), VECTORS[::-1].copy()), staging)
    assert {name: (published / name).read_bytes() for name in before} == before
    assert (staging / VECTORS_FILE).read_bytes() != before[VECTORS_FILE]


def test_missing_or_torn_exact_vectors_are_named(tmp_path):
    index, spec = index_vectors(VECTORS, IndexSettings(kind="ivfpq", min_recall=0.9))
    write_index(index, tmp_path)
    vectors = tmp_path / VECTORS_FILE
    vectors.write_bytes(vectors.read_bytes()[:-4])
    with pytest.raises(BundleError, match="not whole rows of 32 float32"):
        read_index(tmp_path / INDEX_FILE, spec)
    vectors.write_bytes(vectors.read_bytes()[: -4 * DIM + 4])
    with pytest.raises(BundleError, match="IVF-PQ part holds 4000 32-d vectors"):
        read_index(tmp_path / INDEX_FILE, spec)
    vectors.unlink()
    with pytest.raises(BundleError, match="exact vectors .* are missing"):
        read_index(tmp_path / INDEX_FILE, spec)


def test_an_exact_index_under_a_compressed_record_is_served_exactly(tmp_path, caplog):
    # what gate training's colour-weight calibration publishes today (it rebuilds an exact index)
    faiss.write_index(build_index(IndexSpec("exact"), VECTORS), str(tmp_path / "index.faiss"))
    index = read_index(tmp_path / "index.faiss", IndexSpec("ivfpq", nlist=10, m=8))
    assert index.ntotal == len(VECTORS) and "serving it exactly" in caplog.text


def test_an_index_below_the_recall_floor_is_refused_with_the_figure():
    noise = np.random.default_rng(1).normal(size=(3000, DIM)).astype(np.float32)  # no structure: hard
    faiss.normalize_L2(noise)
    settings = IndexSettings(kind="ivfpq", min_recall=0.99, params=(("k_factor", 1), ("nprobe", 1)))
    with pytest.raises(ValueError, match=r"recall@16 0\.\d{4} against exact search .* below the floor 0.99"):
        index_vectors(noise, settings)


def test_recall_counts_ties_between_duplicates_as_hits():
    doubled = np.concatenate([VECTORS[:500], VECTORS[:500]])  # every reference twice
    assert recall_against_exact(build_index(IndexSpec("hnsw"), doubled), k=4, sample=100) == 1.0


def test_auto_chooses_by_reference_count_and_sizes_parameters():
    assert choose_spec("auto", 99_999, 768).kind == "exact"
    spec = choose_spec("auto", 1_000_000, 768)
    assert (spec.kind, spec.nlist, spec.m, spec.nbits, spec.nprobe) == ("ivfpq", 1000, 192, 8, 125)
    assert spec.factory == "IVF1000,PQ192x8,RFlat"
    assert choose_spec("hnsw", 10, 768, ef_search=64).ef_search == 64


def test_bad_index_choices_are_named():
    with pytest.raises(ValueError, match="unknown index kind 'annoy'; known: exact, ivfpq, hnsw"):
        IndexSettings(kind="annoy")
    with pytest.raises(ValueError, match="needs at least 1000 references to train, the catalog has 500"):
        choose_spec("ivfpq", 500, DIM)
    with pytest.raises(BundleError, match=r"params \['nprobes'\] are unknown"):
        IndexSpec.from_manifest({"kind": "ivfpq", "params": {"nprobes": 3}})
    with pytest.raises(BundleError, match="manifest index: unknown index kind 'annoy'; known: exact, ivfpq"):
        IndexSpec.from_manifest({"kind": "annoy", "params": {}})
    assert IndexSpec.from_manifest({"type": "IndexIDMap2(IndexFlatIP)", "params": {}}).kind == "exact"
