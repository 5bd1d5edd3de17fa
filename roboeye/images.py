"""Decoding of client-supplied images, with limits checked from the header before any pixel is decoded."""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image, ImageOps

from roboeye.errors import InvalidInputError

ALLOWED_FORMATS = ("JPEG", "PNG", "WEBP")


@dataclass(frozen=True)
class ImageLimits:
    max_bytes: int = 8 * 1024 * 1024  # encoded size of one view
    max_pixels: int = 24_000_000  # width * height, read from the header
    max_side: int = 8192
    min_side: int = 16  # smaller crops carry no usable detail


def read_header(data: bytes, limits: ImageLimits, what: str = "image") -> Image.Image:
    """Open ``data`` lazily and check format and dimensions; no pixels are decoded yet."""
    if not data:
        raise InvalidInputError(f"{what} is empty")
    if len(data) > limits.max_bytes:
        raise InvalidInputError(f"{what} is {len(data)} bytes, at most {limits.max_bytes} allowed")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            image = Image.open(io.BytesIO(data), formats=ALLOWED_FORMATS)
    except Image.DecompressionBombError:
        raise InvalidInputError(
            f"{what} declares more than {limits.max_pixels} pixels, at most that many allowed"
        ) from None
    except Image.UnidentifiedImageError:
        raise InvalidInputError(f"{what} is not a JPEG, PNG or WebP image") from None
    except Exception as exc:  # Pillow raises many types on corrupt headers
        raise InvalidInputError(f"{what} has an unreadable header: {exc}") from None
    width, height = image.size
    if min(width, height) < limits.min_side:
        raise InvalidInputError(
            f"{what} is {width}x{height}, each side must be at least {limits.min_side} px"
        )
    if max(width, height) > limits.max_side or width * height > limits.max_pixels:
        raise InvalidInputError(
            f"{what} is {width}x{height}, at most {limits.max_side} px a side and "
            f"{limits.max_pixels} pixels allowed"
        )
    return image


def decode_image(data: bytes, limits: ImageLimits, what: str = "image") -> np.ndarray:
    """Decode an encoded JPEG/PNG/WebP into an RGB uint8 array (H, W, 3).

    EXIF orientation is applied; transparency is composited onto white.
    """
    image = read_header(data, limits, what)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            image.load()
            image = ImageOps.exif_transpose(image)
            if image.mode in ("RGBA", "LA", "PA") or (image.mode == "P" and "transparency" in image.info):
                rgba = image.convert("RGBA")
                background = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
                image = Image.alpha_composite(background, rgba)
            rgb = np.asarray(image.convert("RGB"), dtype=np.uint8)
    except Exception as exc:  # truncated or corrupt pixel data
        raise InvalidInputError(f"{what} could not be decoded: {exc}") from None
    return np.ascontiguousarray(rgb)


def encode_image(rgb: np.ndarray, image_format: str = "JPEG", quality: int = 92) -> bytes:
    """Encode an RGB uint8 array; used by the demo generator and the tests."""
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format=image_format, quality=quality)
    return buffer.getvalue()


def resize_long_side(rgb: np.ndarray, long_side: int) -> np.ndarray:
    """Resize so the longer side is ``long_side`` px, keeping the aspect ratio (area filter to shrink)."""
    height, width = rgb.shape[:2]
    scale = long_side / max(height, width)
    if abs(scale - 1.0) < 1e-3:
        return rgb
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC)
