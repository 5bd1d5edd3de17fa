"""A recorded official VGGT config builds our model: the shipped fixture's, and a second one.

We cannot produce official outputs for a second config, so the second fixture is made by our own seeded
model. What it checks is the path config -> model -> strict load -> forward shapes and determinism, and
that ``roboeye parity vggt`` accepts a fixture whose config differs from ``vggt_tiny``.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import torch
from numerics import thread_count, use_threads
from shared_data import require
from vggt_helpers import VGGT_FIXTURE

from roboeye.models import vggt_parity
from roboeye.models.vggt import VGGTMatcher, vggt_tiny
from roboeye.models.vggt.official_config import config_from_official
from roboeye_cli.main import main as roboeye_main

# A second config in the recorded format: other depths and head counts, DINO heads differing from the
# aggregator's, a repeated DPT layer, 2 registers, 3 tracker iterations, other correlation levels/radius.
SECOND_CONFIG: dict[str, Any] = {
    "aggregator": {
        "img_size": 84,
        "patch_size": 14,
        "embed_dim": 96,
        "depth": 3,
        "num_heads": 6,
        "mlp_ratio": 2.0,
        "num_register_tokens": 2,
        "qkv_bias": True,
        "proj_bias": True,
        "ffn_bias": True,
        "patch_embed": "dinov2_vits14_reg",
        "aa_order": ["frame", "global"],
        "aa_block_size": 1,
        "qk_norm": True,
        "rope_freq": 100,
        "init_values": 0.01,
        "cached_layer_indices": [0, 1, 2],
    },
    "dino_patch_embed": {
        "embed_dim": 96,
        "depth": 1,
        "num_heads": 3,
        "mlp_ratio": 4,
        "block_fn": "partial(NestedTensorBlock, attn_class=MemEffAttention)",
        "ffn_layer": "mlp",
        "block_chunks": 0,
        "init_values": 1.0,
        "interpolate_antialias": True,
        "interpolate_offset": 0.0,
        "norm_eps": 1e-6,
    },
    "track_head": {
        "dim_in": 192,
        "patch_size": 14,
        "features": 16,
        "iters": 3,
        "predict_conf": True,
        "stride": 2,
        "corr_levels": 3,
        "corr_radius": 2,
        "hidden_size": 24,
        "dpt_out_channels": [8, 16, 24, 24],
        "dpt_intermediate_layer_idx": [0, 1, 1, 2],
        "dpt_feature_only": True,
        "dpt_down_ratio": 2,
        "dpt_pos_embed": False,
        "tracker_depth": 2,
        "tracker_max_scale": 518,
        "updateformer_num_heads": 4,
        "updateformer_num_virtual_tracks": 8,
        "updateformer_mlp_ratio": 4.0,
    },
    "aggregator_norm_eps": 1e-5,
    "dino_norm_eps": 1e-6,
    "qk_norm_eps": 1e-5,
    "dpt_norm_eps": 1e-5,
    "image_norm_inside_aggregator": {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]},
    "dtype": "float32",
    "seeds": {"torch_manual_seed": 0, "perturb_generator": 7},
    "source": {"repo": "roboeye (own seeded model; not official outputs)"},
}
B, S, N, H, W = 1, 3, 7, 42, 84  # 3 frames, 7 points, non-square 42x84 (pos embed 6x6 -> 3x6)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    use_threads(1)


def _seeded_model(record: dict[str, Any]) -> VGGTMatcher:
    """Our model of ``record``, seeded, with every parameter perturbed (as the fixture generator does)."""
    torch.manual_seed(0)
    model = VGGTMatcher(config_from_official(record)).eval()
    gen = torch.Generator().manual_seed(record["seeds"]["perturb_generator"])
    with torch.no_grad():
        for name, p in model.named_parameters():
            sigma = 0.02 if name.endswith("flow_head.weight") else (0.1 if p.dim() >= 2 else 0.05)
            p.add_(sigma * torch.randn(p.shape, generator=gen))
    return model


@torch.no_grad()
def _outputs(model: VGGTMatcher, images: torch.Tensor, points: torch.Tensor) -> dict[str, Any]:
    tokens, psi = model.aggregator(images)
    coords, vis, conf, fmaps = model.track_head(tokens, images.shape[-2:], psi, points)
    return {
        "aggregated_tokens_list": tokens,
        "patch_start_idx": psi,
        "track_coords": coords,
        "track_vis": vis,
        "track_conf": conf,
        "intermediates": {"track_feature_maps": fmaps},
    }


def _second_fixture() -> dict[str, Any]:
    model = _seeded_model(SECOND_CONFIG)
    gen = torch.Generator().manual_seed(2024)
    images = torch.rand(B, S, 3, H, W, generator=gen)
    points = torch.rand(B, N, 2, generator=gen) * torch.tensor([W - 1.0, H - 1.0])
    return {
        "config": copy.deepcopy(SECOND_CONFIG),
        "state_dict": model.state_dict(),
        "images": images,
        "query_points": points,
        **_outputs(model, images, points),
    }


def test_shipped_fixture_config_is_vggt_tiny() -> None:
    require(VGGT_FIXTURE)
    fx = torch.load(VGGT_FIXTURE, weights_only=True)
    assert config_from_official(fx["config"]) == vggt_tiny()


def test_second_config_maps_every_recorded_value() -> None:
    cfg = config_from_official(SECOND_CONFIG)
    a, d, t = cfg.aggregator, cfg.aggregator.dino, cfg.track_head
    assert (a.embed_dim, a.depth, a.num_heads, a.mlp_ratio, a.num_register_tokens) == (96, 3, 6, 2.0, 2)
    assert (d.depth, d.num_heads, d.num_register_tokens, d.pretrain_img_size) == (1, 3, 2, 84)
    assert t.intermediate_layer_idx == (0, 1, 1, 2) and t.dpt_out_channels == (8, 16, 24, 24)
    assert (t.iters, t.corr_levels, t.corr_radius, t.hidden_size, t.depth) == (3, 3, 2, 24, 2)
    assert (t.num_heads, t.num_virtual_tracks, t.features) == (4, 8, 16)


@pytest.mark.numerics
def test_second_config_strict_load_shapes_and_determinism() -> None:
    fx = _second_fixture()
    model = VGGTMatcher(config_from_official(fx["config"])).eval()
    model.load_state_dict(fx["state_dict"], strict=True)  # every key, every shape
    again = _outputs(model, fx["images"], fx["query_points"])
    hp, wp = H // 14, W // 14
    assert len(again["aggregated_tokens_list"]) == 3
    for t in again["aggregated_tokens_list"]:
        assert t.shape == (B, S, 1 + 2 + hp * wp, 2 * 96)
    assert len(again["track_coords"]) == 3
    assert all(c.shape == (B, S, N, 2) for c in again["track_coords"])
    assert again["track_vis"].shape == again["track_conf"].shape == (B, S, N)
    assert again["intermediates"]["track_feature_maps"].shape == (B, S, 16, H // 2, W // 2)
    assert torch.isfinite(again["track_coords"][-1]).all()
    torch.testing.assert_close(again["track_coords"][0][:, 0], fx["query_points"])  # frame 0 = query
    # deterministic: the same seeded build and inputs give bit-identical outputs
    for ours, ref in zip(again["track_coords"], fx["track_coords"], strict=True):
        assert torch.equal(ours, ref)
    assert torch.equal(again["track_conf"], fx["track_conf"])


@pytest.mark.numerics
def test_parity_runner_accepts_second_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "vggt_second.pt"
    torch.save(_second_fixture(), path)
    reports = vggt_parity.run_fixture(path)
    assert [(r.case, r.dtype) for r in reports] == [("main", "float32")]
    rep = reports[0]
    assert rep.ok, [(c.name, c.max_abs) for c in rep.checks if not c.ok]
    assert rep.shapes["images"] == (B, S, 3, H, W) and rep.shapes["query_points"] == (B, N, 2)
    assert rep.shapes["track_coords"] == (3, B, S, N, 2)
    assert sum(c.name.startswith("aggregated_tokens") for c in rep.checks) == 3
    # the fixture holds this process's own outputs, so the runner must reproduce them on the same thread
    # count: this perturbed tracker moves 2e-3 px between 1 and 2 threads, twice the iter-2 tolerance
    assert roboeye_main(["parity", "vggt", "--fixture", str(path), "--threads", str(thread_count(1))]) == 0
    out = capsys.readouterr().out
    assert "depth 3 heads 6" in out and "dino depth 1 heads 3" in out and "[0, 1, 1, 2]" in out
    assert "images [1, 3, 3, 42, 84]" in out and "PARITY OK" in out


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("aggregator", "aa_block_size"), 2, "aggregator.aa_block_size=2 is not supported"),
        (("aggregator", "patch_embed"), "conv", "patch_embed='conv' is not supported"),
        (("aggregator", "frobnicate"), 1, "unknown key(s) ['frobnicate'] in 'aggregator'"),
        (("dino_patch_embed", "ffn_layer"), "swiglu", "ffn_layer='swiglu' is not supported"),
        (("track_head", "dpt_pos_embed"), True, "dpt_pos_embed=True is not supported"),
        (("track_head", "patch_size"), 16, "must equal aggregator.patch_size"),
        (("qk_norm_eps",), 1e-6, "qk_norm_eps=1e-06 is not supported"),
        (("new_top_level",), 0, "unknown top-level key(s) ['new_top_level']"),
        (("track_head", "dpt_intermediate_layer_idx"), [0, 1, 2, 3], "out of range for aggregator depth 3"),
    ],
)
def test_unknown_or_unsupported_keys_are_refused(path: tuple[str, ...], value: Any, message: str) -> None:
    record = copy.deepcopy(SECOND_CONFIG)
    target = record
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    with pytest.raises(ValueError) as err:
        config_from_official(record)
    assert message in str(err.value)


def test_parity_cli_reports_an_unsupported_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    record = copy.deepcopy(SECOND_CONFIG)
    record["aggregator"]["aa_order"] = ["global", "frame"]
    path = tmp_path / "bad_config.pt"
    torch.save({"config": record}, path)
    assert roboeye_main(["parity", "vggt", "--fixture", str(path), "--threads", "1"]) == 2
    assert "aa_order" in capsys.readouterr().err
