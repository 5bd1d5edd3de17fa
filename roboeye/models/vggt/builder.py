"""Build a ``VGGTMatcher`` and fill it from the official checkpoint without a random-init pass.

The model is created on the ``meta`` device, materialised with ``to_empty`` on the target device,
then every non-adapter tensor is overwritten by the strict checkpoint load; the adapters (if on)
get their published initialisation, or the weights of an adapter file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch

from .checkpoint import load_adapters, load_vggt_weights
from .config import VARIANTS, VGGTMatcherConfig
from .layers import Adapter
from .model import VGGTMatcher


def config_for(variant: str, adapters: bool = False) -> VGGTMatcherConfig:
    if variant not in VARIANTS:
        raise ValueError(f"unknown VGGT variant {variant!r}; known: {sorted(VARIANTS)}")
    return VARIANTS[variant](adapters=adapters)


def build_matcher(
    cfg: VGGTMatcherConfig,
    checkpoint: str | os.PathLike[str] | Mapping[str, Any] | None = None,
    adapters: str | os.PathLike[str] | None = None,
    device: str | torch.device = "cpu",
) -> VGGTMatcher:
    """Matcher in eval mode with all parameters frozen except the adapters.

    Without ``checkpoint`` the weights are PyTorch's random init (benchmarks, tests).
    """
    device = torch.device(device)
    if checkpoint is None:
        with device:
            model = VGGTMatcher(cfg)
    else:
        with torch.device("meta"):
            model = VGGTMatcher(cfg)
        model.to_empty(device=device)
        model.aggregator.reset_buffers()
        for m in model.modules():
            if isinstance(m, Adapter):
                m.reset_parameters()
        load_vggt_weights(model, checkpoint)
    if adapters is not None:
        load_adapters(model, adapters)
    model.requires_grad_(False)
    for p in model.adapter_parameters().values():
        p.requires_grad_(True)
    return model.eval()
