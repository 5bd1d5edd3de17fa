"""Contrastive fine-tuning of the BEiT-3 embedder on CPU: falling loss, resume, recipe pieces."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from numerics import use_threads
from shared_data import SHARED

from indexer.train_beit3 import (
    TrainConfig,
    clip_loss,
    param_groups_lrd,
    train_embedder,
)
from roboeye.backends.beit3_embedder import Beit3Embedder
from roboeye.models.beit3 import create_model
from roboeye_cli.main import build_parser
from roboeye_cli.main import main as roboeye_main

use_threads(2)

COIL = SHARED / "datasets" / "coil100"
needs_coil = pytest.mark.skipif(not (COIL / "manifest.csv").exists(), reason=f"coil100 not found at {COIL}")


def _cfg(out: Path, **kw) -> TrainConfig:
    # 4 coil100 objects: catalog = pose 0, queries = the 71 other poses; tiny seeded model at 32 px.
    base = dict(
        data_root=str(COIL),
        max_objects=4,
        augment=False,
        variant="beit3_tiny_patch16_32",
        drop_path=0.0,
        epochs=1,
        batch_size=4,
        lr=1e-3,
        warmup_epochs=0.1,
        output_dir=str(out),
    )
    base.update(kw)
    return TrainConfig(**base)


def _params(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


@pytest.mark.numerics
@needs_coil
def test_finetuning_loss_falls_and_checkpoint_loads_in_backend(tmp_path: Path) -> None:
    result = train_embedder(_cfg(tmp_path, stop_after_steps=30), log=lambda _: None)
    assert len(result.losses) == 30 and result.step == 30
    first, last = np.mean(result.losses[:5]), np.mean(result.losses[-5:])
    assert result.losses[0] > 1.2  # about log(4) for 4 items at the start
    # last / first: 0.300 on torch's default and AVX2 kernels x 1 and 2 threads (seeds 1, 2, 4:
    # 0.27-0.11; seed 3 does not learn in 30 steps)
    assert last < 0.7 * first, f"loss did not fall: first {first:.3f}, last {last:.3f}"
    assert result.checkpoint == tmp_path / "last.pt" and result.checkpoint.exists()
    assert not (tmp_path / "last.pt.tmp").exists()  # atomic write leaves no temp file
    emb = Beit3Embedder(result.checkpoint, variant="beit3_tiny_patch16_32")
    out = emb.embed([np.zeros((20, 30, 3), np.uint8)])
    assert out.shape == (1, 64)


@pytest.mark.numerics
@needs_coil
def test_finetuning_resumes_exactly(tmp_path: Path) -> None:
    straight = train_embedder(_cfg(tmp_path / "a", stop_after_steps=8), log=lambda _: None)
    part1 = train_embedder(_cfg(tmp_path / "b", stop_after_steps=4), log=lambda _: None)
    logs: list[str] = []
    part2 = train_embedder(_cfg(tmp_path / "b", stop_after_steps=4), log=logs.append)
    assert part2.resumed_from_step == 4 and part2.step == 8
    assert any("resumed" in m for m in logs)
    # the same steps on the same kernels in one process: measured equal bit for bit on every path
    assert np.allclose(part1.losses + part2.losses, straight.losses, atol=1e-5)
    a, b = _params(tmp_path / "a" / "last.pt"), _params(tmp_path / "b" / "last.pt")
    assert a.keys() == b.keys() and "logit_scale" in a
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6), k
    # Without resume the run starts over from step 0.
    fresh = train_embedder(_cfg(tmp_path / "b", stop_after_steps=1, resume=False), log=lambda _: None)
    assert fresh.resumed_from_step == 0 and fresh.step == 1


@needs_coil
def test_cli_pair(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    common = ["train", "embedder", "--max-objects", "3", "--variant", "beit3_tiny_patch16_32"]
    common += ["--batch-size", "3", "--output-dir", str(tmp_path)]
    assert roboeye_main([*common, "--data-root", str(COIL), "--stop-after-steps", "2"]) == 0
    assert (tmp_path / "last.pt").exists() and "done: step 2" in capsys.readouterr().out
    assert roboeye_main([*common, "--data-root", str(tmp_path / "nowhere")]) == 2
    assert "manifest.csv" in capsys.readouterr().err


def test_cli_defaults_are_the_recipe() -> None:
    args = build_parser(["train"]).parse_args(["train", "embedder", "--data-root", "d"])
    assert args.layer_decay == 0.65 and args.weight_decay == 0.05 and args.lr == 2e-4


def test_clip_loss_is_symmetric_infonce() -> None:
    torch.manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(5, 8), dim=-1)
    scale = torch.tensor(math.log(1 / 0.07))
    perfect = clip_loss(q, q, scale)
    shuffled = clip_loss(q, q[torch.randperm(5)], scale)
    assert perfect < shuffled
    logits = q @ q.t() / 0.07
    expect = torch.nn.functional.cross_entropy(logits, torch.arange(5))
    assert torch.allclose(perfect, expect, atol=1e-5)  # symmetric logits: both directions equal


def test_layer_decay_groups() -> None:
    model = create_model("beit3_tiny_patch16_32", seed=0)
    named = list(model.named_parameters()) + [("logit_scale", torch.nn.Parameter(torch.tensor(1.0)))]
    groups = param_groups_lrd(named, depth=2, weight_decay=0.05, layer_decay=0.65)
    by_name = {n: g for g in groups for n in g["names"]}
    assert sum(len(g["names"]) for g in groups) == len(named)
    assert by_name["beit3.vision_embed.proj.weight"]["lr_scale"] == pytest.approx(0.65**3)
    assert by_name["beit3.encoder.layers.0.ffn.fc1.weight"]["lr_scale"] == pytest.approx(0.65**2)
    assert by_name["beit3.encoder.layers.1.ffn.fc1.weight"]["lr_scale"] == pytest.approx(0.65)
    assert by_name["vision_head.weight"]["lr_scale"] == 1.0
    for name in ("beit3.vision_embed.cls_token", "beit3.encoder.embed_positions.weight", "logit_scale"):
        assert by_name[name]["weight_decay"] == 0.0, name
    assert by_name["beit3.encoder.layers.0.ffn.fc1.bias"]["weight_decay"] == 0.0
    assert by_name["beit3.encoder.layers.0.ffn.fc1.weight"]["weight_decay"] == 0.05
