"""Decoding of client-supplied images, with limits checked from the header before any pixel is decoded."""

from __future__ import annotations

import io
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image, ImageOps

from roboeye.errors import InvalidInputError, OverloadedError
from roboeye.stopping import check_stop

ALLOWED_FORMATS = ("JPEG", "PNG", "WEBP")
# Decoding holds the decoded mode (at most 4 bytes a pixel), its RGB conversion and the array copy.
DECODE_BYTES_PER_PIXEL = 4 + 3 + 3
DECODE_BUDGET_BYTES = 512 * 1024 * 1024
DECODE_WAIT_SECONDS = 5.0  # the longest a call without a deadline waits for decode memory
WIDE_GREY_MODES = ("I", "I;16", "I;16B", "I;16L")  # a 16-bit greyscale PNG opens as one of these


@dataclass(frozen=True)
class ImageLimits:
    max_bytes: int = 8 * 1024 * 1024  # encoded size of one view
    # Every backend shrinks its input to at most 518 px a side (SIFT 480, VGGT 518, BEiT-3 224-384),
    # so a 4096x3072 photo is already 8x what they use; larger only costs decode time and memory.
    max_pixels: int = 4096 * 3072  # width * height, read from the header
    max_side: int = 4096
    min_side: int = 16  # smaller crops carry no usable detail


class DecodeBudget:
    """Bounds the memory of the decodes in flight in this process.

    Each decode reserves its estimate from the header (pixels x DECODE_BYTES_PER_PIXEL) before any
    pixel is decoded, and waits for room until its deadline; then OverloadedError.
    """

    def __init__(self, max_bytes: int = DECODE_BUDGET_BYTES) -> None:
        self.max_bytes = max_bytes
        self.in_use = 0
        self._room = threading.Condition()

    @contextmanager
    def reserve(self, nbytes: int, deadline: float | None = None) -> Iterator[None]:
        nbytes = min(nbytes, self.max_bytes)  # one decode alone always fits
        until = deadline if deadline is not None else time.monotonic() + DECODE_WAIT_SECONDS
        with self._room:
            while self.in_use + nbytes > self.max_bytes:
                left = until - time.monotonic()
                if left <= 0:
                    raise OverloadedError(
                        f"no decode memory free ({self.in_use} of {self.max_bytes} bytes in use); retry later"
                    )
                self._room.wait(left)
            self.in_use += nbytes
        try:
            yield
        finally:
            with self._room:
                self.in_use -= nbytes
                self._room.notify_all()


DECODE_BUDGET = DecodeBudget()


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


def decode_image(
    data: bytes,
    limits: ImageLimits,
    what: str = "image",
    deadline: float | None = None,
    budget: DecodeBudget = DECODE_BUDGET,
) -> np.ndarray:
    """Decode an encoded JPEG/PNG/WebP into an RGB uint8 array (H, W, 3).

    EXIF orientation is applied; transparency is composited onto white; 16-bit grey is scaled to 8
    bits. The decode waits for room in ``budget`` until ``deadline`` (time.monotonic()), then
    OverloadedError.
    """
    image = read_header(data, limits, what)
    width, height = image.size
    with budget.reserve(width * height * DECODE_BYTES_PER_PIXEL, deadline):
        return _decode(image, what)


def decode_views(
    views: Sequence[bytes], limits: ImageLimits, deadline: float | None = None
) -> list[np.ndarray]:
    """Decode a query's views: every header checked first, the deadline checked between views.

    The first view is always decoded, so a late call can still get its 2D answer.
    """
    for i, data in enumerate(views):
        read_header(data, limits, f"view {i + 1}")
    images = []
    for i, data in enumerate(views):
        if i:
            check_stop(deadline, what=f"decoding view {i + 1}")
        images.append(decode_image(data, limits, f"view {i + 1}", deadline))
    return images


def _decode(image: Image.Image, what: str) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            image.load()
            image = ImageOps.exif_transpose(image)
            if image.mode in WIDE_GREY_MODES:  # Pillow's convert clips these at 255 rather than scaling
                wide = np.clip(np.asarray(image), 0, 65535)  # "I" is 32-bit, its PNG values 16-bit
                image = Image.fromarray((wide >> 8).astype(np.uint8), "L")
            # a palette, grey or RGB PNG may name one transparent value or colour (its tRNS chunk)
            if image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info:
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


def check_rgb(img: object, what: str) -> None:
    """Refuse anything but a non-empty RGB uint8 (H, W, 3) array, naming ``what``."""
    if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        desc = type(img).__name__
        if isinstance(img, np.ndarray):
            desc = f"{img.dtype} array of shape {img.shape}"
        raise InvalidInputError(f"{what}: expected an RGB uint8 array of shape (H, W, 3), got {desc}")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise InvalidInputError(f"{what}: empty image of shape {img.shape}")


def resize_long_side(rgb: np.ndarray, long_side: int) -> np.ndarray:
    """Resize so the longer side is ``long_side`` px, keeping the aspect ratio (area filter to shrink)."""
    height, width = rgb.shape[:2]
    scale = long_side / max(height, width)
    if abs(scale - 1.0) < 1e-3:
        return rgb
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC)
