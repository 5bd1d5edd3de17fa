"""BEiT-3 vision tower: parity with the official code, checkpoint keys, strict loading, heads, backend."""

from __future__ import annotations

import ast
import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from shared_data import SHARED

from roboeye.backends.beit3_embedder import Beit3Embedder, file_sha256, preprocess
from roboeye.errors import BundleError, CheckpointError, InvalidInputError
from roboeye.models.beit3 import (
    LANGUAGE_ONLY_PATTERNS,
    Beit3Config,
    Beit3MultiViewHead,
    Beit3Retrieval,
    checkpoint_filter_fn,
    create_model,
    load_checkpoint_into,
    resize_pos_table,
    to_checkpoint_key,
)
from roboeye.models.beit3_parity import compare_to_fixture
from roboeye_cli.main import main as roboeye_main

torch.set_num_threads(2)

FIXTURE = SHARED / "fixtures" / "beit3_tiny.pt"
KEYS_DIR = SHARED / "fixtures" / "keys"
needs_shared = pytest.mark.skipif(not FIXTURE.exists(), reason=f"shared fixtures not found at {SHARED}")


@pytest.fixture(scope="module")
def fixture() -> dict:
    return torch.load(FIXTURE, map_location="cpu", weights_only=True)


def _read_tsv(name: str) -> list[dict[str, str]]:
    with open(KEYS_DIR / name, newline="") as f:
        return list(csv.DictReader(f, delimiter="\t"))


def _shape(text: str) -> tuple[int, ...]:
    return tuple(ast.literal_eval(text))


def _tiny_model(fixture: dict, **overrides) -> Beit3Retrieval:
    return Beit3Retrieval(Beit3Config.from_official(fixture["config"], **overrides)).eval()


# ---------------------------------------------------------------------------------------------------
# Parity with the official implementation
# ---------------------------------------------------------------------------------------------------


@needs_shared
def test_parity_against_official_fixture(fixture: dict) -> None:
    rows = {r.name: r for r in compare_to_fixture(fixture)}
    expected = {"encoder_out", "cls", "cls_normalized", "pos_interp.table", "pos_interp.encoder_out"}
    assert expected <= rows.keys()
    assert {f"intermediates.{k}" for k in fixture["intermediates"]} <= rows.keys()
    for name, row in rows.items():
        assert row.max_abs_diff <= row.atol, f"{name}: {row.max_abs_diff:.3e} > {row.atol:.0e}"
    assert rows["cls_normalized"].atol == 1e-6
    assert rows["encoder_out"].atol == 1e-5


@needs_shared
def test_position_offset_and_interpolation_matter(fixture: dict) -> None:
    """Negative controls: the checks above would catch a wrong fairseq offset or a wrong resize."""
    model = _tiny_model(fixture, pos_offset=0)
    table = fixture["state_dict"]["beit3.encoder.embed_positions.A.weight"]
    sd = dict(fixture["state_dict"])
    sd["beit3.encoder.embed_positions.A.weight"] = table[:5]  # rows the offset-0 model expects
    load_checkpoint_into(model, {"model": sd})
    with torch.no_grad():
        out = model(fixture["input"]).encoder_out
    assert (out - fixture["encoder_out"]).abs().max() > 1e-2

    ours = resize_pos_table(table, 9)
    assert torch.equal(ours[:3], table[:3])
    assert (ours - fixture["pos_interp"]["embed_positions_A_weight"]).abs().max() < 1e-6
    corners = torch.nn.functional.interpolate(
        table[3:].reshape(1, 2, 2, -1).permute(0, 3, 1, 2), size=(3, 3), mode="bicubic", align_corners=True
    )
    corners = corners.permute(0, 2, 3, 1).reshape(9, -1)
    assert (corners - fixture["pos_interp"]["embed_positions_A_weight"][3:]).abs().max() > 1e-2


def test_parity_cli_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert roboeye_main(["parity", "beit3", "--fixture", str(tmp_path / "absent.pt")]) == 2
    if not FIXTURE.exists():
        pytest.skip(f"shared fixtures not found at {SHARED}")
    assert roboeye_main(["parity", "beit3", "--fixture", str(FIXTURE)]) == 0
    printed = capsys.readouterr().out
    assert "pos_interp.encoder_out" in printed and "parity ok" in printed
    # A corrupted fixture must fail the check.
    bad = torch.load(FIXTURE, map_location="cpu", weights_only=True)
    bad["encoder_out"] = bad["encoder_out"] + 1e-3
    torch.save(bad, tmp_path / "bad.pt")
    assert roboeye_main(["parity", "beit3", "--fixture", str(tmp_path / "bad.pt")]) == 1
    assert "FAIL" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------------
# Full-size keys on the meta device
# ---------------------------------------------------------------------------------------------------


@needs_shared
def test_base_model_on_meta_has_exactly_the_vision_path_keys() -> None:
    rows = _read_tsv("beit3_base_state_dict_keys.tsv")
    want = {r["key"]: _shape(r["shape"]) for r in rows if r["vision_path"].startswith("yes")}
    assert len(want) == 246
    with torch.device("meta"):
        model = create_model("beit3_base_patch16_224")
    ours = {
        to_checkpoint_key(k): tuple(v.shape) for k, v in model.state_dict().items() if k.startswith("beit3.")
    }
    assert ours == want
    assert tuple(model.vision_head.weight.shape) == (768, 768)
    # The forward key map sends every checkpoint key back onto our names (no leftover ".A.").
    mapped = checkpoint_filter_fn({"model": {r["key"]: torch.empty(0) for r in rows}})
    assert set(mapped) == {k for k in model.state_dict() if k.startswith("beit3.")}


@needs_shared
def test_multiview_head_keys_match_roboeye() -> None:
    rows = _read_tsv("roboeye_heads_keys.tsv")
    want = {
        r["key"]: _shape(r["shape"])
        for r in rows
        if r["key"].startswith(("vision_pooler_", "head.", "ref_vision_pooler."))
    }
    with torch.device("meta"):
        head = Beit3MultiViewHead(dim=768, num_views=3)
    assert {k: tuple(v.shape) for k, v in head.state_dict().items()} == want
    fc = {r["key"]: _shape(r["shape"]) for r in rows if r["key"].startswith("fc_norm.")}
    with torch.device("meta"):
        pick1 = create_model("beit3_base_patch16_224", pooling="mean_patch")
    assert {k: tuple(v.shape) for k, v in pick1.state_dict().items() if k.startswith("fc_norm.")} == fc
    assert pick1.vision_head is None


# ---------------------------------------------------------------------------------------------------
# Key map and strict loading
# ---------------------------------------------------------------------------------------------------


def _synthetic_checkpoint(model: Beit3Retrieval) -> dict[str, torch.Tensor]:
    """Official-style names for every model key plus the language-only keys the loader must ignore."""
    sd = {to_checkpoint_key(k): torch.randn_like(v) for k, v in model.state_dict().items()}
    c = model.cfg.embed_dim
    sd.update(
        {
            "logit_scale": torch.tensor(2.0),
            "beit3.text_embed.weight": torch.zeros(10, c),
            "beit3.vision_embed.mask_token": torch.zeros(1, 1, c),
            "beit3.encoder.embed_positions.B.weight": torch.zeros(12, c),
            "beit3.encoder.layers.0.self_attn.q_proj.B.weight": torch.zeros(c, c),
            "beit3.encoder.layers.0.ffn.B.fc1.bias": torch.zeros(model.cfg.ffn_dim),
            "beit3.encoder.layer_norm.B.weight": torch.zeros(c),
            "language_head.weight": torch.zeros(c, c),
        }
    )
    return sd


def test_key_map_on_synthetic_state_dict() -> None:
    model = create_model("beit3_tiny_patch16_32", seed=0)
    sd = _synthetic_checkpoint(model)
    assert "beit3.encoder.layers.1.ffn.A.ffn_layernorm.weight" in sd
    assert "beit3.encoder.layer_norm.A.bias" in sd
    for wrapper in ({"model": sd}, {"module": sd}, {"model": {f"module.{k}": v for k, v in sd.items()}}):
        out = checkpoint_filter_fn(wrapper, model)
        assert set(out) == set(model.state_dict())
        assert torch.equal(
            out["beit3.encoder.layers.0.self_attn.q_proj.weight"],
            sd["beit3.encoder.layers.0.self_attn.q_proj.A.weight"],
        )
    assert to_checkpoint_key("beit3.encoder.layers.3.ffn.ffn_layernorm.bias") == (
        "beit3.encoder.layers.3.ffn.A.ffn_layernorm.bias"
    )
    assert to_checkpoint_key("beit3.encoder.layers.0.self_attn_layer_norm.weight") == (
        "beit3.encoder.layers.0.self_attn_layer_norm.A.weight"
    )
    assert to_checkpoint_key("vision_head.weight") == "vision_head.weight"
    assert len(LANGUAGE_ONLY_PATTERNS) >= 5
    # The loaded values are the synthetic ones.
    load_checkpoint_into(model, {"model": sd})
    assert torch.equal(model.beit3.encoder.layer_norm.weight, sd["beit3.encoder.layer_norm.A.weight"])


def test_strict_load_missing_key_is_named() -> None:
    model = create_model("beit3_tiny_patch16_32", seed=0)
    sd = _synthetic_checkpoint(model)
    del sd["beit3.encoder.layers.1.self_attn.k_proj.A.bias"]
    with pytest.raises(
        CheckpointError, match=r"missing keys: beit3\.encoder\.layers\.1\.self_attn\.k_proj\.A\.bias"
    ):
        load_checkpoint_into(model, {"model": sd})


def test_strict_load_unexpected_key_is_named() -> None:
    model = create_model("beit3_tiny_patch16_32", seed=0)
    sd = _synthetic_checkpoint(model)
    sd["beit3.encoder.layers.0.self_attn.extra_proj.A.weight"] = torch.zeros(3)
    with pytest.raises(
        CheckpointError, match=r"unexpected keys: beit3\.encoder\.layers\.0\.self_attn\.extra_proj"
    ):
        load_checkpoint_into(model, {"model": sd})


def test_strict_load_wrong_shape_is_named() -> None:
    model = create_model("beit3_tiny_patch16_32", seed=0)
    sd = _synthetic_checkpoint(model)
    sd["beit3.encoder.layers.0.ffn.A.fc1.weight"] = torch.zeros(100, 64)
    with pytest.raises(
        CheckpointError, match=r"ffn\.A\.fc1\.weight \(checkpoint \(100, 64\), model \(128, 64\)\)"
    ):
        load_checkpoint_into(model, {"model": sd})


def test_strict_load_missing_head_and_allow_missing() -> None:
    model = create_model("beit3_tiny_patch16_32", seed=0)
    sd = _synthetic_checkpoint(model)
    del sd["vision_head.weight"]
    with pytest.raises(CheckpointError, match=r"vision_head\.weight"):
        load_checkpoint_into(model, {"model": sd})
    assert load_checkpoint_into(model, {"model": sd}, allow_missing=[r"^vision_head\."]) == [
        "vision_head.weight"
    ]


def test_non_square_position_table_is_refused() -> None:
    with pytest.raises(CheckpointError, match="cannot be resized"):
        resize_pos_table(torch.zeros(3 + 6, 8), 9)


# ---------------------------------------------------------------------------------------------------
# Config, pooling, multi-view head
# ---------------------------------------------------------------------------------------------------


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="pooling"):
        Beit3Config(pooling="max")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"embed_dim \(100\).*num_heads \(12\)"):
        Beit3Config(embed_dim=100)
    with pytest.raises(ValueError, match="deepnorm"):
        Beit3Config.from_official(
            {"img_size": 32, "patch_size": 16, "encoder_embed_dim": 64, "encoder_layers": 2,
             "encoder_attention_heads": 4, "encoder_ffn_embed_dim": 128, "deepnorm": True}
        )  # fmt: skip
    model = create_model("beit3_tiny_patch16_32", seed=0)
    with pytest.raises(ValueError, match="expected 32x32 input, got 48x48"):
        model(torch.zeros(1, 3, 48, 48))


def test_pooling_modes() -> None:
    torch.manual_seed(0)
    images = torch.randn(3, 3, 32, 32)
    cls_model = create_model("beit3_tiny_patch16_32", seed=0).eval()
    mean_model = create_model("beit3_tiny_patch16_32", seed=0, pooling="mean_patch").eval()
    with torch.no_grad():
        mean_model.fc_norm.weight.normal_()
        mean_model.fc_norm.bias.normal_()
        a, b = cls_model(images), mean_model(images)
    assert torch.equal(a.encoder_out, b.encoder_out)  # same seed, same tower
    assert torch.allclose(a.pooled, a.encoder_out[:, 0] @ cls_model.vision_head.weight.T, atol=1e-6)
    expect = torch.nn.functional.layer_norm(
        b.encoder_out[:, 1:].mean(1), (64,), mean_model.fc_norm.weight, mean_model.fc_norm.bias, 1e-5
    )
    assert torch.allclose(b.pooled, expect, atol=1e-6)
    for out in (a, b):
        assert out.embedding.shape == (3, 64)
        assert torch.allclose(out.embedding.norm(dim=-1), torch.ones(3), atol=1e-6)
    assert not torch.allclose(a.embedding, b.embedding, atol=1e-2)


def test_multiview_head_forward() -> None:
    torch.manual_seed(0)
    head = Beit3MultiViewHead(dim=8, num_views=3).eval()
    cls = torch.randn(2, 3, 8)
    with torch.no_grad():
        out = head(cls)
        pooled = [torch.tanh(getattr(head, f"vision_pooler_{i}").dense(
            torch.nn.functional.layer_norm(cls[:, i], (8,)))) for i in range(3)]  # fmt: skip
        h = head.head
        x = torch.cat(pooled, -1)
        x = h.dense1(torch.nn.functional.layer_norm(x, (24,)))
        expect = h.dense2(torch.nn.functional.gelu(torch.nn.functional.layer_norm(x, (24,))))
    assert out.shape == (2, 8)
    assert torch.allclose(out, expect, atol=1e-6)
    assert head.forward_reference(cls[:, 0]).shape == (2, 8)
    with pytest.raises(ValueError, match=r"\(B, 3, C\), got \(2, 2, 8\)"):
        head(cls[:, :2])


def test_seeded_tiny_variant_is_reproducible() -> None:
    a = create_model("beit3_tiny_patch16_32", seed=7).state_dict()
    b = create_model("beit3_tiny_patch16_32", seed=7).state_dict()
    c = create_model("beit3_tiny_patch16_32", seed=8).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(
        a["beit3.encoder.embed_positions.weight"], c["beit3.encoder.embed_positions.weight"]
    )
    with pytest.raises(ValueError, match="unknown BEiT-3 variant 'nope'"):
        create_model("nope")


# ---------------------------------------------------------------------------------------------------
# The beit3 GlobalEmbedder backend on tiny weights
# ---------------------------------------------------------------------------------------------------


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


@needs_shared
def test_embedder_end_to_end(tiny_checkpoint: Path, fixture: dict, tmp_path: Path) -> None:
    emb = Beit3Embedder(tiny_checkpoint, variant="beit3_tiny_patch16_32", batch_size=3)
    assert emb.backend_id == "beit3" and emb.dim == 64
    images = _images(5)
    out = emb.embed(images)
    assert out.shape == (5, 64) and out.dtype == np.float32
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    # Same as the model on the official transform, and batching does not change the result.
    model = _tiny_model(fixture)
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
    assert torch.allclose(table, fixture["pos_interp"]["embed_positions_A_weight"], atol=1e-6)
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
    model = _tiny_model(fixture)
    load_checkpoint_into(model, {"model": fixture["state_dict"]})
    with torch.no_grad():
        cls = model(preprocess(views, 32)).encoder_out[:, 0]
        expect = torch.nn.functional.normalize(head(cls.unsqueeze(0))[0], dim=-1).numpy()
        ref_expect = torch.nn.functional.normalize(head.forward_reference(cls), dim=-1).numpy()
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
