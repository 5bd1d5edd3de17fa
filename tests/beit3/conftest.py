"""BEiT-3 vision tower and its backend on the tiny seeded weights of the shared fixture (CPU, 2 threads)."""

from __future__ import annotations

import pytest
import torch
from beit3_helpers import FIXTURE
from numerics import use_threads

use_threads(2)


@pytest.fixture(scope="module")
def fixture() -> dict:
    return torch.load(FIXTURE, map_location="cpu", weights_only=True)
