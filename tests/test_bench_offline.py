"""bench/offline.py times what its figures name."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import offline
from bench.common import Scale
from roboeye.identify import IdentifyCatalog


def test_a_fired_query_reads_the_words_where_stage_two_would(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Where the bundle reads a photo's words, the rerank benchmark's fired query reads them too, over
    the whole pool whatever the margin, as ``IdentifyEngine.identify`` does."""
    calls: list[tuple[int, bool]] = []  # (references, read_text) of each score_stage_two

    def recorded(*args: object, **kwargs: object) -> object:  # (catalog, images, reference_ids, features)
        calls.append((len(args[2]), bool(kwargs.get("read_text"))))  # type: ignore[arg-type]
        return score_stage_two(*args, **kwargs)

    score_stage_two = offline.score_stage_two
    monkeypatch.setattr(offline, "score_stage_two", recorded)
    monkeypatch.setattr(IdentifyCatalog, "words_needed", lambda self, stage: True)
    figures, _ = offline.rerank_cost(Scale("tiny"), tmp_path)
    assert calls and all(read for _, read in calls)
    assert figures["words_read"] == figures["photos"] == 1
    assert figures["K32_margin_0_05"]["references"] == 32
