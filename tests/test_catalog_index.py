import numpy as np
import pytest

from roboeye import catalog
from roboeye.catalog import CatalogIndex, build_flat_index
from roboeye.errors import BundleError, InvalidInputError

ITEMS = ["a", "a", "b", "c", "c", "c", "d"]


def _index(seed: int = 0) -> tuple[CatalogIndex, np.ndarray]:
    rng = np.random.default_rng(seed)
    vectors = rng.normal(size=(len(ITEMS), 8)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    return CatalogIndex(build_flat_index(vectors), ITEMS), vectors


def test_global_search_equals_brute_force():
    index, vectors = _index()
    query = vectors[3] + 0.1
    scores, ids = index.search(query, 4)
    assert scores.shape == (4,) and ids.shape == (4,)
    expected = np.argsort(-(vectors @ query))[:4]
    assert ids.tolist() == expected.tolist()
    assert np.all(np.diff(scores) <= 1e-6)


def test_container_search_returns_only_candidate_references():
    index, vectors = _index()
    for seed in range(5):
        query = np.random.default_rng(seed).normal(size=8).astype(np.float32)
        scores, ids = index.search(query, 10, candidate_items=["b", "d"])
        assert sorted(ids.tolist()) == [2, 6]  # k is capped at the allowed count
        expected = sorted([2, 6], key=lambda r: -float(vectors[r] @ query))
        assert ids.tolist() == expected


def test_unknown_candidates_are_named():
    index, _ = _index()
    with pytest.raises(
        InvalidInputError, match="2 candidate item id\\(s\\) are not in the catalog: 'x', 'y'"
    ):
        index.search(np.zeros(8, np.float32), 3, candidate_items=["a", "x", "y"])


def test_reference_bookkeeping():
    index, _ = _index()
    assert index.item_count == 4
    assert index.max_references_per_item == 3
    assert index.references_for(["c", "a"]).tolist() == [3, 4, 5, 0, 1]


def test_index_and_table_must_agree():
    index, _ = _index()
    with pytest.raises(BundleError, match="holds 7 vectors but the reference table 3 rows"):
        CatalogIndex(index.index, ["a", "b", "c"])


def test_sibling_similarity_is_the_nearest_other_view_of_the_same_item():
    index, vectors = _index()
    gram = vectors @ vectors.T
    assert index.sibling_similarity[0] == pytest.approx(gram[0, 1])
    assert index.sibling_similarity[3] == pytest.approx(max(gram[3, 4], gram[3, 5]))
    views = index.sibling_similarity[[0, 1, 3, 4, 5]]
    assert index.sibling_similarity[2] == index.sibling_similarity[6] == pytest.approx(np.median(views))
    single = CatalogIndex(build_flat_index(vectors[:3]), ["a", "b", "c"])
    assert single.sibling_similarity.tolist() == [0.0, 0.0, 0.0]


def test_sibling_similarity_is_the_same_in_chunks(monkeypatch):
    rng = np.random.default_rng(1)
    vectors = rng.normal(size=(30, 8)).astype(np.float32)
    items = [f"item-{r % 7}" for r in range(30)]  # 4 or 5 references an item
    whole = CatalogIndex(build_flat_index(vectors), items).sibling_similarity
    monkeypatch.setattr(catalog, "SIBLING_CHUNK_ITEMS", 2)
    assert np.array_equal(CatalogIndex(build_flat_index(vectors), items).sibling_similarity, whole)
