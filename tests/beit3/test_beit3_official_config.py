"""A recorded torchscale EncoderConfig builds our BEiT-3: the shipped fixture's, and a second one.

Official outputs for a second config cannot be produced here, so its fixture comes from our own seeded
model: the test checks config -> model -> strict load of official-named keys -> forward shapes and
determinism, and that ``roboeye parity beit3`` accepts a config other than the tiny one.
"""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch
from numerics import use_threads
from shared_data import SHARED, require

from roboeye.models.beit3 import Beit3Config, Beit3Retrieval, load_checkpoint_into, to_checkpoint_key
from roboeye.models.beit3.config import VARIANTS
from roboeye.models.beit3_parity import compare_to_fixture
from roboeye_cli.main import main as roboeye_main

FIXTURE = SHARED / "fixtures" / "beit3_tiny.pt"

SECOND_CONFIG: dict[str, Any] = {
    "img_size": 48,  # 3x3 patches
    "patch_size": 16,
    "in_chans": 3,
    "encoder_embed_dim": 48,
    "encoder_layers": 3,
    "encoder_attention_heads": 3,
    "encoder_ffn_embed_dim": 80,
    "head_dim": 16,
    "attn_scaling": 0.25,
    "vision_head_dim": 48,
    "num_patches": 9,
    "pos_embed_A_rows": 12,
    "pos_embed_offset": 2,
    "layernorm_eps": 1e-5,
    "multiway": True,
    "subln": True,
    "deepnorm": False,
    "layernorm_embedding": False,
    "no_scale_embedding": True,
    "normalize_output": True,
    "no_output_layer": True,
    "encoder_normalize_before": True,
    "rel_pos_buckets": 0,
    "max_rel_pos": 0,
    "xpos_rel_pos": False,
    "activation_fn": "gelu",
    "heads_bias": False,
    "vocab_size": 64,
    "drop_path_rate": 0.0,
    "dropout": 0.0,
    "seeds": {"torch_manual_seed": 0},
    "source": "roboeye (own seeded model; not official outputs)",
}
INTERP_SIZE = 64  # 4x4 patches


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    use_threads(1)


def _official_state_dict(model: Beit3Retrieval) -> dict[str, torch.Tensor]:
    return {to_checkpoint_key(k): v.clone() for k, v in model.state_dict().items()}


def _second_fixture() -> dict[str, Any]:
    torch.manual_seed(0)
    cfg = Beit3Config.from_official(SECOND_CONFIG, pooling="cls")
    model = Beit3Retrieval(cfg).eval()
    gen = torch.Generator().manual_seed(1234)
    with torch.no_grad():
        for p in model.parameters():
            p.add_((0.1 if p.dim() >= 2 else 0.05) * torch.randn(p.shape, generator=gen))
    state = _official_state_dict(model)
    images = torch.rand(2, 3, 48, 48, generator=gen) * 2 - 1
    with torch.no_grad():
        out = model(images, keep_intermediates=True)
    interp = Beit3Retrieval(replace(cfg, img_size=INTERP_SIZE)).eval()
    load_checkpoint_into(interp, {"model": state})
    images_interp = torch.rand(2, 3, INTERP_SIZE, INTERP_SIZE, generator=gen) * 2 - 1
    with torch.no_grad():
        o = interp(images_interp)
    return {
        "config": copy.deepcopy(SECOND_CONFIG),
        "state_dict": state,
        "input": images,
        "encoder_out": out.encoder_out,
        "cls": out.pooled,
        "cls_normalized": out.embedding,
        "intermediates": dict(out.intermediates),
        "pos_interp": {
            "img_size": INTERP_SIZE,
            "embed_positions_A_weight": interp.beit3.encoder.embed_positions.weight.detach().clone(),
            "input": images_interp,
            "encoder_out": o.encoder_out,
            "cls": o.pooled,
            "cls_normalized": o.embedding,
        },
    }


def test_shipped_fixture_config_is_the_tiny_variant() -> None:
    require(FIXTURE)
    fx = torch.load(FIXTURE, weights_only=True)
    assert Beit3Config.from_official(fx["config"]) == VARIANTS["beit3_tiny_patch16_32"]()


def test_second_config_strict_load_shapes_and_determinism() -> None:
    fx = _second_fixture()
    cfg = Beit3Config.from_official(fx["config"])
    assert (cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.ffn_dim, cfg.img_size) == (48, 3, 3, 80, 48)
    model = Beit3Retrieval(cfg).eval()
    assert load_checkpoint_into(model, {"model": fx["state_dict"]}) == []  # strict: nothing left unset
    with torch.no_grad():
        out = model(fx["input"], keep_intermediates=True)
    assert out.encoder_out.shape == (2, 1 + 9, 48)
    assert out.pooled.shape == out.embedding.shape == (2, 48)
    assert {f"layer{i}_out" for i in range(3)} <= set(out.intermediates)
    assert torch.equal(out.encoder_out, fx["encoder_out"])  # same seeded weights and input, same bits
    torch.testing.assert_close(out.embedding.norm(dim=-1), torch.ones(2))
    # a state dict of another depth does not load
    short = {k: v for k, v in fx["state_dict"].items() if ".layers.2." not in k}
    with pytest.raises(Exception, match="layers.2"):
        load_checkpoint_into(Beit3Retrieval(cfg), {"model": short})


def test_parity_runner_accepts_second_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fx = _second_fixture()
    rows = {r.name: r for r in compare_to_fixture(fx)}
    assert all(r.ok for r in rows.values()), [r for r in rows.values() if not r.ok]
    assert {"encoder_out", "cls_normalized", "intermediates.layer2_out", "pos_interp.table"} <= rows.keys()
    path = tmp_path / "beit3_second.pt"
    torch.save(fx, path)
    assert roboeye_main(["parity", "beit3", "--fixture", str(path), "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "embed 48 depth 3 heads 3 ffn 80 img 48" in out and "encoder_out [2, 10, 48]" in out
    assert "parity ok" in out


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("deepnorm", True, "deepnorm=True, only False is implemented"),
        ("frobnicate", 1, "unknown key(s) ['frobnicate']"),
        ("heads_bias", True, "heads_bias=True"),
        ("attn_scaling", 0.125, "attn_scaling=0.125 disagrees"),
        ("pos_embed_A_rows", 11, "pos_embed_A_rows=11 disagrees"),
        ("img_size", [48, 64], "only square images"),
        ("input_norm_mean", [0.485, 0.456, 0.406], "input_norm_mean"),
    ],
)
def test_unknown_or_unsupported_keys_are_refused(key: str, value: Any, message: str) -> None:
    with pytest.raises(ValueError) as err:
        Beit3Config.from_official({**SECOND_CONFIG, key: value})
    assert message in str(err.value)


def test_parity_cli_reports_an_unsupported_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.pt"
    torch.save({"config": {**SECOND_CONFIG, "flash_attention": True}, "input": torch.zeros(1)}, path)
    assert roboeye_main(["parity", "beit3", "--fixture", str(path), "--threads", "1"]) == 2
    assert "flash_attention" in capsys.readouterr().out
