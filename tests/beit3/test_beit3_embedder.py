"""The beit3 GlobalEmbedder backend on tiny weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from beit3_helpers import needs_shared, pos_table_atol, tiny_model
from PIL import Image

from roboeye.backends.beit3_embedder import Beit3Embedder, file_sha256, preprocess
from roboeye.errors import BundleError, CheckpointError, InvalidInputError
from roboeye.models.beit3 import Beit3MultiViewHead, load_checkpoint_into


def _images(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    sizes = [(40, 56), (32, 32), (64, 48), (17, 90)]
    return [rng.integers(0, 256, size=(*sizes[i % 4], 3), dtype=np.uint8) for i in range(n)]


@pytest.fixture()
def tiny_checkpoint(tmp_path: Path, fixture: dict) -> Path:
    path = tmp_path / "beit3_tiny.pth"
    torch.save({"model": fixture["state_dict"]}, path)
    return path


def test_preprocess_matches_official_transform() -> None:
    img = _images(1)[0]
    x = preprocess([img], 32)
    assert x.shape == (1, 3, 32, 32) and x.dtype == torch.float32
    resized = np.asarray(Image.fromarray(img).resize((32, 32), Image.Resampling.BICUBIC)).astype(np.float32)
    expect = torch.from_numpy((resized / 255.0 - 0.5) / 0.5).permute(2, 0, 1)
    assert torch.allclose(x[0], expect, atol=1e-6)
    with pytest.raises(InvalidInputError, match=r"image 0: expected an RGB uint8 array.*float32"):
        preprocess([img.astype(np.float32)], 32)
    with pytest.raises(InvalidInputError, match=r"shape \(8, 8\)"):
        preprocess([np.zeros((8, 8), np.uint8)], 32)


@pytest.mark.numerics
@needs_shared
def test_embedder_end_to_end(tiny_checkpoint: Path, fixture: dict, tmp_path: Path) -> None:
    emb = Beit3Embedder(tiny_checkpoint, variant="beit3_tiny_patch16_32", batch_size=3)
    assert emb.backend_id == "beit3" and emb.dim == 64
    images = _images(5)
    out = emb.embed(images)
    assert out.shape == (5, 64) and out.dtype == np.float32
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    # Same as the model on the official transform, and batching does not change the result: 64-d
    # unit vectors, batched vs one by one within 1.4e-7 on every kernel path and thread count.
    model = tiny_model(fixture)
    load_checkpoint_into(model, {"model": fixture["state_dict"]})
    with torch.no_grad():
        ref = model(preprocess(images, 32)).embedding.numpy()
    assert np.abs(out - ref).max() < 1e-5
    assert np.abs(emb.embed(images[:1]) - out[:1]).max() < 1e-5
    assert emb.embed([]).shape == (0, 64)
    fused = emb.embed_views(images[:3])
    assert fused.shape == (64,) and abs(np.linalg.norm(fused) - 1) < 1e-5
    assert np.allclose(fused, emb.fuse_views(out[:3]), atol=1e-6)

    cfg = emb.config()
    assert cfg["checkpoint_sha256"] == file_sha256(tiny_checkpoint)
    assert (cfg["variant"], cfg["pooling"], cfg["img_size"]) == ("beit3_tiny_patch16_32", "cls", 32)
    json.dumps(cfg)  # JSON-serialisable

    bundle = tmp_path / "bundle"
    assert emb.save(bundle) == ["beit3_embedder.json"]
    again = Beit3Embedder.load(bundle, cfg)
    assert np.array_equal(again.embed(images), out)

    with pytest.raises(BundleError, match="pooling"):
        Beit3Embedder.load(bundle, {**cfg, "pooling": "mean_patch"})
    with pytest.raises(BundleError, match="missing"):
        Beit3Embedder.load(tmp_path / "empty", cfg)


@needs_shared
def test_embedder_refuses_changed_checkpoint(tiny_checkpoint: Path, fixture: dict, tmp_path: Path) -> None:
    emb = Beit3Embedder(tiny_checkpoint, variant="beit3_tiny_patch16_32")
    bundle = tmp_path / "bundle"
    emb.save(bundle)
    sd = dict(fixture["state_dict"])
    sd["vision_head.weight"] = sd["vision_head.weight"] * 2
    torch.save({"model": sd}, tiny_checkpoint)  # same path, other weights
    with pytest.raises(CheckpointError, match="sha256 .* expected .*another checkpoint"):
        Beit3Embedder.load(bundle, emb.config())
    tiny_checkpoint.unlink()
    with pytest.raises(CheckpointError, match="not found"):
        Beit3Embedder.load(bundle, emb.config())


@needs_shared
def test_embedder_pooling_interp_and_bad_checkpoint(fixture: dict, tmp_path: Path) -> None:
    sd = dict(fixture["state_dict"])
    path = tmp_path / "ckpt.pth"
    torch.save({"module": sd}, path)
    emb48 = Beit3Embedder(path, variant="beit3_tiny_patch16_32", img_size=48)
    table = emb48.model.beit3.encoder.embed_positions.weight
    expected = fixture["pos_interp"]["embed_positions_A_weight"]
    torch.testing.assert_close(table, expected, rtol=0, atol=pos_table_atol(expected))
    # mean_patch needs fc_norm, which a BEiT-3 retrieval checkpoint does not have.
    with pytest.raises(CheckpointError, match=r"missing keys: fc_norm\.bias, fc_norm\.weight"):
        Beit3Embedder(path, variant="beit3_tiny_patch16_32", pooling="mean_patch")
    sd_pick1 = {**sd, "fc_norm.weight": torch.ones(64) * 2, "fc_norm.bias": torch.zeros(64)}
    torch.save({"model": sd_pick1}, path)
    mean_emb = Beit3Embedder(path, variant="beit3_tiny_patch16_32", pooling="mean_patch")
    out = mean_emb.embed(_images(2))
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    with pytest.raises(CheckpointError, match="cannot read"):
        (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
        Beit3Embedder(tmp_path / "junk.pth", variant="beit3_tiny_patch16_32")


@needs_shared
def test_embedder_mlp_fusion(fixture: dict, tmp_path: Path) -> None:
    torch.manual_seed(3)
    head = Beit3MultiViewHead(dim=64, num_views=3)
    sd = {k: v for k, v in fixture["state_dict"].items() if k != "vision_head.weight"}
    sd.update(head.state_dict())
    path = tmp_path / "armbench3t1.pth"
    torch.save({"model": sd}, path)
    emb = Beit3Embedder(path, variant="beit3_tiny_patch16_32", fusion="mlp")
    views = _images(3, seed=1)
    fused = emb.embed_views(views)
    assert fused.shape == (64,) and abs(np.linalg.norm(fused) - 1) < 1e-5
    model = tiny_model(fixture)
    load_checkpoint_into(model, {"model": fixture["state_dict"]})
    with torch.no_grad():
        cls = model(preprocess(views, 32)).encoder_out[:, 0]
        expect = torch.nn.functional.normalize(head(cls.unsqueeze(0))[0], dim=-1).numpy()
        ref_expect = torch.nn.functional.normalize(head.forward_reference(cls), dim=-1).numpy()
    # the embedder against the same head written out: 64-d unit vectors, float32 rounding only
    assert np.abs(fused - expect).max() < 1e-5
    assert np.abs(emb.embed(views) - ref_expect).max() < 1e-5
    with pytest.raises(InvalidInputError, match="trained on 3 views, got 2"):
        emb.embed_views(views[:2])
    with pytest.raises(InvalidInputError, match="embed_views"):
        emb.fuse_views(emb.embed(views))
    # A checkpoint without the fusion head cannot be used for fusion="mlp".
    torch.save({"model": fixture["state_dict"]}, path)
    with pytest.raises(CheckpointError, match=r"missing keys: head\.dense1\.bias"):
        Beit3Embedder(path, variant="beit3_tiny_patch16_32", fusion="mlp")
