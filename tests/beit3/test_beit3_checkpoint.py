"""BEiT-3 checkpoint key map and strict loading: every problem named."""

from __future__ import annotations

import pytest
import torch

from roboeye.errors import CheckpointError
from roboeye.models.beit3 import (
    LANGUAGE_ONLY_PATTERNS,
    Beit3Retrieval,
    checkpoint_filter_fn,
    create_model,
    load_checkpoint_into,
    resize_pos_table,
    to_checkpoint_key,
)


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
