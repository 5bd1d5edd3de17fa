"""Where a model runs: one reading of the ``device`` option every deep backend and training command takes."""

from __future__ import annotations

import torch


def resolve_device(device: str) -> torch.device:
    """``auto``: CUDA if there is one, else the CPU; anything else as torch reads it (``cpu``, ``cuda:1``)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)
