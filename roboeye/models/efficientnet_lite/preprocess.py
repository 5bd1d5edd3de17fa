"""Input preprocessing of the shipped EfficientNet-Lite weights.

The weights are the official TensorFlow Lite checkpoints converted to PyTorch, so the input is
normalised as the official Lite pipeline does (``tensorflow/tpu``: ``efficientnet/lite/
efficientnet_lite_builder.py``, ``MEAN_RGB = [127.0] * 3``, ``STDDEV_RGB = [128.0] * 3``), not with
the ImageNet mean/std of the port's README: on 50 grocery photos of five ImageNet fruit classes the
official normalisation classifies 42 right, the ImageNet one 35.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from roboeye.images import check_rgb

INPUT_MEAN = 127.0  # per channel, on 0..255 pixel values
INPUT_STD = 128.0


def preprocess(images: Sequence[np.ndarray], img_size: int) -> torch.Tensor:
    """N RGB uint8 (H, W, 3) arrays -> (N, 3, img_size, img_size) float32, about [-1, 1].

    Each image is squashed to the square (bicubic; area averaging when shrinking, so no aliasing).
    """
    batch = np.empty((len(images), img_size, img_size, 3), dtype=np.float32)  # (N, s, s, 3)
    for i, img in enumerate(images):
        check_rgb(img, f"image {i}")
        shrink = img.shape[0] * img.shape[1] > img_size * img_size
        interpolation = cv2.INTER_AREA if shrink else cv2.INTER_CUBIC
        batch[i] = cv2.resize(np.ascontiguousarray(img), (img_size, img_size), interpolation=interpolation)
    return torch.from_numpy((batch - INPUT_MEAN) / INPUT_STD).permute(0, 3, 1, 2).contiguous()  # (N, 3, s, s)
