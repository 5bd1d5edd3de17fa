import io
import struct
import threading
import time
import zlib

import numpy as np
import pytest
from PIL import Image

from roboeye.errors import DeadlineExceededError, InvalidInputError, OverloadedError
from roboeye.images import (
    DecodeBudget,
    ImageLimits,
    decode_image,
    decode_views,
    encode_image,
    read_header,
)

LIMITS = ImageLimits()


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares the given size, with no pixel data behind it."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    header = (
        b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))
    )
    return header + struct.pack(">I", 1 << 20) + b"IDAT"  # a pixel chunk announced, none sent


def _image(fmt: str, size: tuple[int, int] = (64, 48), mode: str = "RGB") -> bytes:
    buffer = io.BytesIO()
    Image.new(mode, size, (10, 200, 30, 0)[: len(mode)]).save(buffer, format=fmt)
    return buffer.getvalue()


@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "WEBP"])
def test_decodes_allowed_formats_to_rgb(fmt):
    rgb = decode_image(_image(fmt), LIMITS)
    assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8
    assert abs(int(rgb[0, 0, 1]) - 200) < 8


def test_transparency_is_composited_on_white():
    rgb = decode_image(_image("PNG", mode="RGBA"), LIMITS)
    assert rgb[0, 0].tolist() == [255, 255, 255]


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "empty"),
        (b"\x00" * 100, "not a JPEG, PNG or WebP"),
        (_image("GIF"), "not a JPEG, PNG or WebP"),
        (_image("BMP"), "not a JPEG, PNG or WebP"),
        (_png_header(100_000, 100_000), "at most"),
        (_png_header(9000, 100), "at most 4096 px"),
        (_png_header(4096, 3100), "at most 4096 px a side and 12582912 pixels"),
        (_image("PNG", size=(8, 8)), "at least 16 px"),
    ],
)
def test_rejected_inputs_name_the_problem(data, message):
    with pytest.raises(InvalidInputError, match=message):
        decode_image(data, LIMITS, "view 1")


def test_oversized_payload_is_rejected_before_parsing():
    with pytest.raises(InvalidInputError, match="bytes, at most 10 allowed"):
        read_header(_image("PNG"), ImageLimits(max_bytes=10))


@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "WEBP"])
def test_truncated_pixel_data_is_invalid_input(fmt):
    rng = np.random.default_rng(0)
    data = encode_image(rng.integers(0, 255, (200, 200, 3), dtype=np.uint8), fmt)
    with pytest.raises(InvalidInputError, match="view 2"):
        decode_image(data[: len(data) // 3], LIMITS, "view 2")


def test_header_check_does_not_decode_pixels():
    # A header declaring a huge image is refused although no pixel data follows.
    with pytest.raises(InvalidInputError, match="pixels, at most"):
        read_header(_png_header(100_000, 100_000), LIMITS)


def test_the_query_pixel_limit_fits_what_the_backends_use():
    # 24 Mpx used to pass; every backend works on at most 518 px a side.
    with pytest.raises(InvalidInputError, match="at most 4096 px"):
        read_header(_png_header(6000, 4000), LIMITS)
    assert read_header(_png_header(4032, 3024), LIMITS).size == (4032, 3024)  # a 12 Mpx phone photo


def test_the_decode_budget_waits_for_room_then_refuses():
    budget = DecodeBudget(max_bytes=1000)
    with budget.reserve(800):
        with pytest.raises(OverloadedError, match="no decode memory free"):
            with budget.reserve(400, deadline=time.monotonic() + 0.05):
                pass
    with budget.reserve(400, deadline=time.monotonic() + 0.05):
        assert budget.in_use == 400
    assert budget.in_use == 0


def test_a_waiting_decode_starts_when_another_ends():
    budget = DecodeBudget(max_bytes=1000)
    done = threading.Event()

    def hold() -> None:
        with budget.reserve(900):
            done.wait(5)

    holder = threading.Thread(target=hold)
    holder.start()
    while budget.in_use == 0:
        time.sleep(0.001)
    threading.Timer(0.05, done.set).start()
    start = time.monotonic()
    with budget.reserve(900, deadline=time.monotonic() + 2):
        waited = time.monotonic() - start
    holder.join()
    assert 0.03 < waited < 1.5


def test_decoding_views_stops_between_views_past_the_deadline():
    views = [_image("PNG"), _image("PNG")]
    assert len(decode_views(views, LIMITS, deadline=time.monotonic() + 10)) == 2
    with pytest.raises(DeadlineExceededError, match="decoding view 2"):
        decode_views(views, LIMITS, deadline=time.monotonic() - 1)
    with pytest.raises(InvalidInputError, match="view 2"):  # every header before any decode
        decode_views([_image("PNG"), b"junk"], LIMITS)


def test_a_16_bit_greyscale_png_is_scaled_to_8_bits_not_clipped():
    """Pillow's convert of a 16-bit grey image to RGB clips every value above 255 to white."""
    grey = np.array([[0, 257 * 64, 257 * 128, 65535]], np.uint16).repeat(4, axis=1).repeat(16, axis=0)
    buffer = io.BytesIO()
    Image.fromarray(grey).save(buffer, format="PNG")
    rgb = decode_image(buffer.getvalue(), LIMITS)
    assert rgb.shape == (16, 16, 3) and rgb.dtype == np.uint8
    assert rgb[0, ::4].tolist() == [[0] * 3, [64] * 3, [128] * 3, [255] * 3]


@pytest.mark.parametrize(("mode", "key"), [("RGB", (0, 0, 0)), ("L", 0)])
def test_a_png_transparent_colour_is_composited_onto_white(mode, key):
    """A grey or RGB PNG whose tRNS chunk makes black transparent: those pixels come out white."""
    image = Image.new(mode, (32, 16), key)
    image.paste(Image.new(mode, (16, 16), (10, 20, 30) if mode == "RGB" else 40), (16, 0))
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", transparency=key)
    rgb = decode_image(buffer.getvalue(), LIMITS)
    assert rgb[0, 0].tolist() == [255, 255, 255]
    assert rgb[0, -1].tolist() == ([10, 20, 30] if mode == "RGB" else [40, 40, 40])
