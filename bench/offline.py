"""Offline stage costs: stage one per photo for each 2D backend, re-ranking per pair (precomputed
reference features or not)."""

from __future__ import annotations

from pathlib import Path

from bench.common import Scale, Timing, interleaved, ms, small_protocol
from indexer.build import load_catalog_images
from indexer.csv_files import read_queries_csv
from roboeye.backends import ReferenceData, SiftRansacScorer, embedder_class
from roboeye.images import ImageLimits, decode_image


def rerank_cost(workdir: Path, scale: Scale) -> tuple[dict, list[str]]:
    """Seconds per pair for K = 4..32: against stored reference features vs extracting both sides."""
    repeats = scale.pick(10, 3, 1)
    paths = small_protocol(
        "coil100", workdir / "rerank-cost", scale.pick(32, 32, 16), 1, synthetic=scale.synthetic
    )  # 32 references at least (tiny: 16 demo items of 2 views)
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


STAGE_ONE_BACKENDS = ("rootsift_vlad", "cnn", "cnn_vlad")


def stage_one_cost(workdir: Path, scale: Scale) -> tuple[dict, list[str]]:
    """Seconds to embed one grocery val photo (one view) per 2D backend, fitted on a 16-item catalog."""
    repeats = scale.pick(5, 2, 1)
    paths = small_protocol(
        "grocery", workdir / "stage-one-cost", scale.pick(16, 16, 4), 1, synthetic=scale.synthetic
    )
    _, item_ids, _, images = load_catalog_images(paths["catalog"])
    photos = [
        decode_image(query.images[0].read_bytes(), ImageLimits()) for query in read_queries_csv(paths["val"])
    ]
    variants = {}
    for backend in STAGE_ONE_BACKENDS:
        embedder = embedder_class(backend).from_options({})
        embedder.fit(images, item_ids)

        def embed_each(embedder=embedder) -> None:
            for photo in photos:
                embedder.embed_views([photo])

        variants[backend] = embed_each
    heading = f"{len(photos)} photos a round, {repeats} rounds interleaved"
    return per_photo_table(interleaved(variants, repeats=repeats), len(photos), "rootsift_vlad", heading)


def per_photo_table(
    timings: dict[str, Timing], photos: int, base: str, heading: str
) -> tuple[dict, list[str]]:
    """Seconds per photo of each variant and its ratio to ``base``'s, measured in the same run."""
    results = {
        name: {"s_per_photo": t.median / photos, "over_base": t.median / timings[base].median}
        for name, t in timings.items()
    }
    lines = [heading, "", f"| variant | ms per photo | over {base} |", "|---|---|---|"]
    lines += [f"| {name} | {ms(f['s_per_photo'])} | {f['over_base']:.2f} |" for name, f in results.items()]
    return {"base": base, **results}, lines


TEXT_DET_SIDES = (736, 480, 400)


def text_read_cost(workdir: Path, scale: Scale) -> tuple[dict, list[str]]:
    """Seconds to read one grocery val photo's words at each detector size, and to score them against
    an 8-item pool, beside stage one's embedding of the same photo (``cnn_vlad``), in one run."""
    from roboeye.backends import reader_class
    from roboeye.text import CatalogText, words_of

    repeats = scale.pick(3, 1, 1)
    paths = small_protocol(
        "grocery_packages", workdir / "text-cost", scale.pick(16, 16, 4), 1, synthetic=scale.synthetic
    )
    _, item_ids, _, images = load_catalog_images(paths["catalog"])
    photos = [
        decode_image(query.images[0].read_bytes(), ImageLimits()) for query in read_queries_csv(paths["val"])
    ]
    embedder = embedder_class("cnn_vlad").from_options({})
    embedder.fit(images, item_ids)
    readers = {side: reader_class("rapidocr").from_options({"det_side": side}) for side in TEXT_DET_SIDES}
    pairs = zip(item_ids, images, strict=True)
    text = CatalogText({item: words_of(readers[736].read(image)) for item, image in pairs})
    pool = list(dict.fromkeys(item_ids))[:8]
    query_words = [words_of(readers[736].read(photo)) for photo in photos]
    variants = {"stage one (cnn_vlad)": lambda: [embedder.embed_views([photo]) for photo in photos]}
    for side, reader in readers.items():
        variants[f"read, det_side {side}"] = lambda reader=reader: [reader.read(photo) for photo in photos]
    variants["score words, 8-item pool"] = lambda: [text.score(words, pool) for words in query_words]
    heading = f"{len(photos)} grocery Packages val photos a round, {repeats} rounds interleaved"
    timings = interleaved(variants, repeats=repeats)
    return per_photo_table(timings, len(photos), "stage one (cnn_vlad)", heading)
