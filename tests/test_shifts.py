"""Seeded camera shifts of the query views (indexer/shifts.py)."""

import numpy as np
import pytest

from indexer.shifts import SHIFTS, shift_view
from roboeye.images import ImageLimits, decode_image, encode_image


def _view() -> bytes:
    rng = np.random.default_rng(0)
    rgb = np.zeros((120, 160, 3), np.uint8)
    rgb[:, :, 0] = np.linspace(40, 220, 160, dtype=np.uint8)  # a horizontal ramp: rotation moves it
    rgb[:, :, 1] = 128
    rgb[20:60, 30:90] = rng.integers(0, 255, (40, 60, 3), dtype=np.uint8)  # a textured patch
    return encode_image(rgb, quality=95)


def _decoded(data: bytes) -> np.ndarray:
    return decode_image(data, ImageLimits()).astype(np.float64)


def test_each_shift_changes_the_view_as_named_and_repeats_with_its_seed():
    view = _view()
    original = _decoded(view)
    for shift in SHIFTS:
        out = shift_view(view, shift, seed=3, view_id="q1/0")
        assert out == shift_view(view, shift, seed=3, view_id="q1/0"), shift  # seeded
        shifted = _decoded(out)
        if shift == "half_resolution":
            assert shifted.shape == (60, 80, 3)
            continue
        assert shifted.shape == original.shape and np.abs(shifted - original).mean() > 1.0, shift
    patch = (slice(20, 60), slice(30, 90))
    blurred = _decoded(shift_view(view, "blur1.5", 0, "q1/0"))
    assert blurred[patch].std() < original[patch].std()  # the texture loses contrast
    cast = _decoded(shift_view(view, "colour_cast", 0, "q1/0")).mean(axis=(0, 1)) / original.mean(axis=(0, 1))
    assert np.all((cast > 0.78) & (cast < 1.22)) and np.ptp(cast) > 0.01  # channels scaled apart
    assert len(shift_view(view, "jpeg30", 0, "q1/0")) < len(view)
    draws = {shift_view(view, "colour_cast", seed, "q1/0") for seed in range(4)}
    assert len(draws) == 4  # another seed, another cast


def test_an_unknown_shift_is_refused_by_name():
    with pytest.raises(ValueError, match="unknown shift 'fog'; known: jpeg30, half_resolution"):
        shift_view(_view(), "fog", 0, "q1/0")
