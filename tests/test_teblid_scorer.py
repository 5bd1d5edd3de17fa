"""The ``teblid`` geometric backend: ORB or SIFT keypoints, TEBLID descriptors, Hamming matches, MAGSAC++."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from shared_data import require_datasets

import roboeye_cli.main as cli
from indexer.evaluate import local_engine
from roboeye.answers import IdentifyRequest, RerankPolicy
from roboeye.backends import ReferenceData, scorer_class
from roboeye.backends.teblid_scorer import TeblidConfig, TeblidScorer
from roboeye.errors import InvalidInputError, OptionError
from roboeye.images import ImageLimits, decode_image

H_TRUE = np.array([[0.9, 0.08, 30.0], [-0.05, 0.95, 20.0], [1e-4, -5e-5, 1.0]])


@pytest.fixture(scope="module")
def samples() -> dict[str, np.ndarray]:
    root = require_datasets() / "opencv_samples" / "images"
    names = ("box.png", "box_in_scene.png", "graf1.png")
    return {name: decode_image((root / name).read_bytes(), ImageLimits()) for name in names}


@pytest.fixture(scope="module", params=["orb", "sift"])
def scorer(request: pytest.FixtureRequest) -> TeblidScorer:
    return TeblidScorer.from_options({"keypoints": request.param})


def test_registered_and_bad_values_refused() -> None:
    assert scorer_class("teblid") is TeblidScorer
    with pytest.raises(OptionError, match="keypoints must be one of"):
        TeblidConfig(keypoints="surf")  # type: ignore[arg-type]
    with pytest.raises(OptionError, match="bits must be one of"):
        TeblidScorer.from_options({"bits": 128})
    with pytest.raises(OptionError, match=r"ratio must be in \(0, 1\]"):
        TeblidScorer.from_options({"ratio": 1.5})
    with pytest.raises(OptionError, match="no option max_keypoint; known:"):
        TeblidScorer.from_config({"max_keypoint": 10})  # a recorded config is checked too


def test_the_box_is_found_in_clutter_and_not_in_another_picture(scorer: TeblidScorer, samples) -> None:
    query = scorer.prepare_query(samples["box_in_scene.png"])  # the photo; the box is catalogued
    box = ReferenceData(0, scorer.precompute_reference(samples["box.png"]))
    other = ReferenceData(1, scorer.precompute_reference(samples["graf1.png"]))
    n_box, _ = scorer.inliers(query, box)
    n_other, _ = scorer.inliers(query, other)
    assert n_box >= 25 and n_other <= 8, (n_box, n_other)
    p_box, p_other = scorer.score(query, [box, other])
    assert p_box > 0.8 and p_other < 0.1


def test_inliers_follow_a_known_homography(scorer: TeblidScorer, samples) -> None:
    reference = samples["graf1.png"]
    h, w = reference.shape[:2]
    warped = cv2.warpPerspective(reference, H_TRUE, (w, h), borderValue=(255, 255, 255))
    count, pairs = scorer.inliers(
        scorer.prepare_query(warped), ReferenceData(0, scorer.precompute_reference(reference))
    )
    assert count >= 100, count
    # both images have the same size, so both frames are scaled by s: query = S H S^-1 reference
    s = scorer.cfg.long_side / max(h, w)
    scale = np.diag([s, s, 1.0])
    in_frame = scale @ H_TRUE @ np.linalg.inv(scale)
    projected = cv2.perspectiveTransform(pairs[:, None, 2:].astype(np.float64), in_frame)[:, 0]
    assert np.median(np.linalg.norm(projected - pairs[:, :2], axis=1)) < 2.0


def test_features_stored_per_reference_and_scored_from_pixels_alike(scorer: TeblidScorer, samples) -> None:
    arrays = scorer.precompute_reference(samples["box.png"])
    assert set(arrays) == {"points", "descriptors"}
    n = len(arrays["points"])
    assert 0 < n <= scorer.cfg.max_keypoints
    assert arrays["points"].shape == (n, 2) and arrays["points"].dtype == np.float32
    assert arrays["descriptors"].shape == (n, 32) and arrays["descriptors"].dtype == np.uint8
    query = scorer.prepare_query(samples["box_in_scene.png"])
    stored, pixels = ReferenceData(0, arrays), ReferenceData(1, {}, load_image=lambda: samples["box.png"])
    assert scorer.score(query, [stored, pixels]).tolist() == pytest.approx(
        [scorer.score(query, [stored])[0]] * 2
    )
    blank = scorer.prepare_query(np.full((200, 300, 3), 255, np.uint8))  # no keypoints: no evidence
    assert len(blank.points) == 0
    assert scorer.score(blank, [stored]).tolist() == [pytest.approx(scorer.probability(0))]


def test_512_bit_descriptors_and_mismatched_references_refused(samples) -> None:
    wide = TeblidScorer.from_options({"bits": 512})
    arrays = wide.precompute_reference(samples["box.png"])
    assert arrays["descriptors"].shape[1] == 64
    narrow = TeblidScorer()
    query = narrow.prepare_query(samples["box_in_scene.png"])
    with pytest.raises(InvalidInputError, match=r"expected uint8 \(N, 32\)"):
        narrow.score(query, [ReferenceData(3, arrays)])  # indexed with 512 bits, scored with 256
    floats = {**arrays, "descriptors": arrays["descriptors"][:, :32].astype(np.float32)}
    with pytest.raises(InvalidInputError, match="reference 4: teblid descriptors float32"):
        narrow.score(query, [ReferenceData(4, floats)])
    with pytest.raises(InvalidInputError, match="reference 5 has no teblid features and no image"):
        narrow.score(query, [ReferenceData(5, {})])
    with pytest.raises(InvalidInputError, match="expected an RGB uint8 array"):
        narrow.prepare_query(np.zeros((20, 20), np.uint8))


def test_config_round_trips() -> None:
    scorer = TeblidScorer.from_options({"keypoints": "sift", "max_keypoints": 800, "ratio": 0.75})
    again = TeblidScorer.from_config(scorer.config())
    assert again.cfg == scorer.cfg and again.config() == scorer.config()


def test_a_teblid_bundle_reranks_through_the_engine(tmp_path: Path, coil_protocol) -> None:
    catalog, _, test_queries = coil_protocol
    args = ["index", "build", "--catalog", str(catalog), "--out", str(tmp_path), "--scorer", "teblid",
            "--scorer-option", "max_keypoints=500", "--pool-size", "4", "--text-reader", "none"]  # fmt: skip
    assert cli.main(args) == 0
    engine = local_engine(tmp_path)
    assert engine.catalog.manifest.content.scorer.config["max_keypoints"] == 500
    _, item, query = test_queries.read_text().splitlines()[1].split(",")
    answer = engine.identify(IdentifyRequest(views=[Path(query).read_bytes()], policy=RerankPolicy.ALWAYS))
    verified = [m for m in answer.matches if m.geometric_score is not None]  # the K references' items
    assert answer.reranked and verified and all(0.0 <= m.geometric_score <= 1.0 for m in verified)
    assert max(verified, key=lambda m: m.geometric_score).item_id == item
