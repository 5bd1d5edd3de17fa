"""``beit3`` global embedder: the BEiT-3 vision tower behind the ``GlobalEmbedder`` interface.

Preprocessing is the official BEiT-3 eval transform, ``Resize((s, s), BICUBIC) -> ToTensor ->
Normalize(0.5, 0.5)``, a squash without crop. The resize uses PIL's bicubic filter on the uint8 image, which
is what torchvision's ``Resize`` does on PIL images (the official pipeline), so no torchvision is needed.

Multi-view fusion (``fusion``):
  * ``"mean"``: the base-class mean of the per-view unit vectors (works with any checkpoint);
  * ``"mlp"``: RoboEye's trained ``armbench3t1`` head. Query views go through the per-view poolers and the
    fusion MLP (``embed_views``); catalog images go through ``ref_vision_pooler`` (``embed``). The fusion
    needs the raw [CLS] tokens, so it cannot run from unit vectors: use ``embed_views`` for queries.

The checkpoint is not copied into a bundle: ``config()`` records its path and sha256, and ``load`` refuses a
checkpoint whose checksum differs.

Legend: N images, S views, C channels, D embedding dimension.
"""

from __future__ import annotations

import inspect
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from roboeye.backends.base import GlobalEmbedder
from roboeye.bundle import sha256_file
from roboeye.errors import BundleError, CheckpointError, InvalidInputError
from roboeye.files import write_atomic
from roboeye.images import check_rgb
from roboeye.models.beit3 import (
    LANGUAGE_ONLY_PATTERNS,
    MULTIVIEW_HEAD_PATTERNS,
    Beit3MultiViewHead,
    create_model,
    load_checkpoint_into,
)
from roboeye.models.checkpoint_files import read_checkpoint_file
from roboeye.models.devices import resolve_device

__all__ = ["Beit3Embedder", "preprocess", "file_sha256"]

Fusion = Literal["mean", "mlp"]
CONFIG_FILE = "beit3_embedder.json"
INPUT_MEAN = (0.5, 0.5, 0.5)  # beit3/datasets.py build_transform (timm IMAGENET_INCEPTION_MEAN)
INPUT_STD = (0.5, 0.5, 0.5)
# Fields that must agree between a bundle's recorded config and the embedder rebuilt from it.
_IDENTITY_FIELDS = ("variant", "pooling", "img_size", "fusion", "checkpoint_sha256", "dim")


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a checkpoint file; a missing file is a CheckpointError."""
    try:
        return sha256_file(Path(path))
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint file not found: {path}") from exc


def preprocess(images: Sequence[np.ndarray], img_size: int) -> torch.Tensor:
    """N RGB uint8 (H, W, 3) arrays -> (N, 3, img_size, img_size) float32, normalised to [-1, 1]."""
    batch = np.empty((len(images), img_size, img_size, 3), dtype=np.uint8)  # (N, s, s, 3)
    for i, img in enumerate(images):
        check_rgb(img, f"image {i}")
        pil = Image.fromarray(np.ascontiguousarray(img))  # (H, W, 3) uint8 -> RGB
        batch[i] = np.asarray(pil.resize((img_size, img_size), Image.Resampling.BICUBIC))
    x = torch.from_numpy(batch).permute(0, 3, 1, 2).float().div_(255.0)  # (N, 3, s, s) in [0, 1]
    mean = torch.tensor(INPUT_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(INPUT_STD).view(1, 3, 1, 1)
    return (x - mean) / std


class Beit3Embedder(GlobalEmbedder):
    """BEiT-3 global embedding: [CLS] through ``vision_head`` (or fc_norm over mean patches), L2-normalised.

    Args:
        checkpoint: official-format checkpoint file (``model``/``module`` state dict, ``beit3.*`` keys).
        variant: a name from ``roboeye.models.beit3.VARIANTS``.
        pooling: ``"cls"`` or ``"mean_patch"``; the checkpoint must hold that head (``vision_head`` or
            ``fc_norm``).
        img_size: square input side; None keeps the variant's (the position table is resized on load).
        device: torch device string; bf16 autocast and channels-last are used only on CUDA.
        batch_size: images per forward pass.
        fusion: ``"mean"`` or ``"mlp"`` (see module docstring).
        compile: wrap the model in ``torch.compile``.
        expected_sha256: if given, refuse a checkpoint with another checksum (CheckpointError).
    """

    backend_id: ClassVar[str] = "beit3"
    gains_from_batches: ClassVar[bool] = True  # one forward pass per batch

    def __init__(
        self,
        checkpoint: str | Path,
        variant: str = "beit3_base_patch16_224",
        pooling: str = "cls",
        img_size: int | None = None,
        device: str = "cpu",
        batch_size: int = 32,
        fusion: Fusion = "mean",
        compile: bool = False,
        expected_sha256: str | None = None,
        num_views: int = 3,
    ) -> None:
        if fusion not in ("mean", "mlp"):
            raise ValueError(f"fusion must be 'mean' or 'mlp', got {fusion!r}")
        if fusion == "mlp" and pooling != "cls":
            raise ValueError(f"fusion='mlp' pools the [CLS] token; pooling must be 'cls', got {pooling!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        self.checkpoint_path = Path(checkpoint).resolve()
        self.checkpoint_sha256 = file_sha256(self.checkpoint_path)
        if expected_sha256 is not None and expected_sha256 != self.checkpoint_sha256:
            raise CheckpointError(
                f"checkpoint {self.checkpoint_path} has sha256 {self.checkpoint_sha256}, "
                f"expected {expected_sha256} (the bundle was built with another checkpoint)"
            )
        self.variant = variant
        self.pooling = pooling
        self.fusion: Fusion = fusion
        self.batch_size = batch_size
        self.compile = compile
        self.device = resolve_device(device)

        overrides: dict[str, Any] = {"pooling": pooling}
        if img_size is not None:
            overrides["img_size"] = int(img_size)
        self.model = create_model(variant, **overrides).eval()
        self.img_size = self.model.cfg.img_size
        state = read_checkpoint_file(str(self.checkpoint_path))

        self.fusion_head: Beit3MultiViewHead | None = None
        if fusion == "mlp":
            # RoboEye 3t1 has no vision_head: references use ref_vision_pooler, queries the fusion MLP.
            self.model.vision_head = None
            load_checkpoint_into(
                self.model,
                state,
                ignore=LANGUAGE_ONLY_PATTERNS + MULTIVIEW_HEAD_PATTERNS + (r"^vision_head\.",),
            )
            self.fusion_head = Beit3MultiViewHead(self.model.dim, num_views).eval()
            load_checkpoint_into(
                self.fusion_head,
                state,
                ignore=LANGUAGE_ONLY_PATTERNS + (r"^beit3\.", r"^vision_head\.", r"^fc_norm\."),
            )
            self.fusion_head.to(self.device)
        else:
            # The head of the other pooling mode is dropped by name (e.g. vision_head when pooling fc_norm).
            unused_head = r"^fc_norm\." if pooling == "cls" else r"^vision_head\."
            load_checkpoint_into(
                self.model, state, ignore=LANGUAGE_ONLY_PATTERNS + MULTIVIEW_HEAD_PATTERNS + (unused_head,)
            )
        del state

        self._cuda = self.device.type == "cuda"
        self._bf16 = self._cuda and torch.cuda.is_bf16_supported()
        self.model.to(self.device)
        if self._cuda:
            self.model.to(memory_format=torch.channels_last)
        self._tower = torch.compile(self.model.beit3) if compile else self.model.beit3

    # ---------------------------------------------------------------------------------------------------

    @property
    def dim(self) -> int:
        return self.model.dim

    def _encode(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """N images -> encoder_out (N, P, C) float32, in batches of ``batch_size``."""
        outs = []
        with torch.inference_mode():
            for start in range(0, len(images), self.batch_size):
                x = preprocess(images[start : start + self.batch_size], self.img_size).to(self.device)
                if self._cuda:
                    x = x.contiguous(memory_format=torch.channels_last)
                with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=self._bf16):
                    encoder_out = self._tower(x)[0]  # (n, P, C)
                outs.append(encoder_out.float())
        return torch.cat(outs, dim=0)

    def embed(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Embed N images: (N, D) float32 unit rows (catalog/reference images in ``fusion="mlp"``)."""
        if len(images) == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        encoder_out = self._encode(images)  # (N, P, C)
        with torch.inference_mode():
            if self.fusion_head is not None:
                pooled = self.fusion_head.forward_reference(encoder_out[:, 0])  # (N, D)
            else:
                pooled = self.model.pool(encoder_out)  # (N, D)
            return F.normalize(pooled.float(), dim=-1).cpu().numpy().astype(np.float32)

    def embed_views(self, views: Sequence[np.ndarray]) -> np.ndarray:
        """One query's S views -> one (D,) unit vector: the trained fusion MLP, or the mean of the views."""
        if len(views) == 0:
            raise InvalidInputError("a query needs at least one view, got 0")
        if self.fusion_head is None:
            return self.fuse_views(self.embed(views))
        if len(views) != self.fusion_head.num_views:
            raise InvalidInputError(
                f"the fusion head was trained on {self.fusion_head.num_views} views, got {len(views)}"
            )
        cls = self._encode(views)[:, 0]  # (S, C)
        with torch.inference_mode():
            fused = self.fusion_head(cls.unsqueeze(0))[0]  # (D,)
            return F.normalize(fused.float(), dim=-1).cpu().numpy().astype(np.float32)

    def fuse_views(self, view_embeddings: np.ndarray) -> np.ndarray:
        if self.fusion_head is not None:
            raise InvalidInputError(
                "fusion='mlp' needs the views' [CLS] tokens, not their embeddings: call embed_views(views)"
            )
        return super().fuse_views(view_embeddings)

    # ---------------------------------------------------------------------------------------------------

    @classmethod
    def option_names(cls) -> frozenset[str]:
        return frozenset(inspect.signature(cls.__init__).parameters) - {"self"}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Beit3Embedder:
        """Options as for ``__init__``; ``checkpoint`` is required (``--embedder-option checkpoint=PATH``)."""
        if "checkpoint" not in config:
            raise ValueError("the beit3 embedder needs a checkpoint path (option checkpoint=PATH)")
        options = dict(config)
        return cls(options.pop("checkpoint"), **options)

    def config(self) -> dict[str, Any]:
        return {
            "backend_id": self.backend_id,
            "variant": self.variant,
            "pooling": self.pooling,
            "img_size": self.img_size,
            "fusion": self.fusion,
            "num_views": self.fusion_head.num_views if self.fusion_head is not None else None,
            "dim": self.dim,
            "batch_size": self.batch_size,
            "compile": self.compile,
            "checkpoint_path": str(self.checkpoint_path),
            "checkpoint_sha256": self.checkpoint_sha256,
            "input_mean": list(INPUT_MEAN),
            "input_std": list(INPUT_STD),
            "resize": "PIL bicubic squash to (img_size, img_size)",
        }

    def save(self, directory: Path) -> list[str]:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        write_atomic(directory / CONFIG_FILE, json.dumps(self.config(), indent=2, sort_keys=True).encode())
        return [CONFIG_FILE]

    @classmethod
    def load(cls, directory: Path, config: dict[str, Any]) -> Beit3Embedder:
        """Rebuild from a bundle; ``config`` may add ``device`` (default: CUDA if available, else CPU).

        ``config["checkpoint_path"]`` may point at a moved copy of the checkpoint; its sha256 must still equal
        the one recorded in the bundle.

        Raises:
            BundleError: the bundle is not a beit3 bundle, or its stored config disagrees with ``config``.
            CheckpointError: the checkpoint is missing or its sha256 differs from the recorded one.
        """
        path = Path(directory) / CONFIG_FILE
        if not path.exists():
            raise BundleError(f"{path} is missing: not a beit3 embedder bundle")
        try:
            stored = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise BundleError(f"{path} is not valid JSON: {exc}") from exc
        if (
            stored.get("backend_id") != cls.backend_id
            or config.get("backend_id", cls.backend_id) != cls.backend_id
        ):
            raise BundleError(
                f"bundle backend is {stored.get('backend_id')!r} / {config.get('backend_id')!r}, "
                f"expected {cls.backend_id!r}"
            )
        for key in _IDENTITY_FIELDS:
            if key in config and config[key] != stored.get(key):
                raise BundleError(
                    f"bundle {key} is {stored.get(key)!r} in {path} but {config[key]!r} in the manifest"
                )
        if "checkpoint_sha256" not in stored or "checkpoint_path" not in stored:
            raise BundleError(f"{path} does not record the checkpoint path and sha256")
        device = config.get("device") or "auto"
        embedder = cls(
            checkpoint=config.get("checkpoint_path", stored["checkpoint_path"]),
            variant=stored["variant"],
            pooling=stored["pooling"],
            img_size=stored["img_size"],
            device=device,
            batch_size=int(config.get("batch_size", stored.get("batch_size", 32))),
            fusion=stored.get("fusion", "mean"),
            compile=bool(config.get("compile", stored.get("compile", False))),
            expected_sha256=stored["checkpoint_sha256"],
            num_views=int(stored.get("num_views") or 3),
        )
        if embedder.dim != stored.get("dim", embedder.dim):
            raise BundleError(f"bundle records dim {stored.get('dim')}, the model gives {embedder.dim}")
        return embedder
