"""What both trainers (``train_beit3``, ``train_vggt``) share: the learning-rate schedule and the
mixed-precision optimiser step."""

from __future__ import annotations

import math
from contextlib import AbstractContextManager
from dataclasses import dataclass

import torch

from roboeye.errors import InvalidInputError

AMP_MODES = ("auto", "bf16", "fp16", "off")  # auto: bf16 where the GPU supports it, else fp16


def lr_at(step: int, total: int, warmup: int, base: float, minimum: float) -> float:
    """Linear warm-up from 0 over ``warmup`` steps, then cosine from ``base`` to ``minimum`` at ``total``."""
    if step < warmup:
        return base * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return minimum + 0.5 * (base - minimum) * (1 + math.cos(math.pi * min(1.0, progress)))


@dataclass
class MixedPrecision:
    """Autocast and loss scaling on CUDA (a GradScaler only for fp16); plain float32 elsewhere."""

    dtype: torch.dtype | None  # None: float32
    scaler: torch.amp.GradScaler  # disabled unless dtype is float16; its state is checkpointed

    @classmethod
    def on(cls, device: torch.device, mode: str) -> MixedPrecision:
        """The precision of ``mode`` (one of ``AMP_MODES``) on ``device``; CPU is always float32."""
        if mode not in AMP_MODES:
            raise InvalidInputError(f"unknown mixed-precision mode {mode!r}; known: {', '.join(AMP_MODES)}")
        dtype = None
        if device.type == "cuda" and mode != "off":
            bf16 = mode == "bf16" or (mode == "auto" and torch.cuda.is_bf16_supported())
            dtype = torch.bfloat16 if bf16 else torch.float16
        return cls(dtype, torch.amp.GradScaler("cuda", enabled=dtype == torch.float16))

    def autocast(self) -> AbstractContextManager:
        return torch.autocast("cuda", dtype=self.dtype or torch.bfloat16, enabled=self.dtype is not None)

    def step(self, loss: torch.Tensor, optimizer: torch.optim.Optimizer) -> None:
        """One optimiser step on ``loss`` (scaled, and unscaled before the update, under fp16)."""
        optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(optimizer)
        self.scaler.update()
