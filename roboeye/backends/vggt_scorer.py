"""Geometric re-ranking backend ``vggt``: the RoboEye VGGT matcher behind ``GeometricScorer``.

Per query view (``prepare_query``, once): pad-mode preprocessing to ``image_size`` and up to 20 SIFT
keypoints mapped into the padded frame. Per call (``score``): the K query/reference pairs run as one
batched forward (B = K, S = 2, frame 0 = query), in chunks of ``batch_size``; the score of a pair
is the mean sigmoid confidence of the reference frame over the keypoints. Eval mode, no dropout:
the same inputs give the same scores. bf16 autocast is used on CUDA only.

A query with no SIFT keypoint gives no evidence: every reference scores 0.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from roboeye.backends.base import GeometricScorer, ReferenceData
from roboeye.bundle import sha256_file
from roboeye.errors import CheckpointError, InvalidInputError
from roboeye.models.devices import resolve_device
from roboeye.models.vggt.builder import build_matcher, config_for
from roboeye.models.vggt.preprocess import PadGeometry, preprocess_pad, sift_keypoints

REFERENCE_ARRAY = "vggt_image"  # (3, S, S) uint8 padded reference, exact (PIL bicubic output is uint8)


@dataclass
class PreparedQuery:
    """One query view, ready to pair: padded image (3, S, S) uint8, keypoints (N, 2) in the padded frame."""

    image: np.ndarray
    points: np.ndarray
    geometry: PadGeometry


class VGGTScorer(GeometricScorer):
    """``GeometricScorer`` over the VGGT aggregator + track head (optionally with RoboEye adapters)."""

    backend_id = "vggt"

    def __init__(
        self,
        checkpoint: str | Path,
        adapters: str | Path | None = None,
        variant: str = "vggt_1b",
        device: str = "auto",
        image_size: int | None = None,
        max_keypoints: int = 20,
        batch_size: int = 16,
        autocast: bool = True,
        store_reference_image: bool = True,
    ) -> None:
        """Args:
        checkpoint: official VGGT ``model.pt`` (or a state dict file with the same keys).
        adapters: adapter file written by ``save_adapters`` (None: stock VGGT, no adapters).
        variant: ``vggt_1b`` or ``vggt_tiny`` (tests).
        device: ``auto``, ``cpu``, ``cuda``, ``cuda:1``...
        image_size: padded square side; default the variant's ``img_size`` (518 for VGGT-1B).
        max_keypoints: SIFT ``nfeatures`` and the cap on query points.
        batch_size: pairs per forward; K references are scored in ceil(K / batch_size) forwards.
        autocast: bf16 autocast on CUDA (ignored on CPU).
        store_reference_image: ``precompute_reference`` returns the padded image (else {} and
            ``ReferenceData.load_image`` is used at query time).
        """
        if max_keypoints < 1 or batch_size < 1:
            raise ValueError(f"max_keypoints ({max_keypoints}) and batch_size ({batch_size}) must be >= 1")
        self.checkpoint = Path(checkpoint)
        self.adapters = Path(adapters) if adapters is not None else None
        self.variant = variant
        self.device = resolve_device(device)
        self.cfg = config_for(variant, adapters=self.adapters is not None)
        self.image_size = image_size or self.cfg.aggregator.img_size
        if self.image_size % self.cfg.aggregator.patch_size:
            raise ValueError(
                f"image_size ({self.image_size}) must be a multiple of {self.cfg.aggregator.patch_size}"
            )
        self.max_keypoints = max_keypoints
        self.batch_size = batch_size
        self.autocast = autocast
        self.store_reference_image = store_reference_image
        self.model = build_matcher(self.cfg, self.checkpoint, self.adapters, self.device)
        self._sha: dict[str, str | None] | None = None

    # -- index time ---------------------------------------------------------------------------
    def precompute_reference(self, image: np.ndarray) -> dict[str, np.ndarray]:
        if not self.store_reference_image:
            return {}
        padded, _ = preprocess_pad(image, self.image_size, self.cfg.aggregator.patch_size)
        return {REFERENCE_ARRAY: padded}

    # -- query time ---------------------------------------------------------------------------
    def prepare_query(self, image: np.ndarray) -> PreparedQuery:
        padded, geo = preprocess_pad(image, self.image_size, self.cfg.aggregator.patch_size)
        pts = geo.map_points(sift_keypoints(image, self.max_keypoints))
        return PreparedQuery(image=padded, points=pts, geometry=geo)

    def _reference_image(self, ref: ReferenceData) -> np.ndarray:
        arr = ref.arrays.get(REFERENCE_ARRAY)
        if arr is not None:
            expected = (3, self.image_size, self.image_size)
            if arr.shape != expected or arr.dtype != np.uint8:
                raise InvalidInputError(
                    f"reference {ref.reference_id}: stored {REFERENCE_ARRAY} is "
                    f"{arr.dtype} {arr.shape}, expected uint8 {expected}"
                )
            return arr
        if ref.load_image is None:
            raise InvalidInputError(
                f"reference {ref.reference_id} has neither {REFERENCE_ARRAY} nor load_image"
            )
        return preprocess_pad(ref.load_image(), self.image_size, self.cfg.aggregator.patch_size)[0]

    def _amp(self) -> contextlib.AbstractContextManager[Any]:
        if self.autocast and self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @torch.no_grad()
    def score(self, query: PreparedQuery, references: Sequence[ReferenceData]) -> np.ndarray:
        K = len(references)
        if K == 0 or len(query.points) == 0:
            return np.zeros((K,), dtype=np.float32)
        q_img = torch.from_numpy(query.image).to(self.device)  # (3, S, S) uint8
        pts = torch.from_numpy(query.points).to(self.device)  # (N, 2)
        scores = []
        for start in range(0, K, self.batch_size):
            chunk = references[start : start + self.batch_size]
            refs = torch.stack([torch.from_numpy(self._reference_image(r)) for r in chunk]).to(self.device)
            b = refs.shape[0]
            images = (
                torch.stack([q_img.expand(b, -1, -1, -1), refs], dim=1).float() / 255.0
            )  # (b, 2, 3, S, S)
            with self._amp():
                out = self.model(images, pts.unsqueeze(0).expand(b, -1, -1))
            scores.append(out.score.float().cpu())
        return torch.cat(scores).clamp_(0.0, 1.0).numpy().astype(np.float32)  # (K,)

    # -- manifest -----------------------------------------------------------------------------
    @classmethod
    def option_names(cls) -> frozenset[str]:
        return frozenset(
            {"checkpoint", "adapters", "variant", "device", "image_size", "max_keypoints", "batch_size"}
        )

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> VGGTScorer:
        """Build from CLI options or from a bundle's recorded ``config()``.

        A recorded config carries checksums: the files found now must match them,
        so a re-ranker never scores a catalog with weights it was not built with.
        """
        if "checkpoint" not in config:
            raise ValueError("the vggt scorer needs a checkpoint path (option checkpoint=PATH)")
        keypoints = config.get("keypoints") or {}
        scorer = cls(
            checkpoint=config["checkpoint"],
            adapters=config.get("adapters"),
            variant=config.get("variant", "vggt_1b"),
            device=config.get("device", "auto"),
            image_size=config.get("image_size"),
            max_keypoints=int(config.get("max_keypoints", keypoints.get("nfeatures", 20))),
            batch_size=int(config.get("batch_size", 16)),
            store_reference_image=config.get("reference_array", REFERENCE_ARRAY) is not None,
        )
        found = scorer.config()
        for key in ("checkpoint_sha256", "adapters_sha256"):
            if key in config and config[key] != found[key]:
                raise CheckpointError(
                    f"{key.split('_')[0]} file has sha256 {found[key]}, "
                    f"the bundle was built with {config[key]}"
                )
        return scorer

    def config(self) -> dict[str, Any]:
        if self._sha is None:
            self._sha = {
                "checkpoint": sha256_file(self.checkpoint),
                "adapters": sha256_file(self.adapters) if self.adapters else None,
            }
        return {
            "backend_id": self.backend_id,
            "variant": self.variant,
            "checkpoint": str(self.checkpoint),
            "checkpoint_sha256": self._sha["checkpoint"],
            "adapters": str(self.adapters) if self.adapters else None,
            "adapters_sha256": self._sha["adapters"],
            "image_size": self.image_size,
            "preprocess": "load_and_preprocess_images(mode='pad'): PIL bicubic, white centre padding",
            "keypoints": {
                "detector": "sift",
                "nfeatures": self.max_keypoints,
                "contrastThreshold": 0.001,
                "rng_seed": 8,
            },
            "score": "mean sigmoid conf of the reference frame over the query keypoints",
            "reference_array": REFERENCE_ARRAY if self.store_reference_image else None,
            "batch_size": self.batch_size,
            "autocast": "bf16 on cuda" if self.autocast else "off",
            "model": self.cfg.to_dict(),
        }
