"""``index add`` / ``index remove`` on the real coil photos: shared files, equal answers, drift advice."""

import csv
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from shared_data import require_datasets

from indexer.build import read_catalog
from indexer.incremental import DriftPolicy, add_items, remove_items
from roboeye.bundle import read_manifest
from roboeye.catalog import CatalogIndex, load_embedder, load_index, load_reference_store
from roboeye.identify import IdentifyCatalog
from roboeye.index_spec import IndexSpec, build_index, extend_index, refill_index
from roboeye.rerank import RerankCatalog
from roboeye_cli.main import main


def _new_rows(train_csv: Path, out: Path) -> Path:
    """Two new items: the training poses of two coil objects under new item ids."""
    with open(train_csv, newline="") as handle:
        rows = list(csv.DictReader(handle))
    objects = sorted({r["item_id"] for r in rows})[:2]
    with open(out, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["item_id", "image"])
        writer.writerows([f"new-{r['item_id']}", r["image"]] for r in rows if r["item_id"] in objects)
    return out


@pytest.fixture(scope="module")
def added(coil_root, coil_protocol, tmp_path_factory):
    require_datasets()
    new_csv = _new_rows(coil_protocol[1], tmp_path_factory.mktemp("new") / "new.csv")
    root = tmp_path_factory.mktemp("incremental") / "root"  # a copy: the shared coil_root stays as it is
    shutil.copytree(coil_root, root)
    before = read_manifest(root)
    change = add_items(root, new_csv, progress=lambda _: None, policy=DriftPolicy(0.1))
    return before, change, new_csv


def test_add_shares_unchanged_files_and_keeps_embedder_and_gate(added):
    before, change, _ = added
    after = change.manifest
    assert read_manifest(after.directory.parent).version == after.version  # published, pinned, checksums ok
    shared = [n for n in before.files if n not in ("index.faiss", "references.json")]
    assert "gate.pt" in shared and "reference_features.npz" in shared
    for name in shared:  # hard links: the same inode, nothing re-written
        assert os.stat(before.directory / name).st_ino == os.stat(after.directory / name).st_ino, name
    assert after.content.gate == before.content.gate and after.content.embedder == before.content.embedder
    assert after.content.reference_count == before.content.reference_count + change.added_references == 36
    assert after.content.update["parent"] == before.version
    assert after.content.changes_since_fit.added_items == 2


def test_added_catalog_answers_like_a_full_rebuild_with_the_same_fit(added, coil_protocol):
    before, change, new_csv = added
    old_store = load_reference_store(before, with_features=False)
    old_index = load_index(before, old_store.item_ids)
    new = IdentifyCatalog.load(change.manifest.directory)
    # unchanged references keep their vectors bit for bit
    np.testing.assert_array_equal(new.index.vectors(np.arange(32)), old_index.vectors())
    embedder = load_embedder(before)
    images = read_catalog(coil_protocol[0]).images + read_catalog(new_csv).images
    full = CatalogIndex(build_index(IndexSpec("exact"), embedder.embed(images)), new.index.item_of_reference)
    # the same fitted embedder on the same images, in other batches: unit rows within 6e-8 (bound 1e-5)
    np.testing.assert_allclose(new.index.vectors(), full.vectors(), atol=1e-5)
    queries = embedder.embed(read_catalog(coil_protocol[2]).images[:12])
    for query in queries:
        got, expected = new.index.search(query, 36), full.search(query, 36)
        assert got[1].tolist() == expected[1].tolist()
    # the re-ranker serves the new segment's features
    rerank = RerankCatalog.load(change.manifest.directory)
    assert set(rerank.store.reference(35).arrays) == set(rerank.store.reference(0).arrays)


def test_drift_is_reported_past_the_share(added):
    _, change, _ = added
    assert change.advice and "12% of the 32" in change.advice[0] and "index build" in change.advice[0]


def test_remove_drops_items_and_keeps_the_rest(added):
    _, change, _ = added
    root = change.manifest.directory.parent
    store = load_reference_store(change.manifest, with_features=False)
    gone = store.item_ids[0]
    result = remove_items(root, [gone], progress=lambda _: None)
    catalog = IdentifyCatalog.load(root)
    assert catalog.version == result.manifest.version and gone not in catalog.index.references_of_item
    keep = [i for i, item in enumerate(store.item_ids) if item != gone]
    before = load_index(change.manifest, store.item_ids)
    np.testing.assert_array_equal(catalog.index.vectors(), before.vectors(np.asarray(keep)))
    assert [catalog.store.names[i] for i in range(len(keep))] == [store.names[i] for i in keep]
    assert result.removed_references == 4
    assert "8 references (25% of the 32" in result.advice[0]  # 4 added + 4 removed since the fit
    with pytest.raises(ValueError, match="1 item\\(s\\) to remove are not in the catalog: 'nope'"):
        remove_items(root, ["nope"], progress=lambda _: None)


def test_cli_add_refuses_bad_input_with_a_named_error(added, tmp_path, capsys):
    _, change, _ = added
    bad = tmp_path / "bad.csv"
    bad.write_text("item_id,image\nx,missing.jpg\n")
    assert (
        main(["index", "add", "--bundle", str(change.manifest.directory.parent), "--catalog", str(bad)]) == 2
    )
    assert "bad.csv:2: cannot read" in capsys.readouterr().err


def test_a_retried_add_adds_nothing_twice(added, tmp_path, capsys):
    _, change, new_csv = added
    root = tmp_path / "root"
    shutil.copytree(change.manifest.directory.parent, root)
    version = read_manifest(root).version
    again = add_items(root, new_csv, progress=lambda _: None)  # the same rows: all held already
    assert again.manifest.content.reference_count == read_manifest(root).content.reference_count
    assert (again.manifest.version, again.added_references) == (version, 0)
    assert read_manifest(root).version == version
    with open(new_csv, newline="") as handle:
        first = next(csv.DictReader(handle))
    mixed = tmp_path / "mixed.csv"  # one held row, the same image under another item, a row twice
    rows = [first, {**first, "item_id": "other"}, {**first, "item_id": "other"}]
    with open(mixed, "w", newline="") as handle:
        writer = csv.DictWriter(handle, ["item_id", "image"])
        writer.writeheader()
        writer.writerows({"item_id": r["item_id"], "image": r["image"]} for r in rows)  # absolute paths
    said, count = [], read_manifest(root).content.reference_count
    grown = add_items(root, mixed, progress=said.append)
    assert grown.added_references == 1 and grown.manifest.content.reference_count == count + 1
    assert any("2 row(s) the catalog holds already" in line for line in said)
    empty = tmp_path / "empty.csv"  # what a feedback export with no new items writes
    empty.write_text("item_id,image\n")
    assert main(["index", "add", "--bundle", str(root), "--catalog", str(empty)]) == 0
    assert '"added_references": 0' in capsys.readouterr().out
    assert read_manifest(root).version == grown.manifest.version


def test_ivfpq_keeps_its_training_through_add_and_refill():
    import faiss

    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(2000, 16)).astype(np.float32)
    spec = IndexSpec("ivfpq", nlist=20, m=4, nbits=6, nprobe=20, k_factor=8)
    index = build_index(spec, vectors[:1500])
    centroids = faiss.extract_index_ivf(index).quantizer.reconstruct_n(0, 20)
    extend_index(index, spec, vectors[1500:])
    assert index.ntotal == 2000
    refilled = refill_index(index, spec, vectors[::2])
    assert refilled.ntotal == 1000
    np.testing.assert_array_equal(faiss.extract_index_ivf(refilled).quantizer.reconstruct_n(0, 20), centroids)
    _, ids = refilled.search(vectors[::2][:5], 1)
    assert ids[:, 0].tolist() == [0, 1, 2, 3, 4]
