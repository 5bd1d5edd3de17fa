"""Checkpoint keys of the full VGGT-1B build, strict loading, and the adapter file."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from shared_data import require
from vggt_helpers import KEYS_DIR, VGGT_FIXTURE

from roboeye.errors import CheckpointError
from roboeye.models.vggt.builder import build_matcher
from roboeye.models.vggt.checkpoint import (
    checkpoint_filter_fn,
    load_adapters,
    load_vggt_weights,
    save_adapters,
)
from roboeye.models.vggt.config import vggt_1b, vggt_tiny
from roboeye.models.vggt.model import VGGTMatcher


def _tsv(name: str) -> dict[str, str]:
    rows = require(KEYS_DIR / name).read_text().splitlines()[1:]
    table = dict(tuple(r.split("\t")[:2]) for r in rows)
    return {k: s for k, s in table.items() if k.startswith(("aggregator.", "track_head."))}


def _meta_keys(adapters: bool) -> dict[str, str]:
    with torch.device("meta"):
        model = VGGTMatcher(vggt_1b(adapters=adapters))
    return {k: str(tuple(v.shape)) for k, v in model.state_dict().items()}


@pytest.mark.parametrize(
    "adapters,tsv",
    [(False, "vggt_1b_state_dict_keys.tsv"), (True, "roboeye_vggt_adapter_state_dict_keys.tsv")],
)
def test_full_size_keys_and_shapes(adapters: bool, tsv: str) -> None:
    expected = _tsv(tsv)
    ours = _meta_keys(adapters)
    assert sorted(set(expected) - set(ours)) == []
    assert sorted(set(ours) - set(expected)) == []
    assert {k: (ours[k], s) for k, s in expected.items() if ours[k] != s} == {}
    assert len(ours) == (1760 if adapters else 1604)


def test_adapter_count_and_params() -> None:
    with torch.device("meta"):
        model = VGGTMatcher(vggt_1b(adapters=True))
    params = model.adapter_parameters()
    assert len(params) == 156
    assert sum(p.numel() for p in params.values()) == 1_259_522
    with torch.device("meta"):
        plain = VGGTMatcher(vggt_1b(adapters=False))
    assert plain.adapter_parameters() == {}
    assert plain.track_head.tracker.adapter is None


@pytest.fixture(scope="module")
def tiny_sd() -> dict[str, torch.Tensor]:
    return torch.load(require(VGGT_FIXTURE), weights_only=True)["state_dict"]


def test_strict_load_ok_and_heads_ignored(tiny_sd: dict[str, torch.Tensor]) -> None:
    sd = dict(tiny_sd)
    sd["camera_head.trunk.0.norm1.weight"] = torch.zeros(3)
    sd["depth_head.norm.weight"] = torch.zeros(3)
    sd["point_head.projects.0.weight"] = torch.zeros(3)
    model = VGGTMatcher(vggt_tiny())
    load_vggt_weights(model, sd)
    for k, v in model.state_dict().items():
        assert torch.equal(v, tiny_sd[k]), k
    assert set(checkpoint_filter_fn(sd)) == set(tiny_sd)
    # RoboEye training-checkpoint wrapping is unwrapped too
    wrapped = {"model": {f"vggt.{k}": v for k, v in sd.items()}, "epoch": 3}
    assert set(checkpoint_filter_fn(wrapped)) == set(tiny_sd)


def test_strict_load_missing_key(tiny_sd: dict[str, torch.Tensor]) -> None:
    sd = dict(tiny_sd)
    del sd["track_head.tracker.conf_predictor.0.bias"]
    with pytest.raises(CheckpointError, match=r"missing.*track_head\.tracker\.conf_predictor\.0\.bias"):
        load_vggt_weights(VGGTMatcher(vggt_tiny()), sd)


def test_strict_load_unexpected_key(tiny_sd: dict[str, torch.Tensor]) -> None:
    sd = dict(tiny_sd)
    sd["aggregator.frame_blocks.9.norm1.weight"] = torch.zeros(128)
    with pytest.raises(CheckpointError, match=r"unexpected.*aggregator\.frame_blocks\.9\.norm1\.weight"):
        load_vggt_weights(VGGTMatcher(vggt_tiny()), sd)


def test_strict_load_wrong_shape(tiny_sd: dict[str, torch.Tensor]) -> None:
    sd = dict(tiny_sd)
    sd["aggregator.camera_token"] = torch.zeros(1, 2, 1, 64)
    with pytest.raises(
        CheckpointError,
        match=r"aggregator\.camera_token \(checkpoint \(1, 2, 1, 64\), model "
        r"\(1, 2, 1, 128\)",
    ):
        load_vggt_weights(VGGTMatcher(vggt_tiny()), sd)


def test_missing_checkpoint_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not found"):
        load_vggt_weights(VGGTMatcher(vggt_tiny()), tmp_path / "model.pt")


def test_build_from_file_on_meta_then_load(tiny_sd: dict[str, torch.Tensor], tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    torch.save(tiny_sd, path)
    model = build_matcher(vggt_tiny(adapters=True), path)
    assert not model.training
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == set(model.adapter_parameters()) and len(trainable) == 156
    assert torch.allclose(model.aggregator._resnet_mean.flatten(), torch.tensor([0.485, 0.456, 0.406]))
    for k, v in tiny_sd.items():
        assert torch.equal(model.state_dict()[k], v), k


def test_adapter_roundtrip(tiny_sd: dict[str, torch.Tensor], tmp_path: Path) -> None:
    torch.manual_seed(0)
    a = build_matcher(vggt_tiny(adapters=True), tiny_sd)
    with torch.no_grad():
        for p in a.adapter_parameters().values():
            p.add_(torch.randn_like(p))
    path = tmp_path / "sub" / "adapters.pt"
    save_adapters(a, path, extra={"step": 7})
    assert [p.name for p in path.parent.iterdir()] == ["adapters.pt"]  # no temp file left behind
    assert path.stat().st_size < 2_000_000
    torch.manual_seed(1)
    b = build_matcher(vggt_tiny(adapters=True), tiny_sd)
    assert not all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in a.adapter_parameters())
    assert load_adapters(b, path) == {"step": 7}
    for k in a.state_dict():
        assert torch.equal(a.state_dict()[k], b.state_dict()[k]), k


def test_adapter_file_must_match(tiny_sd: dict[str, torch.Tensor], tmp_path: Path) -> None:
    a = build_matcher(vggt_tiny(adapters=True), tiny_sd)
    path = tmp_path / "adapters.pt"
    save_adapters(a, path)
    payload = torch.load(path, weights_only=True)
    del payload["state_dict"]["track_head.tracker.adapter.up_proj.bias"]
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"track_head\.tracker\.adapter\.up_proj\.bias"):
        load_adapters(build_matcher(vggt_tiny(adapters=True), tiny_sd), path)
    with pytest.raises(CheckpointError, match="no adapters"):
        save_adapters(build_matcher(vggt_tiny(adapters=False), tiny_sd), tmp_path / "x.pt")


def test_adapters_deterministic_in_eval_and_quirk_is_opt_in(tiny_sd: dict[str, torch.Tensor]) -> None:
    fx = torch.load(VGGT_FIXTURE, weights_only=True)
    model = build_matcher(vggt_tiny(adapters=True), tiny_sd)
    with torch.no_grad():
        s1 = model(fx["images"], fx["query_points"]).score
        s2 = model(fx["images"], fx["query_points"]).score
    assert torch.equal(s1, s2)
    quirk = vggt_tiny(adapters=True)
    quirk.adapters.dropout_in_eval = True
    qmodel = build_matcher(quirk, tiny_sd)
    qmodel.load_state_dict(model.state_dict())
    with torch.no_grad():
        conf1 = qmodel(fx["images"], fx["query_points"]).conf
        conf2 = qmodel(fx["images"], fx["query_points"]).conf
    assert not torch.equal(conf1, conf2)
