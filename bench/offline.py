"""Re-ranking cost per pair (precomputed reference features or not)."""

from __future__ import annotations

from pathlib import Path

from bench.common import interleaved, ms, small_protocol
from indexer.build import load_catalog_images
from indexer.csv_files import read_queries_csv
from roboeye.backends import ReferenceData, SiftRansacScorer
from roboeye.images import ImageLimits, decode_image


def rerank_cost(workdir: Path, repeats: int) -> tuple[dict, list[str]]:
    """Seconds per pair for K = 4..32: against stored reference features vs extracting both sides."""
    paths = small_protocol("coil100", workdir / "rerank-cost", items=32, queries_per_item=1)
    _, _, _, images = load_catalog_images(paths["catalog"])
    query = decode_image(read_queries_csv(paths["val"])[0].images[0].read_bytes(), ImageLimits())
    scorer = SiftRansacScorer()
    stored = [ReferenceData(i, scorer.precompute_reference(image)) for i, image in enumerate(images)]
    results, lines = {}, ["| K | precomputed ms/pair | both sides ms/pair | ratio |", "|---|---|---|---|"]
    for k in (4, 8, 16, 32):

        def precomputed(k: int = k) -> None:
            scorer.score(scorer.prepare_query(query), stored[:k])

        def both_sides(k: int = k) -> None:
            refs = [ReferenceData(i, scorer.precompute_reference(images[i])) for i in range(k)]
            scorer.score(scorer.prepare_query(query), refs)

        t = interleaved({"precomputed": precomputed, "both_sides": both_sides}, repeats=repeats)
        ratio = t["both_sides"].median / t["precomputed"].median
        results[f"K{k}"] = {
            "precomputed_s_per_pair": t["precomputed"].median / k,
            "both_sides_s_per_pair": t["both_sides"].median / k,
            "both_over_precomputed": ratio,
        }
        lines.append(
            f"| {k} | {ms(t['precomputed'].median / k)} | {ms(t['both_sides'].median / k)} | {ratio:.1f} |"
        )
    return results, lines
