"""The weight-free default backends on real photos (../shared/datasets)."""

import csv
from pathlib import Path

import faiss
import numpy as np
import pytest
from shared_data import require_datasets

from roboeye.backends import ReferenceData, RootSiftVladEmbedder, SiftRansacScorer
from roboeye.backends.rootsift_vlad import LEARNED_WHITENING_FILE, VladConfig, learned_whitening
from roboeye.images import ImageLimits, decode_image


def _load(path):
    return decode_image(path.read_bytes(), ImageLimits())


@pytest.fixture(scope="module")
def opencv_samples():
    root = require_datasets() / "opencv_samples" / "images"
    return {name: _load(root / name) for name in ["box.png", "box_in_scene.png", "graf1.png", "graf3.png"]}


def test_verifier_finds_the_box_in_clutter_and_not_elsewhere(opencv_samples):
    scorer = SiftRansacScorer()
    query = scorer.prepare_query(opencv_samples["box_in_scene.png"])  # the photo; the box is catalogued
    box = ReferenceData(0, scorer.precompute_reference(opencv_samples["box.png"]))
    other = ReferenceData(1, scorer.precompute_reference(opencv_samples["graf1.png"]))
    true_inliers, pairs = scorer.inliers(query, box)
    false_inliers, _ = scorer.inliers(query, other)
    assert true_inliers >= 30 and pairs.shape == (true_inliers, 4)
    assert false_inliers < 12
    scores = scorer.score(query, [box, other])
    assert scores.shape == (2,) and scores.dtype == np.float32
    assert scores[0] > 0.95 and scores[1] < 0.3


def test_verifier_handles_a_textureless_reference():
    scorer = SiftRansacScorer()
    flat = np.full((200, 200, 3), 127, np.uint8)
    reference = ReferenceData(0, scorer.precompute_reference(flat))
    assert reference.arrays["points"].shape == (0, 2)
    query = scorer.prepare_query(np.random.default_rng(0).integers(0, 255, (200, 200, 3), dtype=np.uint8))
    assert scorer.score(query, [reference]).tolist() == pytest.approx([scorer.probability(0)])


def test_probability_is_monotone_in_inliers():
    scorer = SiftRansacScorer()
    values = [scorer.probability(n) for n in range(0, 100, 5)]
    assert all(a < b for a, b in zip(values, values[1:], strict=False))
    assert values[0] < 0.05 and values[-1] > 0.99


def test_vlad_embedder_ranks_real_photos_and_round_trips(tmp_path, coil_protocol):
    catalog_csv, _, test_csv = coil_protocol
    with open(catalog_csv) as handle:
        catalog = [(r["item_id"], _load(Path(r["image"]))) for r in csv.DictReader(handle)]
    with open(test_csv) as handle:
        queries = [(r["item_id"], _load(Path(r["image"]))) for r in csv.DictReader(handle)]
    embedder = RootSiftVladEmbedder(VladConfig(codebook_size=16))
    embedder.fit([image for _, image in catalog])
    references = embedder.embed([image for _, image in catalog])
    assert references.shape == (len(catalog), embedder.dim)
    assert np.allclose(np.linalg.norm(references, axis=1), 1.0, atol=1e-5)
    vectors = embedder.embed([image for _, image in queries])
    best = np.argmax(vectors @ references.T, axis=1)
    accuracy = np.mean([catalog[b][0] == item for b, (item, _) in zip(best, queries, strict=True)])
    assert accuracy >= 0.8  # 8 coil100 objects, 90-degree catalog poses
    files = embedder.save(tmp_path)
    assert sorted(files) == sorted(p.name for p in tmp_path.iterdir())
    loaded = RootSiftVladEmbedder.load(tmp_path, embedder.config())
    # saved and loaded float32 parts, the same kernels: unit rows within 8.2e-8 (bound 1e-6)
    assert np.allclose(loaded.embed([queries[0][1]]), vectors[:1], atol=1e-6)


def test_vlad_embedder_refuses_a_bad_config_and_too_few_images():
    with pytest.raises(ValueError, match="colour_weight"):
        RootSiftVladEmbedder(VladConfig(colour_weight=2.0))
    with pytest.raises(ValueError, match="at least 2 catalog images"):
        RootSiftVladEmbedder().fit([np.zeros((64, 64, 3), np.uint8)])


def test_learned_whitening_suppresses_what_varies_between_a_photo_and_its_catalog_image():
    rng = np.random.default_rng(0)
    items, dim = 40, 24
    catalog = rng.normal(size=(items, dim))  # item identity lives in every direction ...
    nuisance = np.zeros(dim)
    nuisance[:3] = 1.0  # ... but photos swing hard along three of them (lighting, clutter)
    owners = rng.integers(0, items, 400)
    photos = (
        catalog[owners]
        + rng.normal(scale=6.0, size=(400, 1)) * nuisance
        + rng.normal(scale=0.3, size=(400, dim))
    )
    pairs = np.stack([np.arange(400), owners], axis=1)
    transform = learned_whitening(
        catalog[:, :], photos[:200], pairs[:200], pre_dim=dim, out_dim=16, ridge=0.1
    )
    assert (transform.d_in, transform.d_out) == (dim, 16)

    def accuracy(project):
        c, q = project(catalog), project(photos[200:])
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        return np.mean(np.argmax(q @ c.T, axis=1) == owners[200:])

    raw = accuracy(lambda x: x - catalog.mean(axis=0))
    learned = accuracy(lambda x: transform.apply(np.ascontiguousarray(x, np.float32)))
    assert learned > 0.9 and learned > raw + 0.2
    # photos identical to their catalog images: nothing to whiten, but still a finite map
    same = learned_whitening(catalog, catalog, np.stack([np.arange(items)] * 2, axis=1), dim, 16, 0.1)
    assert np.isfinite(faiss.vector_to_array(same.A)).all()


def _coil_images(csv_path):
    with open(csv_path) as handle:
        return [(r["item_id"], _load(Path(r["image"]))) for r in csv.DictReader(handle)]


def test_vlad_learned_whitening_on_real_photos_round_trips(tmp_path, coil_protocol):
    catalog, train, test = (_coil_images(p) for p in coil_protocol)
    embedder = RootSiftVladEmbedder(VladConfig(codebook_size=16, min_training_photos=8))
    embedder.fit([image for _, image in catalog], [item for item, _ in catalog], [(i, t) for t, i in train])
    assert embedder.learned is not None and embedder.pca is None
    references = embedder.embed([image for _, image in catalog])
    assert references.shape == (len(catalog), embedder.dim) and embedder.dim <= len(catalog) + len(train) - 1
    vectors = embedder.embed([image for _, image in test])
    best = np.argmax(vectors @ references.T, axis=1)
    assert np.mean([catalog[b][0] == item for b, (item, _) in zip(best, test, strict=True)]) >= 0.8
    files = embedder.save(tmp_path)
    assert sorted(files) == sorted(p.name for p in tmp_path.iterdir()) and LEARNED_WHITENING_FILE in files
    loaded = RootSiftVladEmbedder.load(tmp_path, embedder.config())
    assert loaded.learned is not None
    assert np.allclose(loaded.embed([test[0][1]]), vectors[:1], atol=1e-5)  # measured 6e-8


def test_vlad_learned_whitening_refuses_too_few_or_unknown_training_photos(coil_protocol):
    catalog = _coil_images(coil_protocol[0])
    images, item_ids = [image for _, image in catalog], [item for item, _ in catalog]
    photo = catalog[0][1]
    with pytest.raises(ValueError, match="at least 50 training photos, got 3"):
        RootSiftVladEmbedder(VladConfig(codebook_size=16)).fit(images, item_ids, [(photo, item_ids[0])] * 3)
    with pytest.raises(ValueError, match="not in the catalog: \\['nope'\\]"):
        RootSiftVladEmbedder(VladConfig(codebook_size=16, min_training_photos=1)).fit(
            images, item_ids, [(photo, "nope")]
        )
