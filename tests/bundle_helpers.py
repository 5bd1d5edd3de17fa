"""Small typed manifests for tests of the bundle store (no real catalog behind them)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from roboeye.bundle import Backend, Content, Embedder, Fit, GateRecord, Rerank


def tiny_content(**changes: Any) -> Content:
    """A valid one-reference manifest content; ``changes`` replace fields (``gate=GATE`` calibrates it)."""
    content = Content(
        embedder=Embedder("e", {}),
        scorer=Backend("s", {}),
        dimension=4,
        reference_count=1,
        item_count=1,
        index={"kind": "exact"},
        rerank=Rerank(16, {"kind": "linear", "weight": 0.5}),
        fit=Fit(1, 1),
    )
    return replace(content, **changes)


GATE = GateRecord(kind="margin_rule", parent="v0", stats={}, training={}, max_margin=0.01)
