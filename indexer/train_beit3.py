"""Contrastive fine-tuning of the BEiT-3 embedder (``roboeye train embedder``), after the RoboLLM recipe.

Recipe (``shared/notes/official-code-facts.md`` section 1.2): symmetric InfoNCE between query images and a
reference image of the same item, in-batch negatives, learnable temperature (``logit_scale`` initialised at
log(1/0.07)); AdamW (betas 0.9/0.999, eps 1e-8, lr 2e-4, weight decay 0.05 except 1-D parameters, biases,
cls token, position table and logit_scale), layer-wise lr decay 0.65, linear warm-up then cosine decay to
``min_lr``; mixed precision on CUDA only (bf16 autocast where supported, else fp16 with GradScaler).

Differences from the official code, on purpose: the embeddings are L2-normalised before the loss (the
backend compares unit vectors; RoboEye's ClipLoss takes raw vectors), and every batch holds distinct items,
so no in-batch "negative" is in fact a positive.

Data: a folder with ``manifest.csv`` (``path,object_id,view_or_role``), as in ``shared/datasets/*``. Rows
whose ``view_or_role`` equals ``ref_view`` are the catalog references; all other rows of those objects
are queries. Checkpoints (``last.pt``) are written atomically and are official-format files the ``beit3``
backend can load directly (weights under ``model``; optimiser state beside it).

Legend: B batch, C channels.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn

from indexer.training import MixedPrecision, lr_at
from roboeye.backends.beit3_embedder import preprocess
from roboeye.errors import CheckpointError, InvalidInputError
from roboeye.models.beit3 import (
    LANGUAGE_ONLY_PATTERNS,
    MULTIVIEW_HEAD_PATTERNS,
    Beit3Retrieval,
    create_model,
    load_checkpoint_into,
    to_checkpoint_key,
)
from roboeye.models.checkpoint_files import read_checkpoint_file, torch_save_atomic

__all__ = [
    "TrainConfig",
    "TrainResult",
    "train_embedder",
    "clip_loss",
    "param_groups_lrd",
]

LAST_CHECKPOINT = "last.pt"


@dataclass
class TrainConfig:
    """Settings of one fine-tuning run (defaults: the RoboLLM/RoboEye recipe on BEiT-3 base)."""

    # data
    data_root: str = ""  # folder holding manifest.csv
    ref_view: str = "pose_deg:0"  # view_or_role value of the catalog reference rows
    max_objects: int | None = None  # use only the first N object ids (sorted), None = all
    augment: bool = True  # RandomResizedCrop(scale 0.5-1, bicubic) + horizontal flip on queries and refs
    # model
    variant: str = "beit3_base_patch16_224"
    checkpoint: str | None = None  # official BEiT-3 checkpoint to start from; None = seeded random init
    pooling: str = "cls"  # "cls" or "mean_patch"
    img_size: int | None = None  # None = the variant's
    drop_path: float = 0.2  # stochastic depth rate
    # optimisation
    epochs: int = 30
    batch_size: int = 128  # distinct items per batch (clamped to the number of items)
    lr: float = 2e-4
    min_lr: float = 1e-6
    warmup_epochs: float = 3.0
    weight_decay: float = 0.05
    layer_decay: float = 0.65
    logit_scale_init: float = math.log(1 / 0.07)
    # run
    output_dir: str = "runs/beit3"
    device: str = "cpu"
    seed: int = 0
    resume: bool = True  # continue from output_dir/last.pt when it exists
    save_every: int = 0  # also checkpoint every N steps (0: at the end of each epoch only)
    stop_after_steps: int | None = None  # stop early (after checkpointing); for tests and time-boxed runs


@dataclass
class TrainResult:
    losses: list[float] = field(default_factory=list)  # one per step run in this call
    step: int = 0  # global step reached
    checkpoint: Path | None = None
    resumed_from_step: int = 0


# ----------------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------------


class PairData:
    """Reference and query images per object, loaded once into memory as RGB uint8 arrays."""

    def __init__(self, root: Path, ref_view: str, max_objects: int | None) -> None:
        manifest = root / "manifest.csv"
        if not manifest.exists():
            raise InvalidInputError(f"{manifest} not found: data_root must hold a manifest.csv")
        refs: dict[str, list[str]] = {}
        queries: dict[str, list[str]] = {}
        with open(manifest, newline="") as f:
            for row in csv.DictReader(f):
                target = refs if row["view_or_role"] == ref_view else queries
                target.setdefault(row["object_id"], []).append(row["path"])
        objects = sorted(o for o in refs if queries.get(o))
        if max_objects is not None:
            objects = objects[:max_objects]
        if len(objects) < 2:
            raise InvalidInputError(
                f"need at least 2 objects with a {ref_view!r} reference and queries in {manifest}, "
                f"found {len(objects)}"
            )
        self.objects = objects

        def load(rel: str) -> np.ndarray:
            with Image.open(root / rel) as im:
                return np.asarray(im.convert("RGB"))

        self.refs = [[load(p) for p in refs[o]] for o in objects]
        self.queries = [[load(p) for p in queries[o]] for o in objects]
        self.num_queries = sum(len(q) for q in self.queries)


def _random_resized_crop(img: np.ndarray, rng: np.random.Generator, scale=(0.5, 1.0)) -> np.ndarray:
    """RandomResizedCrop box sampling (area fraction in ``scale``, aspect 3/4..4/3) and a random mirror."""
    h, w = img.shape[:2]
    area = h * w
    for _ in range(10):
        target = area * rng.uniform(*scale)
        aspect = math.exp(rng.uniform(math.log(3 / 4), math.log(4 / 3)))
        cw, ch = int(round(math.sqrt(target * aspect))), int(round(math.sqrt(target / aspect)))
        if 0 < cw <= w and 0 < ch <= h:
            top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
            img = img[top : top + ch, left : left + cw]
            break
    if rng.random() < 0.5:
        img = img[:, ::-1]
    return np.ascontiguousarray(img)


def _batch(
    data: PairData, cfg: TrainConfig, step: int, batch: int
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Batch ``step``: ``batch`` distinct objects, one query and one reference each (seeded by step)."""
    rng = np.random.default_rng([cfg.seed, step])
    picks = rng.choice(len(data.objects), size=batch, replace=False)
    q = [data.queries[i][int(rng.integers(len(data.queries[i])))] for i in picks]
    r = [data.refs[i][int(rng.integers(len(data.refs[i])))] for i in picks]
    if cfg.augment:
        q = [_random_resized_crop(x, rng) for x in q]
        r = [_random_resized_crop(x, rng) for x in r]
    return q, r


# ----------------------------------------------------------------------------------------------------
# Loss and parameter groups
# ----------------------------------------------------------------------------------------------------


def clip_loss(query: torch.Tensor, ref: torch.Tensor, logit_scale: torch.Tensor) -> torch.Tensor:
    """Symmetric InfoNCE: query (B, C) and ref (B, C) unit rows, row i of each is a positive pair."""
    logits = logit_scale.exp() * query @ ref.t()  # (B, B)
    labels = torch.arange(query.shape[0], device=query.device)
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels))


def _layer_id(name: str, depth: int) -> int:
    """0 for embeddings, i + 1 for encoder layer i, depth + 1 for the final norm, heads and temperature."""
    if name.startswith(("beit3.vision_embed.", "beit3.encoder.embed_positions.")):
        return 0
    m = re.match(r"beit3\.encoder\.layers\.(\d+)\.", name)
    return int(m.group(1)) + 1 if m else depth + 1


def _no_weight_decay(name: str, param: torch.Tensor) -> bool:
    return (
        param.ndim <= 1
        or name.endswith(".bias")
        or name in ("beit3.vision_embed.cls_token", "beit3.encoder.embed_positions.weight", "logit_scale")
    )


def param_groups_lrd(
    named_params: Sequence[tuple[str, nn.Parameter]], depth: int, weight_decay: float, layer_decay: float
) -> list[dict[str, Any]]:
    """AdamW groups by (layer, decay): lr_scale = layer_decay ** (depth + 1 - layer_id)."""
    groups: dict[tuple[int, bool], dict[str, Any]] = {}
    for name, p in named_params:
        if not p.requires_grad:
            continue
        lid, no_wd = _layer_id(name, depth), _no_weight_decay(name, p)
        g = groups.setdefault(
            (lid, no_wd),
            {
                "params": [],
                "names": [],
                "weight_decay": 0.0 if no_wd else weight_decay,
                "lr_scale": layer_decay ** (depth + 1 - lid),
            },
        )
        g["params"].append(p)
        g["names"].append(name)
    return [groups[k] for k in sorted(groups)]


# ----------------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------------


class _Contrastive(nn.Module):
    """The embedder plus the learnable temperature; ``state`` uses official checkpoint names."""

    def __init__(self, model: Beit3Retrieval, logit_scale_init: float) -> None:
        super().__init__()
        self.model = model
        self.logit_scale = nn.Parameter(torch.tensor(float(logit_scale_init)))

    def named_training_params(self) -> list[tuple[str, nn.Parameter]]:
        return list(self.model.named_parameters()) + [("logit_scale", self.logit_scale)]

    def official_state(self) -> dict[str, torch.Tensor]:
        sd = {to_checkpoint_key(k): v.detach().cpu().clone() for k, v in self.model.state_dict().items()}
        sd["logit_scale"] = self.logit_scale.detach().cpu().clone()
        return sd


def _save(
    path: Path,
    net: _Contrastive,
    opt: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    step: int,
    cfg: TrainConfig,
) -> None:
    torch_save_atomic(
        {
            "model": net.official_state(),  # loadable by the beit3 backend as is
            "optimizer": opt.state_dict(),
            "scaler": scaler.state_dict(),
            "step": step,
            "torch_rng": torch.get_rng_state(),
            "train_config": asdict(cfg),
        },
        path,
    )


# ----------------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------------


def train_embedder(cfg: TrainConfig, log: Callable[[str], None] = print) -> TrainResult:
    """Fine-tune; returns the per-step losses of this call, the step reached and the checkpoint path."""
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    data = PairData(Path(cfg.data_root), cfg.ref_view, cfg.max_objects)
    batch = min(cfg.batch_size, len(data.objects))
    steps_per_epoch = max(1, data.num_queries // batch)
    total = steps_per_epoch * cfg.epochs
    warmup = int(round(cfg.warmup_epochs * steps_per_epoch))

    overrides: dict[str, Any] = {"pooling": cfg.pooling, "drop_path_rate": cfg.drop_path}
    if cfg.img_size is not None:
        overrides["img_size"] = cfg.img_size
    model = create_model(cfg.variant, seed=cfg.seed, **overrides)
    net = _Contrastive(model, cfg.logit_scale_init)

    out_dir = Path(cfg.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    last = out_dir / LAST_CHECKPOINT
    resume = cfg.resume and last.exists()
    if resume:
        state = read_checkpoint_file(str(last))
        load_checkpoint_into(model, state, ignore=LANGUAGE_ONLY_PATTERNS)
        net.logit_scale.data.copy_(state["model"]["logit_scale"])
    elif cfg.checkpoint:
        # Pretraining checkpoints have no retrieval head: the head of our pooling may start fresh.
        other_head = r"^vision_head\." if cfg.pooling == "mean_patch" else r"^fc_norm\."
        fresh = load_checkpoint_into(
            model,
            read_checkpoint_file(cfg.checkpoint),
            ignore=LANGUAGE_ONLY_PATTERNS + MULTIVIEW_HEAD_PATTERNS + (other_head,),
            allow_missing=(r"^vision_head\.", r"^fc_norm\."),
        )
        if fresh:
            log(f"initialised from {cfg.checkpoint}; new head parameters: {', '.join(fresh)}")
    net.to(device).train()

    groups = param_groups_lrd(net.named_training_params(), model.cfg.depth, cfg.weight_decay, cfg.layer_decay)
    opt = torch.optim.AdamW(
        [{k: v for k, v in g.items() if k != "names"} for g in groups],
        lr=cfg.lr,
        betas=(0.9, 0.999),
        eps=1e-8,
    )
    precision = MixedPrecision.on(device, "auto")

    step = 0
    if resume:
        try:
            opt.load_state_dict(state["optimizer"])
            if state.get("scaler"):  # empty or None when the run had no fp16 loss scaling
                precision.scaler.load_state_dict(state["scaler"])
            step = int(state["step"])
            torch.set_rng_state(state["torch_rng"])
        except (KeyError, ValueError) as exc:
            raise CheckpointError(f"{last} is not a resumable training checkpoint: {exc}") from exc
        log(f"resumed from {last} at step {step}")
    result = TrainResult(resumed_from_step=step, step=step)

    img = model.cfg.img_size
    while step < total:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, total, warmup, cfg.lr, cfg.min_lr) * g["lr_scale"]
        queries, refs = _batch(data, cfg, step, batch)
        x = preprocess(queries + refs, img).to(device)  # (2B, 3, s, s)
        with precision.autocast():
            emb = net.model(x).embedding.float()  # (2B, C), unit rows
            loss = clip_loss(emb[:batch], emb[batch:], net.logit_scale)
        precision.step(loss, opt)
        with torch.no_grad():
            net.logit_scale.clamp_(0, math.log(100))  # CLIP's cap on the temperature
        step += 1
        result.losses.append(float(loss.detach()))
        if step % steps_per_epoch == 0 or step == total:
            epoch = step // steps_per_epoch
            log(f"epoch {epoch}/{cfg.epochs} step {step}/{total} loss {result.losses[-1]:.4f}")
        stopping = cfg.stop_after_steps is not None and len(result.losses) >= cfg.stop_after_steps
        periodic = bool(cfg.save_every) and step % cfg.save_every == 0
        if step % steps_per_epoch == 0 or step == total or stopping or periodic:
            _save(last, net, opt, precision.scaler, step, cfg)
            result.checkpoint = last
        if stopping:
            break
    result.step = step
    return result
