"""What both trainers share (indexer/training.py): the schedule and the mixed-precision step."""

from __future__ import annotations

import pytest
import torch

from indexer.training import MixedPrecision, lr_at
from roboeye.errors import InvalidInputError


def test_lr_warms_up_linearly_then_decays_by_cosine_to_the_floor() -> None:
    lrs = [lr_at(s, 100, 10, 1e-3, 1e-6) for s in range(101)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert lrs[55] == pytest.approx(1e-6 + 0.5 * (1e-3 - 1e-6))  # half way through the cosine
    assert all(a >= b for a, b in zip(lrs[9:], lrs[10:], strict=False))
    assert lrs[100] == pytest.approx(1e-6)
    assert lr_at(0, 10, 0, 1.0, 0.0) == 1.0  # no warm-up: the cosine starts at the peak


@pytest.mark.filterwarnings("ignore:.*CUDA is not available.*")
def test_precision_per_mode_and_device() -> None:
    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    assert MixedPrecision.on(cuda, "bf16").dtype == torch.bfloat16
    assert MixedPrecision.on(cuda, "fp16").dtype == torch.float16
    assert MixedPrecision.on(cuda, "off").dtype is None
    for mode in ("auto", "bf16", "fp16", "off"):
        on_cpu = MixedPrecision.on(cpu, mode)
        assert on_cpu.dtype is None and not on_cpu.scaler.is_enabled()
    with pytest.raises(InvalidInputError, match="'fp8'.*known: auto, bf16, fp16, off"):
        MixedPrecision.on(cpu, "fp8")


def test_a_float32_step_is_a_plain_optimiser_step() -> None:
    torch.manual_seed(0)
    ours, plain = torch.nn.Linear(3, 1), torch.nn.Linear(3, 1)
    plain.load_state_dict(ours.state_dict())
    x, before = torch.randn(4, 3), ours.weight.detach().clone()
    precision = MixedPrecision.on(torch.device("cpu"), "auto")
    opt = torch.optim.SGD(ours.parameters(), lr=0.1)
    for _ in range(2):  # the second step also checks that the gradients were cleared
        with precision.autocast():
            loss = ours(x).square().mean()
        precision.step(loss, opt)
    reference = torch.optim.SGD(plain.parameters(), lr=0.1)
    for _ in range(2):
        reference.zero_grad()
        plain(x).square().mean().backward()
        reference.step()
    for a, b in zip(ours.parameters(), plain.parameters(), strict=True):
        torch.testing.assert_close(a, b)
    assert not torch.equal(ours.weight, before)
