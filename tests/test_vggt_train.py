"""Adapter training of the VGGT matcher on CPU at the tiny config: falling loss, checkpoint, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from shared_data import SHARED, require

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

VGGT_FIXTURE = SHARED / "fixtures" / "vggt_tiny.pt"
COIL100 = SHARED / "datasets" / "coil100"
EPOCHS = 8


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


def _cfg() -> TrainConfig:
    return TrainConfig(
        epochs=EPOCHS, batch_size=2, lr=5e-3, warmup_epochs=0, cache_features=True, max_keypoints=8
    )


@pytest.fixture(scope="module")
def full_run(tiny_sd, samples, tmp_path_factory):
    torch.set_num_threads(2)
    out = tmp_path_factory.mktemp("train_full")
    model = _model(tiny_sd)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    res = train_matcher(model, samples, _cfg(), out, resume=False)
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


def test_loss_falls_and_only_adapters_change(full_run) -> None:
    model, res, out, before = full_run
    assert res.step == EPOCHS and len(res.epoch_losses) == EPOCHS
    first, last = np.mean(res.epoch_losses[:2]), np.mean(res.epoch_losses[-2:])
    assert last < first - 0.02, res.epoch_losses
    after = model.state_dict()
    changed = {k for k in after if not torch.equal(after[k], before[k])}
    assert changed and all(".adapter." in k for k in changed)
    assert (out / "adapters.pt").is_file() and (out / "train_state.pt").is_file()
    fresh = _model(torch.load(VGGT_FIXTURE, weights_only=True)["state_dict"])
    assert load_adapters(fresh, out / "adapters.pt")["step"] == EPOCHS
    for k in model.adapter_parameters():
        assert torch.equal(fresh.state_dict()[k], after[k])


def test_interrupted_run_resumes_to_the_same_result(full_run, tiny_sd, samples, tmp_path: Path) -> None:
    model_ref, res_ref, _, _ = full_run
    model = _model(tiny_sd)
    part = train_matcher(model, samples, _cfg(), tmp_path, resume=False, max_steps=2)
    assert part.step == 2 and len(part.losses) == 2
    model2 = _model(tiny_sd)  # a new process: fresh model, state from disk
    res = train_matcher(model2, samples, _cfg(), tmp_path, resume=True)
    assert res.step == EPOCHS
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
