"""Image preprocessing and query keypoints of the RoboEye VGGT matcher.

* ``preprocess_pad``: what ``vggt.utils.load_fn.load_and_preprocess_images(mode="pad")`` does to one
  image: RGBA composited onto white, long side resized to ``target`` and the short side to
  ``round(short * target / long / 14) * 14`` (PIL bicubic, Python's round), values in [0, 1],
  centre-padded with white (1.0) to ``target x target`` (``pad_top = h_pad // 2``).
* ``sift_keypoints``: RoboEye's ``sift.py``: ``cv2.setRNGSeed(8)``, then
  ``SIFT_create(nfeatures=20, contrastThreshold=0.001)`` on the full-resolution grayscale image,
  points ``kp.pt`` in OpenCV's order, truncated (never padded), mapped into the padded frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image


@dataclass(frozen=True)
class PadGeometry:
    """How an (orig_h, orig_w) image sits in the padded ``target x target`` frame."""

    orig_h: int
    orig_w: int
    new_h: int
    new_w: int
    pad_top: int
    pad_left: int

    def map_points(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) original-pixel (x, y) -> (N, 2) float32 in the padded frame."""
        out = np.empty_like(xy, dtype=np.float32)
        out[:, 0] = xy[:, 0] * (self.new_w / self.orig_w) + self.pad_left
        out[:, 1] = xy[:, 1] * (self.new_h / self.orig_h) + self.pad_top
        return out


def _to_rgb_uint8(image: np.ndarray) -> np.ndarray:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3|4) uint8 RGB(A) image, got {image.dtype} {image.shape}")
    if image.shape[2] == 4:  # alpha-composite onto white, as load_fn does
        alpha = image[:, :, 3:4].astype(np.float32) / 255.0
        rgb = image[:, :, :3].astype(np.float32) * alpha + 255.0 * (1.0 - alpha)
        return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    return image


def preprocess_pad(image: np.ndarray, target: int = 518, patch: int = 14) -> tuple[np.ndarray, PadGeometry]:
    """RGB(A) uint8 (H, W, 3|4) -> padded (3, target, target) uint8 and its geometry.

    Divide by 255 for the [0, 1] values the model takes (exact: PIL's bicubic output is uint8).
    """
    rgb = _to_rgb_uint8(image)
    h, w = rgb.shape[:2]
    if h < 1 or w < 1:
        raise ValueError(f"empty image of shape {image.shape}")
    if w >= h:
        new_w = target
        new_h = round(h * (new_w / w) / patch) * patch
    else:
        new_h = target
        new_w = round(w * (new_h / h) / patch) * patch
    new_h, new_w = max(new_h, patch), max(new_w, patch)
    resized = np.asarray(Image.fromarray(rgb).resize((new_w, new_h), Image.Resampling.BICUBIC))
    pad_top, pad_left = (target - new_h) // 2, (target - new_w) // 2
    out = np.full((target, target, 3), 255, dtype=np.uint8)
    out[pad_top : pad_top + new_h, pad_left : pad_left + new_w] = resized
    geo = PadGeometry(orig_h=h, orig_w=w, new_h=new_h, new_w=new_w, pad_top=pad_top, pad_left=pad_left)
    return np.ascontiguousarray(out.transpose(2, 0, 1)), geo  # (3, target, target)


def sift_keypoints(
    image: np.ndarray, max_points: int = 20, contrast_threshold: float = 0.001, seed: int = 8
) -> np.ndarray:
    """Up to ``max_points`` SIFT keypoints (x, y) of the full-resolution image.

    Returns (N, 2) float32 with N <= max_points (possibly 0).
    """
    rgb = _to_rgb_uint8(image)
    cv2.setRNGSeed(seed)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=max_points, contrastThreshold=contrast_threshold)
    kps = sift.detect(gray, None)
    pts = np.array([kp.pt for kp in kps[:max_points]], dtype=np.float32).reshape(-1, 2)
    return pts
