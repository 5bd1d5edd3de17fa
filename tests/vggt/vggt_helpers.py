"""What the VGGT tests share: the shared fixture's paths and the COIL-100 photos they run on."""

from __future__ import annotations

from shared_data import SHARED

VGGT_FIXTURE = SHARED / "fixtures" / "vggt_tiny.pt"
KEYS_DIR = SHARED / "fixtures" / "keys"
COIL100 = SHARED / "datasets" / "coil100"
