"""Train the RoboEye bottleneck adapters of the VGGT matcher.

Method (RoboEye ``VGGTforRerank``): for each training query, the highest-ranked correct candidate
and the three highest-ranked wrong ones of its 2D top K form four (query, candidate) pairs; their
scores (mean reference-frame confidence over the query's SIFT keypoints) are the logits of a
4-way cross-entropy with target 0. Only the adapters train; the aggregator and the DPT feature
extractor are frozen and run without autograd. Mixed precision on CUDA (bf16 autocast by default,
or fp16 with a GradScaler as published); plain float32 on CPU. AdamW, linear warmup then cosine.

Samples are ``TrainSample(query, candidates)`` with candidates in 2D rank order, so the pipeline
can feed real 2D top-K lists; ``coil100_samples`` builds a small set from COIL-100 for tests.

State is checkpointed atomically to ``<out>/train_state.pt`` (adapters, optimiser, scheduler,
scaler, RNG, step, losses) and the adapters alone to ``<out>/adapters.pt``; ``resume=True``
continues from the last state.
"""

from __future__ import annotations

import math
import random
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from indexer.training import MixedPrecision, lr_at
from roboeye.models.checkpoint_files import torch_save_atomic
from roboeye.models.vggt.checkpoint import adapter_state_dict, check_state_dict, save_adapters
from roboeye.models.vggt.model import VGGTMatcher
from roboeye.models.vggt.preprocess import preprocess_pad, sift_keypoints

NUM_NEGATIVES = 3


@dataclass
class Candidate:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    correct: bool  # same item as the query


@dataclass
class TrainSample:
    query: np.ndarray  # (H, W, 3) uint8 RGB
    candidates: list[Candidate]  # the 2D top K, best first


@dataclass
class TrainConfig:
    epochs: int = 30
    batch_size: int = 8  # queries per step (4 pairs each)
    lr: float = 5e-5
    weight_decay: float = 0.05
    warmup_epochs: int = 3
    min_lr: float = 1e-6
    amp: str = "bf16"  # on CUDA, one of training.AMP_MODES ("fp16" adds a GradScaler); CPU: float32
    seed: int = 0
    save_every: int = 0  # steps between checkpoints (0: end of every epoch only)
    cache_features: bool = False  # keep the frozen DPT feature maps per pair in memory across epochs
    max_keypoints: int = 20


@dataclass
class TrainResult:
    step: int
    epoch: int
    losses: list[float] = field(default_factory=list)  # one per step
    epoch_losses: list[float] = field(default_factory=list)  # mean per epoch
    skipped_samples: int = 0


@dataclass
class _Prepared:
    images: torch.Tensor  # (4, 2, 3, S, S) uint8: query + [positive, 3 negatives]
    points: torch.Tensor  # (N, 2) float32 in the padded frame


def select_pairs(sample: TrainSample) -> list[int] | None:
    """Indices of [highest-ranked correct, three highest-ranked wrong] candidates, or None if impossible."""
    pos = next((i for i, c in enumerate(sample.candidates) if c.correct), None)
    neg = [i for i, c in enumerate(sample.candidates) if not c.correct][:NUM_NEGATIVES]
    if pos is None or len(neg) < NUM_NEGATIVES:
        return None
    return [pos, *neg]


def prepare_samples(
    samples: Sequence[TrainSample], image_size: int, patch: int = 14, max_keypoints: int = 20
) -> tuple[list[_Prepared], int]:
    """Preprocess once: pad-mode images and query SIFT points. Returns (prepared, number skipped)."""
    out, skipped = [], 0
    for s in samples:
        idx = select_pairs(s)
        q_img, geo = preprocess_pad(s.query, image_size, patch)
        pts = geo.map_points(sift_keypoints(s.query, max_keypoints))
        if idx is None or len(pts) == 0:
            skipped += 1
            continue
        cands = [preprocess_pad(s.candidates[i].image, image_size, patch)[0] for i in idx]
        imgs = np.stack([np.stack([q_img, c]) for c in cands])  # (4, 2, 3, S, S)
        out.append(_Prepared(torch.from_numpy(imgs), torch.from_numpy(pts)))
    return out, skipped


def _collate(batch: Sequence[_Prepared]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> images (4B, 2, 3, S, S) float in [0,1], points (4B, N, 2), mask (4B, N), pair-major per query."""
    n = max(len(p.points) for p in batch)
    pts, mask = [], []
    for p in batch:
        k = len(p.points)
        padded = torch.cat([p.points, p.points[:1].expand(n - k, 2)])  # pad with a real point, masked out
        m = torch.arange(n) < k
        pts.append(padded.unsqueeze(0).expand(4, -1, -1))
        mask.append(m.unsqueeze(0).expand(4, -1))
    images = torch.cat([p.images for p in batch]).float() / 255.0
    return images, torch.cat(pts), torch.cat(mask)


def pair_scores(
    model: VGGTMatcher,
    images: torch.Tensor,
    points: torch.Tensor,
    mask: torch.Tensor,
    fmaps: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scores (P,) of P pairs with grads through the tracker only; also returns the frozen fmaps."""
    H, W = images.shape[-2:]
    if fmaps is None:
        with torch.no_grad():
            tokens, psi = model.aggregator(images, layers=model.track_head.layers_used)
            fmaps = model.track_head.feature_extractor(tokens, (H, W), psi)  # (P, 2, F, H/2, W/2)
    _, _, conf = model.track_head.tracker(points, fmaps, iters=model.track_head.iters)
    m = mask.to(conf.dtype)
    score = (conf[:, 1] * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)  # (P,)
    return score, fmaps


def train_matcher(
    model: VGGTMatcher,
    samples: Sequence[TrainSample],
    cfg: TrainConfig,
    out_dir: str | Path,
    resume: bool = True,
    image_size: int | None = None,
    max_steps: int | None = None,
) -> TrainResult:
    """Train the adapters of ``model`` in place; returns the loss history (including resumed steps).

    ``max_steps`` stops early (after that many total steps), e.g. to simulate an interrupted run.
    """
    params = model.adapter_parameters()
    if not params:
        raise ValueError("the model has no adapters: build it with adapters enabled")
    out_dir = Path(out_dir)
    device = next(iter(params.values())).device
    image_size = image_size or model.cfg.aggregator.img_size
    prepared, skipped = prepare_samples(
        samples, image_size, model.cfg.aggregator.patch_size, cfg.max_keypoints
    )
    if not prepared:
        raise ValueError(
            f"no usable training sample ({skipped} skipped: each needs a correct candidate, "
            f"{NUM_NEGATIVES} wrong ones and at least one SIFT keypoint)"
        )
    steps_per_epoch = math.ceil(len(prepared) / cfg.batch_size)
    decay = [p for n, p in params.items() if p.ndim >= 2]
    no_decay = [p for n, p in params.items() if p.ndim < 2]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr,
    )
    total, warmup = max(1, cfg.epochs * steps_per_epoch), cfg.warmup_epochs * steps_per_epoch
    floor = cfg.min_lr / cfg.lr if cfg.lr > 0 else 0.0
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_at(step, total, warmup, 1.0, floor))
    precision = MixedPrecision.on(device, cfg.amp)
    scaler = precision.scaler
    result = TrainResult(step=0, epoch=0, skipped_samples=skipped)
    torch.manual_seed(cfg.seed)
    state_path = out_dir / "train_state.pt"
    if resume and state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=False)
        own = {k: v for k, v in model.state_dict().items() if k in params}
        check_state_dict(own, st["adapters"], f"training state {state_path}")
        model.load_state_dict(st["adapters"], strict=False)
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        scaler.load_state_dict(st["scaler"])
        torch.set_rng_state(st["rng"])
        result = TrainResult(**st["result"])

    def save_state() -> None:
        torch_save_atomic(
            {
                "adapters": adapter_state_dict(model),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "scaler": scaler.state_dict(),
                "rng": torch.get_rng_state(),
                "result": asdict(result),
                "config": asdict(cfg),
                "model_config": model.cfg.to_dict(),
            },
            state_path,
        )
        save_adapters(model, out_dir / "adapters.pt", extra={"step": result.step, "epoch": result.epoch})

    cache: dict[int, torch.Tensor] = {}
    model.eval()  # frozen parts: eval; adapters: train mode (dropout) below
    for m in model.modules():
        if type(m).__name__ == "Adapter":
            m.train()
    while result.epoch < cfg.epochs:
        order = random.Random(cfg.seed + result.epoch).sample(range(len(prepared)), len(prepared))
        start = result.step - result.epoch * steps_per_epoch  # > 0 only when resuming mid-epoch
        epoch_losses = []
        for b in range(start, steps_per_epoch):
            if max_steps is not None and result.step >= max_steps:
                save_state()
                return result
            idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            images, points, mask = _collate([prepared[i] for i in idx])
            images, points, mask = images.to(device), points.to(device), mask.to(device)
            fmaps = (
                torch.cat([cache[i] for i in idx]).to(device)
                if cfg.cache_features and all(i in cache for i in idx)
                else None
            )
            with precision.autocast():
                scores, fm = pair_scores(model, images, points, mask, fmaps)
                logits = scores.float().view(len(idx), 4)  # (B, 4): [positive, 3 negatives]
                loss = F.cross_entropy(logits, torch.zeros(len(idx), dtype=torch.long, device=device))
            if cfg.cache_features and fmaps is None:
                for j, i in enumerate(idx):
                    cache[i] = fm[4 * j : 4 * j + 4].detach().cpu()
            precision.step(loss, opt)
            sched.step()
            result.step += 1
            result.losses.append(float(loss.detach()))
            epoch_losses.append(float(loss.detach()))
            if cfg.save_every and result.step % cfg.save_every == 0:
                save_state()
        done = result.losses[result.epoch * steps_per_epoch : (result.epoch + 1) * steps_per_epoch]
        result.epoch_losses.append(float(np.mean(done)) if done else float("nan"))
        result.epoch += 1
        save_state()
    model.eval()
    return result


# -- COIL-100 samples for tests and smoke runs ---------------------------------------------------
_COIL_NAME = re.compile(r"^obj(\d+)__(\d+)\.(?:png|jpg)$")


def coil100_samples(
    root: str | Path,
    objects: Sequence[int],
    query_poses: Sequence[int],
    catalog_poses: Sequence[int] = (0, 90, 180, 270),
    num_candidates: int = 8,
    seed: int = 0,
) -> list[TrainSample]:
    """Queries = ``query_poses`` of each object; candidates = catalog poses of the same object (correct,
    nearest pose first) and of other objects (wrong), mixed in a seeded order standing in for 2D top K."""
    import cv2

    root = Path(root)
    folder = root / "images" if (root / "images").is_dir() else root
    files: dict[tuple[int, int], Path] = {}
    for p in folder.iterdir():
        m = _COIL_NAME.match(p.name)
        if m:
            files[(int(m.group(1)), int(m.group(2)))] = p

    def load(obj: int, pose: int) -> np.ndarray | None:
        p = files.get((obj, pose))
        if p is None:
            return None
        return cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)

    rng = random.Random(seed)
    catalog = {(o, c): load(o, c) for o in objects for c in catalog_poses}
    samples = []
    for obj in objects:
        for pose in query_poses:
            q = load(obj, pose)
            if q is None:
                continue
            own = sorted(
                (c for c in catalog_poses if catalog[(obj, c)] is not None),
                key=lambda c: min(abs(c - pose), 360 - abs(c - pose)),
            )
            others = [
                (o, c) for o in objects if o != obj for c in catalog_poses if catalog[(o, c)] is not None
            ]
            rng.shuffle(others)
            cands = [Candidate(catalog[(obj, c)], True) for c in own[:2]]
            cands += [Candidate(catalog[k], False) for k in others[: max(0, num_candidates - len(cands))]]
            rng.shuffle(cands)
            samples.append(TrainSample(q, cands))
    return samples
