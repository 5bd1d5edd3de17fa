"""BEiT-3 vision tower: parity with the official code, checkpoint keys, strict loading, heads, backend."""

from __future__ import annotations

import argparse
import ast
import csv
from pathlib import Path

import pytest
import torch

from roboeye.errors import CheckpointError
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
from roboeye.models.beit3_parity import add_parity_arguments, compare_to_fixture, run_parity

torch.set_num_threads(2)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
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
    parser = argparse.ArgumentParser()
    add_parity_arguments(parser)
    assert run_parity(parser.parse_args(["--fixture", str(tmp_path / "absent.pt")])) == 2
    if not FIXTURE.exists():
        pytest.skip(f"shared fixtures not found at {SHARED}")
    assert run_parity(parser.parse_args(["--fixture", str(FIXTURE)])) == 0
    printed = capsys.readouterr().out
    assert "pos_interp.encoder_out" in printed and "parity ok" in printed
    # A corrupted fixture must fail the check.
    bad = torch.load(FIXTURE, map_location="cpu", weights_only=True)
    bad["encoder_out"] = bad["encoder_out"] + 1e-3
    torch.save(bad, tmp_path / "bad.pt")
    assert run_parity(parser.parse_args(["--fixture", str(tmp_path / "bad.pt")])) == 1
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
