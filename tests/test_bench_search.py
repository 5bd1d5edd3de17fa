"""bench/search.py's figures are computed from what was timed."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import search
from bench.common import Timing


def test_batch_throughput_counts_the_queries_searched(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With fewer than 32 queries (the real descriptors' held-out tenth in a quick run), a batch
    holds them all, and its queries per second count those, not 32."""
    second = Timing(1.0, 1.0, 1.0, [1.0])  # every variant's round takes 1 s
    monkeypatch.setattr(search, "interleaved", lambda variants, repeats: dict.fromkeys(variants, second))
    vectors, queries = search.synthetic_catalog(600, 10)
    figures = search.compare(vectors, queries, tmp_path, repeats=1, hnsw=True)
    assert {name: f["qps_batch32"] for name, f in figures.items()} == dict.fromkeys(figures, 10.0)
