"""Parity of our BEiT-3: compare it against a fixture made by the official code.

The fixture format is ``shared/fixtures/beit3_tiny.pt`` (README section 1): ``config``, ``state_dict``,
``input``, ``encoder_out``, ``cls``, ``cls_normalized``, ``intermediates`` and a ``pos_interp`` case whose
model is rebuilt at another image size and loaded through the interpolating loader.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from roboeye.errors import CheckpointError
from roboeye.models.beit3 import Beit3Config, Beit3Retrieval, load_checkpoint_into

# The tolerances parity must meet (set, not measured): float32 CPU, thread count and SDPA kernel
# differences stay far below them.
ATOL_DEFAULT = 1e-5  # encoder_out, cls, intermediates, position table
ATOL_NORMALIZED = 1e-6  # cls_normalized


@dataclass(frozen=True)
class ParityRow:
    """One compared tensor: its name, max |ours - official| and the tolerance it must stay within."""

    name: str
    max_abs_diff: float
    atol: float

    @property
    def ok(self) -> bool:
        return self.max_abs_diff <= self.atol


def _max_abs_diff(name: str, ours: torch.Tensor, theirs: torch.Tensor) -> float:
    if tuple(ours.shape) != tuple(theirs.shape):
        raise ValueError(f"{name}: our shape {tuple(ours.shape)}, fixture's {tuple(theirs.shape)}")
    return float((ours.detach().float() - theirs.float()).abs().max())


def compare_to_fixture(fixture: dict[str, Any]) -> list[ParityRow]:
    """Run our model on every case of a loaded fixture and return one row per stored output."""
    cfg = Beit3Config.from_official(fixture["config"], pooling="cls")
    checkpoint = {"model": fixture["state_dict"]}
    rows: list[ParityRow] = []

    def add(name: str, ours: torch.Tensor, theirs: torch.Tensor, atol: float = ATOL_DEFAULT) -> None:
        rows.append(ParityRow(name, _max_abs_diff(name, ours, theirs), atol))

    model = Beit3Retrieval(cfg).eval()
    load_checkpoint_into(model, checkpoint)
    with torch.no_grad():
        out = model(fixture["input"], keep_intermediates=True)
    add("encoder_out", out.encoder_out, fixture["encoder_out"])
    add("cls", out.pooled, fixture["cls"])
    add("cls_normalized", out.embedding, fixture["cls_normalized"], ATOL_NORMALIZED)
    for name, ref in fixture.get("intermediates", {}).items():
        if name not in out.intermediates:
            raise ValueError(f"fixture intermediate {name!r} is not produced by our model")
        add(f"intermediates.{name}", out.intermediates[name], ref)

    case = fixture.get("pos_interp")
    if case is not None:
        interp = Beit3Retrieval(replace(cfg, img_size=int(case["img_size"]))).eval()
        load_checkpoint_into(interp, checkpoint)  # resizes the position table
        add("pos_interp.table", interp.beit3.encoder.embed_positions.weight, case["embed_positions_A_weight"])
        with torch.no_grad():
            o = interp(case["input"])
        add("pos_interp.encoder_out", o.encoder_out, case["encoder_out"])
        add("pos_interp.cls", o.pooled, case["cls"])
        add("pos_interp.cls_normalized", o.embedding, case["cls_normalized"], ATOL_NORMALIZED)
    return rows


def run_parity(fixture: Path, threads: int = 2) -> int:
    """Print max abs differences per output; 0 if all are within tolerance, 1 if not, 2 if unusable."""
    torch.set_num_threads(max(1, threads))
    try:
        loaded = torch.load(fixture, map_location="cpu", weights_only=True)
        cfg = Beit3Config.from_official(loaded["config"], pooling="cls")
        print(
            f"model: embed {cfg.embed_dim} depth {cfg.depth} heads {cfg.num_heads} ffn {cfg.ffn_dim} "
            f"img {cfg.img_size} patch {cfg.patch_size}; input {list(loaded['input'].shape)}, "
            f"encoder_out {list(loaded['encoder_out'].shape)}"
        )
        rows = compare_to_fixture(loaded)
    except (CheckpointError, KeyError, ValueError) as exc:
        print(f"cannot run parity on {fixture}: {type(exc).__name__}: {exc}")
        return 2
    width = max(len(r.name) for r in rows)
    for r in rows:
        verdict = "ok" if r.ok else "FAIL"
        print(f"{r.name:<{width}}  max_abs_diff={r.max_abs_diff:.3e}  atol={r.atol:.0e}  {verdict}")
    failed = [r.name for r in rows if not r.ok]
    if failed:
        print(f"parity FAILED for {len(failed)} of {len(rows)} outputs: {', '.join(failed)}")
        return 1
    print(f"parity ok: {len(rows)} outputs within tolerance")
    return 0
