"""Official BEiT-3 checkpoints -> our state dict: key map, position-table resize, strict load."""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from roboeye.errors import CheckpointError
from roboeye.models.checkpoint_files import require_fit

# Checkpoint keys the vision path never reads; dropped by name before the strict comparison.
LANGUAGE_ONLY_PATTERNS: tuple[str, ...] = (
    r"\.B\.",  # language expert of every multiway module
    r"^beit3\.text_embed\.",  # text token embedding
    r"^beit3\.vision_embed\.mask_token$",  # MIM mask token, pretraining only
    r"^language_head\.",  # text retrieval head
    r"^logit_scale$",  # contrastive temperature, training only
)
# Keys of RoboEye's 3-view fusion head (loaded into ``Beit3MultiViewHead``, not the tower).
MULTIVIEW_HEAD_PATTERNS: tuple[str, ...] = (r"^vision_pooler_\d+\.", r"^head\.", r"^ref_vision_pooler\.")

# Ordered renames, checkpoint name -> our name.
_RENAME_RULES: tuple[tuple[str, str], ...] = (
    (r"^module\.", ""),  # DistributedDataParallel prefix, if the keys carry one
    (r"^(beit3\..*)\.A\.", r"\1."),  # keep expert A: "...q_proj.A.weight" -> "...q_proj.weight"
)
# Our multiway module names (each gets ".A" back in checkpoint naming).
_MULTIWAY = r"q_proj|k_proj|v_proj|out_proj|inner_attn_ln|self_attn_layer_norm|final_layer_norm|layer_norm|"
_MULTIWAY += r"embed_positions|ffn"
_POS_KEY = "beit3.encoder.embed_positions.weight"


def to_checkpoint_key(name: str) -> str:
    """Our parameter name -> the official checkpoint key (inverse of the renames)."""
    if not name.startswith("beit3."):
        return name
    return re.sub(rf"\.({_MULTIWAY})\.", r".\1.A.", name)


def unwrap_checkpoint(checkpoint: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The state dict inside a checkpoint file: under ``model``, ``module``, or the mapping itself."""
    for key in ("model", "module", "state_dict"):
        inner = checkpoint.get(key)
        if isinstance(inner, Mapping):
            return dict(inner)
    if not all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        bad = [k for k, v in checkpoint.items() if not isinstance(v, torch.Tensor)][:5]
        raise CheckpointError(f"checkpoint has no 'model'/'module' state dict and non-tensor entries {bad}")
    return dict(checkpoint)


def resize_pos_table(table: torch.Tensor, num_patches: int, num_extra: int = 3) -> torch.Tensor:
    """Resize a (extra + M*M, C) position table to (extra + num_patches, C) as the official loader does.

    The first ``num_extra`` rows (2 fairseq offset rows + cls) are kept; the M x M patch grid goes through
    ``F.interpolate(mode="bicubic", align_corners=False)`` without antialias, in float32.
    """
    old = table.shape[0] - num_extra
    old_side, new_side = math.isqrt(old), math.isqrt(num_patches)
    if old_side**2 != old or new_side**2 != num_patches:
        raise CheckpointError(
            f"position table with {table.shape[0]} rows ({old} patches after {num_extra} extra rows) "
            f"cannot be resized to {num_patches} patches: both must be square grids"
        )
    if old_side == new_side:
        return table
    extra, grid = table[:num_extra], table[num_extra:]
    c = table.shape[1]
    grid = grid.float().reshape(1, old_side, old_side, c).permute(0, 3, 1, 2)  # (1, C, M, M)
    grid = F.interpolate(grid, size=(new_side, new_side), mode="bicubic", align_corners=False)
    grid = grid.permute(0, 2, 3, 1).reshape(new_side * new_side, c).to(table.dtype)  # (N, C)
    return torch.cat([extra, grid], dim=0)


def checkpoint_filter_fn(
    checkpoint: Mapping[str, Any],
    model: nn.Module | None = None,
    ignore: Iterable[str] = LANGUAGE_ONLY_PATTERNS,
) -> dict[str, torch.Tensor]:
    """Official BEiT-3 checkpoint -> our state dict (a pure dict-to-dict function).

    Steps, in order: unwrap ``model``/``module``; prune keys matching ``ignore`` (the language-only keys);
    apply ``_RENAME_RULES``; if ``model`` is given and its position table has another size, resize the
    table (``resize_pos_table``).
    """
    state = unwrap_checkpoint(checkpoint)
    # 1. strip the DDP prefix first so the prune patterns see canonical names
    state = {re.sub(_RENAME_RULES[0][0], _RENAME_RULES[0][1], k): v for k, v in state.items()}
    # 2. prune what the vision path never reads
    patterns = [re.compile(p) for p in ignore]
    state = {k: v for k, v in state.items() if not any(p.search(k) for p in patterns)}
    # 3. remaining renames
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        for old, new in _RENAME_RULES[1:]:
            key = re.sub(old, new, key)
        out[key] = value
    # 4. shape fix: the position table follows the model's image size
    if model is not None and _POS_KEY in out:
        want = model.state_dict()[_POS_KEY].shape
        table = out[_POS_KEY]
        if table.ndim == 2 and table.shape[1] == want[1] and table.shape[0] != want[0]:
            extra = getattr(getattr(model, "cfg", None), "pos_offset", 2) + 1
            out[_POS_KEY] = resize_pos_table(table, want[0] - extra, num_extra=extra)
    return out


def load_checkpoint_into(
    model: nn.Module,
    checkpoint: Mapping[str, Any],
    *,
    ignore: Iterable[str] = LANGUAGE_ONLY_PATTERNS,
    allow_missing: Iterable[str] = (),
) -> list[str]:
    """Strictly load an official checkpoint (or a ``state_dict`` in it) into ``model``.

    Every key the model has must be present with the right shape, except keys matching ``allow_missing``
    (regexes; e.g. a head trained from scratch). Keys matching ``ignore`` are dropped by name; any other
    extra key is an error. Returns the model keys that were left at their initial values.

    Raises:
        CheckpointError: naming the missing, unexpected or mismatched keys (in checkpoint naming).
    """
    state = checkpoint_filter_fn(checkpoint, model, ignore)
    own = model.state_dict()
    allowed = [re.compile(p) for p in allow_missing]

    def may_be_missing(key: str) -> bool:
        return any(p.search(key) for p in allowed)

    require_fit(own, state, "BEiT-3 checkpoint", to_checkpoint_key, may_be_missing)
    model.load_state_dict(state, strict=False)
    return [k for k in own if k not in state]
