"""Inliers weighted by how much of the reference they cover (roboeye/backends/verification.py)."""

from dataclasses import asdict

import numpy as np
import pytest
from shared_data import require_datasets

from roboeye.backends import ReferenceData, SiftRansacScorer
from roboeye.backends.sift_ransac import SiftRansacConfig
from roboeye.backends.verification import homography_inliers, hull_area, reference_coverage
from roboeye.errors import OptionError
from roboeye.images import ImageLimits, decode_image

SQUARE = np.array([[0, 0], [100, 0], [100, 100], [0, 100], [50, 50]], np.float32)


def test_coverage_is_the_inlier_hulls_share_of_the_reference_hull():
    assert hull_area(SQUARE) == pytest.approx(10_000)
    assert hull_area(SQUARE[:2]) == 0.0
    assert reference_coverage(SQUARE, SQUARE) == pytest.approx(1.0)
    assert reference_coverage(SQUARE * 0.5, SQUARE) == pytest.approx(0.25)
    assert reference_coverage(SQUARE[:2], SQUARE) == 0.0  # collinear inliers cover nothing
    assert reference_coverage(SQUARE, SQUARE[:2]) == 0.0  # a reference without a hull


def test_a_match_of_part_of_the_reference_counts_for_less_than_one_of_all_of_it():
    root = require_datasets() / "opencv_samples" / "images"
    box = decode_image((root / "box.png").read_bytes(), ImageLimits())
    scene = decode_image((root / "box_in_scene.png").read_bytes(), ImageLimits())
    h, w = box.shape[:2]
    corner = np.full_like(box, 255)
    corner[: h // 2, : w // 2] = box[: h // 2, : w // 2]  # the box's top-left quarter on a blank card
    scorer, plain = SiftRansacScorer(), SiftRansacScorer(SiftRansacConfig(coverage_power=0.0))
    catalog_image = ReferenceData(0, scorer.precompute_reference(box))
    whole, part = scorer.prepare_query(scene), scorer.prepare_query(corner)

    def coverage(query):
        count, pairs = scorer.inliers(query, catalog_image)
        return count, reference_coverage(pairs[:, 2:], catalog_image.arrays["points"])

    (n_whole, c_whole), (n_part, c_part) = coverage(whole), coverage(part)
    assert n_whole >= 20 and n_part >= 20
    assert c_whole > 0.5 and c_part < 0.35
    assert scorer.weighted_inliers(part, catalog_image) == pytest.approx(n_part * c_part**0.5)
    assert plain.weighted_inliers(part, catalog_image) == n_part


def test_coverage_power_defaults_and_old_bundles_keep_the_count_alone():
    assert SiftRansacScorer.from_options({}).cfg.coverage_power == 0.5
    recorded = asdict(SiftRansacConfig())
    assert SiftRansacScorer.from_config(recorded).cfg == SiftRansacConfig()
    del recorded["coverage_power"]  # a bundle built before the option existed
    assert SiftRansacScorer.from_config(recorded).cfg.coverage_power == 0.0
    with pytest.raises(OptionError, match="coverage_power must be >= 0"):
        SiftRansacScorer.from_options({"coverage_power": -1.0})


def test_the_item_outline_is_where_the_reference_lies_in_the_view_in_its_pixels():
    root = require_datasets() / "opencv_samples" / "images"
    box = decode_image((root / "box.png").read_bytes(), ImageLimits())
    h, w = box.shape[:2]
    view = np.full((2 * h, 3 * w, 3), 255, np.uint8)  # the box on the right of a wide blank view
    view[h // 2 : h // 2 + h, 2 * w :] = box
    scorer = SiftRansacScorer()
    reference = ReferenceData(0, scorer.precompute_reference(box))
    outline = scorer.item_outline(scorer.prepare_query(view), reference, view.shape[:2])
    assert outline is not None
    x0, y0 = outline.min(axis=0)
    x1, y1 = outline.max(axis=0)
    # the reference's keypoint hull sits inside its image, so the outline lies within the pasted box
    # (a few px of keypoint scale and homography fit to spare) and covers most of it
    assert x0 >= 2 * w - 4 and x1 <= 3 * w + 4 and y0 >= h // 2 - 4 and y1 <= h // 2 + h + 4
    assert hull_area(outline) > 0.6 * h * w
    blank = np.full_like(view, 255)
    assert scorer.item_outline(scorer.prepare_query(blank), reference, blank.shape[:2]) is None


def test_fewer_than_four_matches_give_no_inliers_whatever_min_matches_allows():
    """A homography needs 4 matches: with ``min_matches`` below that, a view with fewer good
    matches scores as 0 inliers instead of OpenCV refusing the sample (a 16 px crop has a handful)."""
    points = np.array([[0, 0], [10, 0], [0, 10]], np.float32)
    count, pairs = homography_inliers(points, points + 5, 6.0)
    assert count == 0 and pairs.shape == (0, 4)
    root = require_datasets() / "opencv_samples" / "images"
    box = decode_image((root / "box.png").read_bytes(), ImageLimits())
    scorer = SiftRansacScorer(SiftRansacConfig(min_matches=1))
    reference = ReferenceData(0, scorer.precompute_reference(box))
    tiny = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    scores = scorer.score(scorer.prepare_query(tiny), [reference])
    assert scores.tolist() == [pytest.approx(scorer.probability(0))]
