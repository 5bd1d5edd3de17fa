"""Seeded camera shifts: the query views as another camera or cell would take them.

``roboeye eval --shift NAME`` applies one to every view before it is sent, so the answers'
confidence and verdicts can be measured on photos whose look the calibration never saw. Each
shift is drawn per view from the run's seed and the query id, so a run repeats exactly:

- ``jpeg30``: re-encoded at JPEG quality 30 (a cheaper camera, a tighter bandwidth);
- ``half_resolution``: half the width and height (a camera further away, a smaller sensor);
- ``blur1.5``: Gaussian blur, sigma 1.5 px (focus, motion);
- ``colour_cast``: each channel scaled by a gain in [0.8, 1.2] (white balance, lighting);
- ``rotate15``: rotated by 15 degrees either way about the centre, the corners filled by
  reflection (a camera mounted at another angle).

The shifted views are re-encoded at JPEG quality 95 (``jpeg30`` at 30).
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np

from roboeye.images import ImageLimits, decode_image, encode_image

SHIFTS = ("jpeg30", "half_resolution", "blur1.5", "colour_cast", "rotate15")
REENCODE_QUALITY = 95


def check_shift(shift: str) -> None:
    """ValueError naming the known shifts unless ``shift`` is one."""
    if shift not in SHIFTS:
        raise ValueError(f"unknown shift {shift!r}; known: {', '.join(SHIFTS)}")


def shift_view(data: bytes, shift: str, seed: int, view_id: str) -> bytes:
    """One encoded view under ``shift``, drawn from ``seed`` and ``view_id``."""
    check_shift(shift)
    rgb = decode_image(data, ImageLimits(), view_id)
    rng = np.random.default_rng([seed, zlib.crc32(view_id.encode())])
    if shift == "jpeg30":
        return encode_image(rgb, quality=30)
    if shift == "half_resolution":
        h, w = rgb.shape[:2]
        out = cv2.resize(rgb, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)
    elif shift == "blur1.5":
        out = cv2.GaussianBlur(rgb, (0, 0), 1.5)
    elif shift == "colour_cast":
        gains = rng.uniform(0.8, 1.2, 3)
        out = np.clip(rgb.astype(np.float32) * gains, 0, 255).round().astype(np.uint8)
    else:  # rotate15
        h, w = rgb.shape[:2]
        angle = 15.0 if rng.random() < 0.5 else -15.0
        matrix = cv2.getRotationMatrix2D((w / 2, h / 2), angle, 1.0)
        out = cv2.warpAffine(rgb, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return encode_image(np.ascontiguousarray(out), quality=REENCODE_QUALITY)
