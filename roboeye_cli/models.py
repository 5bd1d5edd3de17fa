"""``roboeye parity`` and ``roboeye train``: the deep models (they load torch)."""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path
from typing import Any, TypeVar

from indexer import train_beit3, train_vggt
from indexer.training import AMP_MODES
from roboeye.models import beit3_parity, vggt_parity
from roboeye.models.devices import resolve_device
from roboeye.models.vggt.builder import build_matcher, config_for

Config = TypeVar("Config")


def add_commands(commands: argparse._SubParsersAction) -> None:
    parity = commands.add_parser("parity", help="check a model against official-code fixtures")
    parity_models = parity.add_subparsers(dest="model", required=True)
    beit3 = parity_models.add_parser(
        "beit3", help="BEiT-3 vision path against a beit3_tiny.pt-format fixture"
    )
    _add_parity_arguments(beit3, "beit3_tiny.pt")
    beit3.set_defaults(func=lambda args: beit3_parity.run_parity(args.fixture, args.threads))
    vggt = parity_models.add_parser(
        "vggt", help="VGGT aggregator + track head against a vggt_tiny.pt fixture"
    )
    _add_parity_arguments(vggt, "vggt_tiny.pt")
    vggt.set_defaults(func=lambda args: vggt_parity.run_parity(args.fixture, args.threads))

    train_models = commands.add_parser("train", help="fine-tune a deep backend").add_subparsers(
        dest="model", required=True
    )
    embedder = train_models.add_parser("embedder", help="contrastive fine-tuning of the BEiT-3 embedder")
    _add_train_embedder_arguments(embedder)
    embedder.set_defaults(func=_train_embedder)
    matcher = train_models.add_parser("matcher", help="train the VGGT matcher's bottleneck adapters")
    _add_train_matcher_arguments(matcher)
    matcher.set_defaults(func=_train_matcher)


def _add_parity_arguments(parser: argparse.ArgumentParser, fixture_format: str) -> None:
    parser.add_argument(
        "--fixture",
        required=True,
        type=Path,
        help=f"parity fixture in the format of shared/fixtures/{fixture_format}",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")


def _config(cls: type[Config], args: argparse.Namespace, **given: Any) -> Config:
    """A ``cls`` dataclass from the flags named as its fields (``--batch-size`` -> ``batch_size``), then
    ``given``; a field without a flag keeps its default."""
    flags = {f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)}
    return cls(**{**flags, **given})


def _add_train_embedder_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``roboeye train embedder`` (one per TrainConfig field)."""
    d = train_beit3.TrainConfig()
    a = parser.add_argument
    a("--data-root", required=True, help="dataset folder holding manifest.csv (path,object_id,view_or_role)")
    a("--ref-view", default=d.ref_view, help=f"view_or_role of the catalog references (default {d.ref_view})")
    a("--max-objects", type=int, default=d.max_objects, help="use only the first N objects")
    a("--no-augment", action="store_true", help="disable RandomResizedCrop + flip")
    a("--variant", default=d.variant, help=f"model variant (default {d.variant})")
    a("--checkpoint", default=d.checkpoint, help="official BEiT-3 checkpoint to start from (default: none)")
    a("--pooling", choices=("cls", "mean_patch"), default=d.pooling, help="embedding head")
    a("--img-size", type=int, default=d.img_size, help="input side in pixels (default: the variant's)")
    a("--drop-path", type=float, default=d.drop_path, help=f"stochastic depth (default {d.drop_path})")
    a("--epochs", type=int, default=d.epochs, help=f"epochs (default {d.epochs})")
    a("--batch-size", type=int, default=d.batch_size, help=f"items per batch (default {d.batch_size})")
    a("--lr", type=float, default=d.lr, help=f"peak learning rate (default {d.lr})")
    a("--min-lr", type=float, default=d.min_lr, help=f"final learning rate (default {d.min_lr})")
    a("--warmup-epochs", type=float, default=d.warmup_epochs, help="linear warm-up length in epochs")
    a("--weight-decay", type=float, default=d.weight_decay, help=f"AdamW decay (default {d.weight_decay})")
    a("--layer-decay", type=float, default=d.layer_decay, help=f"layer-wise lr decay ({d.layer_decay})")
    a("--output-dir", default=d.output_dir, help="where last.pt is written")
    a("--device", default=d.device, help="torch device (mixed precision only on cuda)")
    a("--seed", type=int, default=d.seed, help="seed of init and batch sampling")
    a("--no-resume", action="store_true", help="start over even if output-dir/last.pt exists")
    a("--save-every", type=int, default=d.save_every, help="also checkpoint every N steps")
    a("--stop-after-steps", type=int, default=d.stop_after_steps, help="stop after N steps of this run")


def _train_embedder(args: argparse.Namespace) -> int:
    cfg = _config(train_beit3.TrainConfig, args, augment=not args.no_augment, resume=not args.no_resume)
    result = train_beit3.train_embedder(cfg)
    print(f"done: step {result.step}, checkpoint {result.checkpoint}")
    return 0


def _add_train_matcher_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``roboeye train matcher``: the model, COIL-100 samples and the TrainConfig fields."""
    d = train_vggt.TrainConfig()
    a = parser.add_argument
    a("--checkpoint", required=True, type=Path, help="official VGGT model.pt (or same keys)")
    a("--variant", default="vggt_1b", help="vggt_1b (default) or vggt_tiny")
    a("--out", required=True, type=Path, help="folder for train_state.pt and adapters.pt")
    a("--coil100", required=True, type=Path, help="COIL-100 folder to build training samples from")
    a("--objects", type=int, nargs="+", default=list(range(2, 12)), help="COIL-100 object ids")
    a("--query-poses", type=int, nargs="+", default=[30, 60, 120, 150], help="COIL-100 poses used as queries")
    a("--image-size", type=int, help="padded image side (default: the variant's img_size)")
    a("--epochs", type=int, default=d.epochs, help=f"training epochs (default {d.epochs})")
    a("--batch-size", type=int, default=d.batch_size, help=f"queries per step, 4 pairs each ({d.batch_size})")
    a("--lr", type=float, default=d.lr, help=f"peak learning rate, AdamW (default {d.lr})")
    a("--warmup-epochs", type=int, default=d.warmup_epochs, help=f"linear warm-up epochs ({d.warmup_epochs})")
    a("--amp", choices=AMP_MODES, default=d.amp, help=f"mixed precision on CUDA (default {d.amp})")
    a("--device", default="auto", help="auto, cpu or cuda[:i]")
    a("--no-resume", action="store_true", help="start afresh even if train_state.pt exists")
    a("--cache-features", action="store_true", help="cache frozen DPT maps across epochs")


def _train_matcher(args: argparse.Namespace) -> int:
    device = resolve_device(args.device)
    model = build_matcher(config_for(args.variant, adapters=True), args.checkpoint, device=device)
    samples = train_vggt.coil100_samples(args.coil100, args.objects, args.query_poses)
    cfg = _config(train_vggt.TrainConfig, args)
    res = train_vggt.train_matcher(
        model, samples, cfg, args.out, resume=not args.no_resume, image_size=args.image_size
    )
    for e, loss in enumerate(res.epoch_losses):
        print(f"epoch {e}: mean loss {loss:.4f}")
    print(f"{res.step} steps, {res.skipped_samples} samples skipped; adapters in {args.out / 'adapters.pt'}")
    return 0
