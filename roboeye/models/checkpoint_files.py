"""Checkpoint files: one reader, one strict-load report for every model, one atomic writer."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from roboeye.errors import CheckpointError
from roboeye.files import write_atomic


def _describe(keys: Iterable[str], name: Callable[[str], str], limit: int) -> str:
    keys = sorted(keys)
    shown = ", ".join(name(k) for k in keys[:limit])
    return shown + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def require_fit(
    expected: Mapping[str, torch.Tensor],
    given: Mapping[str, torch.Tensor],
    what: str,
    name: Callable[[str], str] = str,
    allow_missing: Callable[[str], bool] = lambda _: False,
    limit: int = 8,
) -> None:
    """Raise ``CheckpointError`` unless ``given`` has every key of ``expected`` (but those
    ``allow_missing`` accepts), no other key, and the same shapes. ``name`` turns a model key into the
    name the user knows (the checkpoint's)."""
    missing = [k for k in expected if k not in given and not allow_missing(k)]
    unexpected = [k for k in given if k not in expected]
    wrong = sorted(k for k in given if k in expected and tuple(given[k].shape) != tuple(expected[k].shape))
    problems = []
    if missing:
        problems.append(f"missing keys: {_describe(missing, name, limit)}")
    if unexpected:
        problems.append(f"unexpected keys: {_describe(unexpected, name, limit)}")
    if wrong:
        shapes = ", ".join(
            f"{name(k)} (checkpoint {tuple(given[k].shape)}, model {tuple(expected[k].shape)})"
            for k in wrong[:limit]
        )
        problems.append(f"shape mismatches: {shapes}")
    if problems:
        raise CheckpointError(f"{what} does not fit the model: " + "; ".join(problems))


def torch_save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path`` atomically (streamed through a temporary file beside it)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(Path(path), lambda handle: torch.save(obj, handle))


def read_checkpoint_file(path: str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """``torch.load`` a checkpoint with ``weights_only=True``, turning failures into CheckpointError."""
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint file not found: {path}") from exc
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means the file is unusable
        raise CheckpointError(f"cannot read checkpoint {path}: {type(exc).__name__}: {exc}") from exc
    if not isinstance(ckpt, Mapping):
        raise CheckpointError(f"checkpoint {path} holds a {type(ckpt).__name__}, expected a dict")
    return dict(ckpt)
