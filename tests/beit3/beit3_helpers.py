"""What the BEiT-3 tests share: the shared fixture's path and the model it describes."""

from __future__ import annotations

import pytest
from shared_data import SHARED

from roboeye.models.beit3 import Beit3Config, Beit3Retrieval

FIXTURE = SHARED / "fixtures" / "beit3_tiny.pt"
KEYS_DIR = SHARED / "fixtures" / "keys"
needs_shared = pytest.mark.skipif(not FIXTURE.exists(), reason=f"shared fixtures not found at {SHARED}")


def tiny_model(fixture: dict, **overrides) -> Beit3Retrieval:
    return Beit3Retrieval(Beit3Config.from_official(fixture["config"], **overrides)).eval()
