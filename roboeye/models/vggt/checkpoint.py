"""Strict loading of the official VGGT checkpoint, and the adapters' own small file.

The official ``model.pt`` (facebook/VGGT-1B) is a plain state dict whose keys equal our attribute
names, so no renaming is needed. ``checkpoint_filter_fn`` only unwraps a training checkpoint and
prunes the heads the matcher does not build. Everything else must match exactly: a missing key,
an unexpected key or a wrong shape raises ``CheckpointError`` naming the key.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from roboeye.errors import CheckpointError
from roboeye.models.checkpoint_files import require_fit, torch_save_atomic

# Heads of the full VGGT that retrieval never runs; their keys are dropped by name.
IGNORED_PREFIXES = ("camera_head.", "depth_head.", "point_head.")
ADAPTER_FILE_FORMAT = "roboeye-vggt-adapters"
ADAPTER_FILE_VERSION = 1


def is_adapter_key(key: str) -> bool:
    return ".adapter." in f".{key}"


def checkpoint_filter_fn(state_dict: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """Official (or RoboEye training) checkpoint -> our key space.

    Steps, in order:
      1. unwrap ``{"model": ...}`` / ``{"state_dict": ...}`` containers (RoboEye ``rerank.py`` checkpoints);
      2. strip a ``vggt.`` prefix (RoboEye's ``VGGTforRerank`` wrapper) and a ``module.`` prefix (DDP);
      3. drop the camera, depth and point head keys by name.
    """
    sd: Mapping[str, Any] = state_dict
    for wrapper in ("model", "state_dict"):
        if wrapper in sd and isinstance(sd[wrapper], Mapping):
            sd = sd[wrapper]
    out: dict[str, torch.Tensor] = {}
    for key, value in sd.items():
        for prefix in ("module.", "vggt."):
            if key.startswith(prefix):
                key = key[len(prefix) :]
        if key.startswith(IGNORED_PREFIXES):
            continue
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"checkpoint entry {key!r} is a {type(value).__name__}, not a tensor")
        out[key] = value
    return out


def check_state_dict(
    expected: Mapping[str, torch.Tensor], given: Mapping[str, torch.Tensor], what: str = "checkpoint"
) -> None:
    """Raise ``CheckpointError`` on missing, unexpected or wrongly shaped keys (first few named)."""
    require_fit(expected, given, what)


def load_vggt_weights(model: nn.Module, source: str | os.PathLike[str] | Mapping[str, Any]) -> None:
    """Strictly load the aggregator and track head weights (adapters excluded) into ``model``.

    ``source`` is a path to ``model.pt`` (loaded with ``weights_only=True`` and mmap) or a state dict.
    Adapter keys, if the checkpoint has them (a RoboEye training checkpoint), are loaded too;
    otherwise adapters keep their initialisation and are loaded with ``load_adapters``.
    """
    if isinstance(source, Mapping):
        raw = source
    else:
        path = Path(source)
        if not path.is_file():
            raise CheckpointError(f"VGGT checkpoint not found: {path}")
        try:
            raw = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is a checkpoint problem
            raise CheckpointError(f"cannot read VGGT checkpoint {path}: {exc}") from exc
    sd = checkpoint_filter_fn(raw)
    own = model.state_dict()
    has_adapters = any(is_adapter_key(k) for k in sd)
    expected = {k: v for k, v in own.items() if has_adapters or not is_adapter_key(k)}
    check_state_dict(expected, sd, "VGGT checkpoint")
    model.load_state_dict(sd, strict=False)


def adapter_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items() if is_adapter_key(k)}


def save_adapters(
    model: nn.Module, path: str | os.PathLike[str], extra: Mapping[str, Any] | None = None
) -> None:
    """Write only the adapter tensors to ``path`` atomically (temp file in the same folder + os.replace)."""
    sd = adapter_state_dict(model)
    if not sd:
        raise CheckpointError("the model has no adapters to save (adapters disabled in its config)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": ADAPTER_FILE_FORMAT,
        "version": ADAPTER_FILE_VERSION,
        "state_dict": sd,
        "extra": dict(extra or {}),
    }
    torch_save_atomic(payload, path)


def load_adapters(model: nn.Module, path: str | os.PathLike[str]) -> dict[str, Any]:
    """Strictly load an adapter file written by ``save_adapters``; returns its ``extra`` dict."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"adapter file not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"cannot read adapter file {path}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != ADAPTER_FILE_FORMAT:
        raise CheckpointError(f"{path} is not a {ADAPTER_FILE_FORMAT} file")
    expected = {k: v for k, v in model.state_dict().items() if is_adapter_key(k)}
    if not expected:
        raise CheckpointError(
            "the model has no adapters (adapters disabled in its config) but an adapter "
            f"file was given: {path}"
        )
    check_state_dict(expected, payload["state_dict"], f"adapter file {path}")
    model.load_state_dict(payload["state_dict"], strict=False)
    return dict(payload.get("extra", {}))
