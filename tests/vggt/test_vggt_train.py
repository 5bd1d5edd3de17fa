"""Adapter training of the VGGT matcher on CPU at the tiny config: falling loss, checkpoint, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from numerics import use_threads
from shared_data import require
from vggt_helpers import COIL100, VGGT_FIXTURE

from indexer.train_vggt import (
    Candidate,
    TrainConfig,
    TrainSample,
    coil100_samples,
    select_pairs,
    train_matcher,
)
from roboeye.models.vggt.builder import build_matcher
from roboeye.models.vggt.checkpoint import load_adapters
from roboeye.models.vggt.config import vggt_tiny
from roboeye_cli.main import main as roboeye_main

# Learning run: one query (4 pairs), one step an epoch. The tracker is chaotic (it amplifies float
# noise ~10x an iteration), so another CPU path is another trajectory. The old setting (2 queries,
# lr 5e-3, 8 epochs) fell by 0.001 to 0.034 over seeds and kernel paths: no evidence of learning. This
# one (mean of the first 4 epochs' losses minus the last 4's, from ln 4 = 1.386 at chance) fell by
# 0.31 to 0.46 over torch's default and AVX2 kernels x 1 and 2 threads plus 8 runs whose initial
# adapters were perturbed by 1e-6 (relative): MIN_FALL is a third of the least. At lr >= 1e-3 some runs
# drove every score to the same saturated confidence (loss ln 4, no gradient left).
EPOCHS = 32
LR = 5e-4
MIN_FALL = 0.1


@pytest.fixture(scope="module")
def tiny_sd() -> dict[str, torch.Tensor]:
    return torch.load(require(VGGT_FIXTURE), weights_only=True)["state_dict"]


@pytest.fixture(scope="module")
def samples() -> list[TrainSample]:
    out = coil100_samples(require(COIL100), objects=[5, 12, 40, 77], query_poses=[30], num_candidates=5)
    return out[:2]


def _model(tiny_sd: dict[str, torch.Tensor]):
    cfg = vggt_tiny(adapters=True)
    cfg.adapters.dropout = 0.0  # tiny run: keep the loss curve free of dropout noise
    torch.manual_seed(0)
    return build_matcher(cfg, tiny_sd)


def _cfg(epochs: int = EPOCHS) -> TrainConfig:
    return TrainConfig(
        epochs=epochs, batch_size=1, lr=LR, warmup_epochs=0, cache_features=True, max_keypoints=8
    )


@pytest.fixture(scope="module")
def full_run(tiny_sd, samples, tmp_path_factory):
    use_threads(2)
    out = tmp_path_factory.mktemp("train_full")
    model = _model(tiny_sd)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    res = train_matcher(model, samples[:1], _cfg(), out, resume=False)
    return model, res, out, before


def test_select_pairs_takes_best_correct_and_three_best_wrong() -> None:
    img = np.zeros((8, 8, 3), np.uint8)
    flags = [False, True, False, True, False, False, False]
    s = TrainSample(img, [Candidate(img, f) for f in flags])
    assert select_pairs(s) == [1, 0, 2, 4]
    assert select_pairs(TrainSample(img, [Candidate(img, False)] * 5)) is None  # no correct candidate
    assert select_pairs(TrainSample(img, [Candidate(img, True), Candidate(img, False)])) is None


def test_samples_are_labelled(samples: list[TrainSample]) -> None:
    assert len(samples) == 2
    for s in samples:
        assert any(c.correct for c in s.candidates) and sum(not c.correct for c in s.candidates) >= 3


@pytest.mark.numerics
def test_loss_falls_and_only_adapters_change(full_run) -> None:
    model, res, out, before = full_run
    assert res.step == EPOCHS and len(res.epoch_losses) == EPOCHS
    first, last = np.mean(res.epoch_losses[:4]), np.mean(res.epoch_losses[-4:])
    assert first - last > MIN_FALL, res.epoch_losses
    after = model.state_dict()
    changed = {k for k in after if not torch.equal(after[k], before[k])}
    assert changed and all(".adapter." in k for k in changed)
    assert (out / "adapters.pt").is_file() and (out / "train_state.pt").is_file()
    fresh = _model(torch.load(VGGT_FIXTURE, weights_only=True)["state_dict"])
    assert load_adapters(fresh, out / "adapters.pt")["step"] == EPOCHS
    for k in model.adapter_parameters():
        assert torch.equal(fresh.state_dict()[k], after[k])


@pytest.mark.numerics
def test_interrupted_run_resumes_to_the_same_result(tiny_sd, samples, tmp_path: Path) -> None:
    # 2 queries, one a step: 2 epochs of 2 steps, interrupted mid-epoch
    model_ref = _model(tiny_sd)
    res_ref = train_matcher(model_ref, samples, _cfg(2), tmp_path / "straight", resume=False)
    assert res_ref.step == 4
    model = _model(tiny_sd)
    part = train_matcher(model, samples, _cfg(2), tmp_path / "cut", resume=False, max_steps=3)
    assert part.step == 3 and len(part.losses) == 3
    model2 = _model(tiny_sd)  # a new process: fresh model, state from disk
    res = train_matcher(model2, samples, _cfg(2), tmp_path / "cut", resume=True)
    assert res.step == 4
    # the same steps on the same kernels in one process: equal bit for bit (measured 0 on every path);
    # the atol only spares a memory layout that MKL might round otherwise
    np.testing.assert_allclose(res.losses, res_ref.losses, rtol=0, atol=1e-5)
    for k, v in model_ref.adapter_parameters().items():
        torch.testing.assert_close(model2.state_dict()[k], v.detach(), rtol=0, atol=1e-5)


def test_cli_one_epoch(tiny_sd, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = tmp_path / "model.pt"
    torch.save(tiny_sd, ckpt)
    model = ["--variant", "vggt_tiny", "--device", "cpu", "--coil100", str(require(COIL100))]
    run = ["--out", str(tmp_path / "o"), "--objects", "5", "12", "40", "77", "--query-poses", "30"]
    run += ["--epochs", "1", "--batch-size", "4"]
    assert roboeye_main(["train", "matcher", "--checkpoint", str(ckpt), *model, *run]) == 0
    printed = capsys.readouterr().out
    assert "epoch 0: mean loss" in printed and "epoch 1:" not in printed  # --epochs 1 reached the config
    assert (tmp_path / "o" / "adapters.pt").is_file()
    missing = tmp_path / "nope.pt"
    out2 = str(tmp_path / "o2")
    assert roboeye_main(["train", "matcher", "--checkpoint", str(missing), *model, "--out", out2]) == 2
    err = capsys.readouterr().err
    assert err.startswith("roboeye: error: ") and "nope.pt" in err
