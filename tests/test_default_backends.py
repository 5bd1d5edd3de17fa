"""The weight-free default backends on real photos (../shared/datasets)."""

import csv
from pathlib import Path

import numpy as np
import pytest
from shared_data import require_datasets

from roboeye.backends import ReferenceData, RootSiftVladEmbedder, SiftRansacScorer
from roboeye.backends.rootsift_vlad import VladConfig
from roboeye.images import ImageLimits, decode_image


def _load(path):
    return decode_image(path.read_bytes(), ImageLimits())


@pytest.fixture(scope="module")
def opencv_samples():
    root = require_datasets() / "opencv_samples" / "images"
    return {name: _load(root / name) for name in ["box.png", "box_in_scene.png", "graf1.png", "graf3.png"]}


def test_verifier_finds_the_box_in_clutter_and_not_elsewhere(opencv_samples):
    scorer = SiftRansacScorer()
    query = scorer.prepare_query(opencv_samples["box.png"])
    scene = ReferenceData(0, scorer.precompute_reference(opencv_samples["box_in_scene.png"]))
    other = ReferenceData(1, scorer.precompute_reference(opencv_samples["graf1.png"]))
    true_inliers, pairs = scorer.inliers(query, scene)
    false_inliers, _ = scorer.inliers(query, other)
    assert true_inliers >= 30 and pairs.shape == (true_inliers, 4)
    assert false_inliers < 12
    scores = scorer.score(query, [scene, other])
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
    assert np.allclose(loaded.embed([queries[0][1]]), vectors[:1], atol=1e-6)


def test_vlad_embedder_refuses_a_bad_config_and_too_few_images():
    with pytest.raises(ValueError, match="colour_weight"):
        RootSiftVladEmbedder(VladConfig(colour_weight=2.0))
    with pytest.raises(ValueError, match="at least 2 catalog images"):
        RootSiftVladEmbedder().fit([np.zeros((64, 64, 3), np.uint8)])
