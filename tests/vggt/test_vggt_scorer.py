"""The ``vggt`` GeometricScorer end to end on the tiny seeded weights and real COIL-100 images."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from numerics import use_threads
from shared_data import require
from vggt_helpers import COIL100, VGGT_FIXTURE

from roboeye.backends.base import GeometricScorer, ReferenceData
from roboeye.backends.vggt_scorer import REFERENCE_ARRAY, VGGTScorer
from roboeye.bundle import sha256_file
from roboeye.models.vggt.builder import build_matcher
from roboeye.models.vggt.checkpoint import save_adapters
from roboeye.models.vggt.config import vggt_tiny
from roboeye.models.vggt.preprocess import preprocess_pad, sift_keypoints


def _img(name: str) -> np.ndarray:
    bgr = cv2.imread(str(require(COIL100 / "images") / name))
    assert bgr is not None, name
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sd = torch.load(require(VGGT_FIXTURE), weights_only=True)["state_dict"]
    path = tmp_path_factory.mktemp("vggt") / "model.pt"
    torch.save(sd, path)
    return path


@pytest.fixture(scope="module")
def scorer(ckpt: Path) -> VGGTScorer:
    use_threads(2)
    return VGGTScorer(ckpt, variant="vggt_tiny", device="cpu")


@pytest.fixture(scope="module")
def refs() -> list[np.ndarray]:
    return [_img(n) for n in ["obj5__0.jpg", "obj12__0.jpg", "obj40__180.jpg"]]


def test_preprocess_pad_geometry() -> None:
    img = np.zeros((100, 300, 3), np.uint8)
    padded, geo = preprocess_pad(img, 518)
    assert padded.shape == (3, 518, 518) and padded.dtype == np.uint8
    assert (geo.new_w, geo.new_h) == (518, round(100 * 518 / 300 / 14) * 14) == (518, 168)
    assert geo.pad_top == (518 - 168) // 2 and geo.pad_left == 0
    assert (padded[:, : geo.pad_top] == 255).all() and (padded[:, geo.pad_top + 168 :] == 255).all()
    assert (padded[:, geo.pad_top : geo.pad_top + 168] == 0).all()
    pts = geo.map_points(np.array([[0.0, 0.0], [300.0, 100.0]], np.float32))
    np.testing.assert_allclose(pts, [[0, geo.pad_top], [518, geo.pad_top + 168]], atol=1e-4)
    tall, g2 = preprocess_pad(np.zeros((300, 100, 3), np.uint8), 518)
    assert (g2.new_h, g2.new_w, g2.pad_top, g2.pad_left) == (518, 168, 0, 175)


def test_sift_keypoints_published_settings() -> None:
    img = _img("obj5__0.jpg")
    pts = sift_keypoints(img)
    assert pts.shape[1] == 2 and 0 < len(pts) <= 20
    assert np.array_equal(pts, sift_keypoints(img))  # seeded, deterministic
    assert (pts[:, 0] < img.shape[1]).all() and (pts[:, 1] < img.shape[0]).all()


def test_is_a_geometric_scorer(scorer: VGGTScorer) -> None:
    assert isinstance(scorer, GeometricScorer) and scorer.backend_id == "vggt"
    assert scorer.image_size == 70 and not scorer.model.training


@pytest.mark.numerics
def test_scores_shape_range_deterministic(scorer: VGGTScorer, refs: list[np.ndarray]) -> None:
    q = scorer.prepare_query(_img("obj5__45.jpg"))
    assert q.image.shape == (3, 70, 70) and 0 < len(q.points) <= 20
    data = [ReferenceData(i, scorer.precompute_reference(r)) for i, r in enumerate(refs)]
    assert data[0].arrays[REFERENCE_ARRAY].shape == (3, 70, 70)
    s1 = scorer.score(q, data)
    s2 = scorer.score(q, data)
    assert s1.shape == (len(refs),) and s1.dtype == np.float32
    assert ((s1 >= 0) & (s1 <= 1)).all()
    assert np.array_equal(s1, s2)
    assert np.ptp(s1) > 0  # scores depend on the reference


# Another batch size gives the matmuls other shapes, which the kernels block and round otherwise, and
# the tracker amplifies that ~10x an iteration. Over 8 queries x 2 reference sets (16 score vectors in
# [0, 1]) on torch's default and AVX2 kernels with 1 and 2 threads, batched, one-by-one and chunked
# scores differed by at most 6.4e-5 (an atol of 1e-5 once failed at 3.1e-5); BATCH_ATOL is ~4x that.
BATCH_ATOL = 2.5e-4


def _assert_same_scores(got: np.ndarray, expected: np.ndarray) -> None:
    """What a re-ranker uses: the scores it fuses agree within BATCH_ATOL, and references further apart
    than 2 * BATCH_ATOL (closer ones are a tie at this precision) keep their order."""
    np.testing.assert_allclose(got, expected, rtol=0, atol=BATCH_ATOL)
    apart = np.abs(expected[:, None] - expected[None, :]) > 2 * BATCH_ATOL
    assert apart.any()  # an order to keep
    order = np.sign(got[:, None] - got[None, :]) == np.sign(expected[:, None] - expected[None, :])
    assert order[apart].all()


@pytest.mark.numerics
def test_batched_equals_one_by_one(scorer: VGGTScorer, refs: list[np.ndarray]) -> None:
    q = scorer.prepare_query(_img("obj12__30.jpg"))
    data = [ReferenceData(i, scorer.precompute_reference(r)) for i, r in enumerate(refs)]
    batched = scorer.score(q, data)
    single = np.concatenate([scorer.score(q, [d]) for d in data])
    _assert_same_scores(batched, single)
    lazy = [ReferenceData(i, {}, load_image=lambda r=r: r) for i, r in enumerate(refs)]  # bundle-image path
    # the same batch of the same pixels: the same kernels (measured 0 on every path)
    np.testing.assert_allclose(scorer.score(q, lazy), batched, rtol=0, atol=1e-6)


@pytest.mark.numerics
def test_batch_size_chunks_match(ckpt: Path, scorer: VGGTScorer, refs: list[np.ndarray]) -> None:
    small = VGGTScorer(ckpt, variant="vggt_tiny", device="cpu", batch_size=2, store_reference_image=False)
    assert small.precompute_reference(refs[0]) == {}
    q = scorer.prepare_query(_img("obj40__200.jpg"))
    lazy = [ReferenceData(i, {}, load_image=lambda r=r: r) for i, r in enumerate(refs)]
    _assert_same_scores(small.score(q, lazy), scorer.score(q, lazy))


def test_empty_inputs(scorer: VGGTScorer, refs: list[np.ndarray]) -> None:
    q = scorer.prepare_query(_img("obj5__45.jpg"))
    assert scorer.score(q, []).shape == (0,)
    blank = scorer.prepare_query(np.full((64, 64, 3), 128, np.uint8))  # flat image: no SIFT keypoint
    assert len(blank.points) == 0
    out = scorer.score(blank, [ReferenceData(0, scorer.precompute_reference(refs[0]))])
    assert out.tolist() == [0.0]


def test_config_records_checksums(
    ckpt: Path, scorer: VGGTScorer, tmp_path: Path, refs: list[np.ndarray]
) -> None:
    cfg = scorer.config()
    assert cfg["backend_id"] == "vggt" and cfg["checkpoint_sha256"] == sha256_file(ckpt)
    assert cfg["adapters_sha256"] is None and cfg["variant"] == "vggt_tiny"
    model = build_matcher(vggt_tiny(adapters=True), ckpt)
    adapters = tmp_path / "adapters.pt"
    save_adapters(model, adapters)
    with_ad = VGGTScorer(ckpt, adapters=adapters, variant="vggt_tiny", device="cpu")
    assert with_ad.config()["adapters_sha256"] == sha256_file(adapters)
    q = with_ad.prepare_query(_img("obj5__45.jpg"))
    data = [ReferenceData(i, with_ad.precompute_reference(r)) for i, r in enumerate(refs[:2])]
    s = with_ad.score(q, data)
    assert np.array_equal(s, with_ad.score(q, data))
    # adapters change the scores far beyond float noise (by 0.04 to 0.16 over kernel paths and threads)
    assert np.abs(s - scorer.score(q, data)).max() > 1e-2
