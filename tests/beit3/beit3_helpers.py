"""What the BEiT-3 tests share: the shared fixture's path and the model it describes."""

from __future__ import annotations

import pytest
import torch
from shared_data import SHARED

from roboeye.models.beit3 import Beit3Config, Beit3Retrieval

FIXTURE = SHARED / "fixtures" / "beit3_tiny.pt"
KEYS_DIR = SHARED / "fixtures" / "keys"
needs_shared = pytest.mark.skipif(not FIXTURE.exists(), reason=f"shared fixtures not found at {SHARED}")


def pos_table_atol(table: torch.Tensor) -> float:
    """How far a float32 bicubic resize of the position table may round from the fixture's: 10 ulp of
    its largest value (two 4-tap passes; measured: 3.4 ulp on torch's plain kernels, 0 on AVX2)."""
    return 10 * torch.finfo(torch.float32).eps * float(table.abs().max())


def tiny_model(fixture: dict, **overrides) -> Beit3Retrieval:
    return Beit3Retrieval(Beit3Config.from_official(fixture["config"], **overrides)).eval()
