"""Offline stage costs: stage one per photo for each 2D backend, re-ranking per pair and per fired
query beside stage one, the words read on a fired query."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.common import Scale, Skipped, Timing, built_bundle, interleaved, ms, small_protocol
from indexer.build import load_catalog_images
from indexer.csv_files import read_queries_csv
from roboeye.backends import ReferenceData, embedder_class
from roboeye.errors import CheckpointError
from roboeye.gate import GateTrainingConfig
from roboeye.identify import IdentifyCatalog
from roboeye.images import ImageLimits, decode_image
from roboeye.ranking import verified
from roboeye.rerank import RerankCatalog, score_stage_two

RERANK_POOLS = (4, 8, 16, 32)
MARGINS = GateTrainingConfig.pool_margins


def rerank_cost(scale: Scale, workdir: Path) -> tuple[dict, list[str]]:
    """Stage two per pair at K = 4..32 and per fired query, beside stage one, in one interleaved run.

    A calibrated root over 32 grocery catalog images (``built_bundle``; tiny: demo items); each round
    takes every variant over the same val photos, each query view prepared once outside the pair
    timings. Per pair: ``stored``, the references as the loaded catalog holds them (the bundle's
    precomputed features); ``both sides``, the reference's features extracted from its pixels per
    pair too (what a scorer without stored features pays). Per query: ``stage one``, the view
    embedded (``cnn_vlad``, its SIFT features handed over), and a query fired at K,
    ``score_stage_two`` from those features against the first K references of its stage-one ranking;
    at K=32 also with each candidate pool margin of ``gate train`` (only the references within it
    of the best 2D score, ``ranking.verified``). Where the bundle would read a photo's words
    (``IdentifyCatalog.words_needed``), its fired query reads them too, over every reference of the
    pool, as stage two does.
    """
    # 32 references (tiny: 16 demo items of 2 views, the pipelines' tiny root)
    root, paths = built_bundle(workdir, "grocery", scale.pick(32, 32, 16), 1, synthetic=scale.synthetic)
    catalog, identify = RerankCatalog.load(root), IdentifyCatalog.load(root)
    scorer, embedder = catalog.scorer, identify.embedder
    queries = read_queries_csv(paths["val"])[: scale.pick(4, 2, 1)]
    photos = [decode_image(query.images[0].read_bytes(), ImageLimits()) for query in queries]
    embedded = [embedder.embed_queries_and_features([[photo]])[0] for photo in photos]
    stages = [identify.stage_one(embedding, max(RERANK_POOLS)) for embedding, _ in embedded]
    ranked = [stage.ref_ids for stage in stages]
    reads = [identify.words_needed(stage) for stage in stages]
    within = {  # margin -> each photo's references at K=32 within it (all where its words are read)
        m: [
            s.ref_ids[: max(RERANK_POOLS)][verified(s.ref_scores[: max(RERANK_POOLS)], None if read else m)]
            for s, read in zip(stages, reads, strict=True)
        ]
        for m in MARGINS
    }
    prepared = [scorer.prepare_features(features[0]) for _, features in embedded]
    _, _, _, images = load_catalog_images(paths["catalog"])
    stored = [catalog.store.reference(r) for r in range(max(RERANK_POOLS))]

    def pairs(references: list[ReferenceData]) -> None:
        for query in prepared:
            scorer.score(query, references)

    def both_sides(k: int) -> None:
        for query in prepared:
            scorer.score(query, [ReferenceData(r, scorer.precompute_reference(images[r])) for r in range(k)])

    def fired(k: int, margin: float | None = None) -> None:
        for i, (_, features) in enumerate(embedded):
            ids = ranked[i][:k] if margin is None else within[margin][i]
            score_stage_two(catalog, [photos[i]], ids.tolist(), features, read_text=reads[i])

    variants = {"stage one": lambda: [embedder.embed_queries_and_features([[photo]]) for photo in photos]}
    for k in RERANK_POOLS:
        variants[f"stored K{k}"] = lambda k=k: pairs(stored[:k])
        variants[f"both sides K{k}"] = lambda k=k: both_sides(k)
        variants[f"fired K{k}"] = lambda k=k: fired(k)
    for m in MARGINS:
        variants[f"fired K32 margin {m}"] = lambda m=m: fired(max(RERANK_POOLS), m)
    t = {
        name: timing.median / len(photos)
        for name, timing in interleaved(variants, scale.pick(5, 2, 1)).items()
    }
    results: dict = {"photos": len(photos), "words_read": sum(reads), "stage_one_s": t["stage one"]}
    lines = [
        f"{len(photos)} val photos a round ({sum(reads)} whose words a fired query reads); stage one "
        f"(cnn_vlad embed) {ms(t['stage one'])} ms per query",
        "",
        "| K | stored ms/pair | both sides ms/pair | both sides / stored | fired query ms "
        "| fired / stage one |",
        "|---|---|---|---|---|---|",
    ]
    for k in RERANK_POOLS:
        stored_s, both_s = (t[f"{v} K{k}"] / k for v in ("stored", "both sides"))
        results[f"K{k}"] = figures = {
            "stored_s_per_pair": stored_s,
            "both_sides_s_per_pair": both_s,
            "both_sides_over_stored": both_s / stored_s,
            "fired_query_s": t[f"fired K{k}"],
            "fired_over_stage_one": t[f"fired K{k}"] / t["stage one"],
        }
        lines.append(
            f"| {k} | {ms(stored_s)} | {ms(both_s)} | {figures['both_sides_over_stored']:.2f} "
            f"| {ms(figures['fired_query_s'])} | {figures['fired_over_stage_one']:.2f} |"
        )
    lines += ["", "| K=32, pool margin | references verified | fired query ms | fired / stage one |"]
    lines.append("|---|---|---|---|")
    for m in MARGINS:
        fired_s = t[f"fired K32 margin {m}"]
        results[f"K32_margin_{m:g}".replace(".", "_")] = figures = {  # no dot: a key of figure paths
            "references": float(np.mean([len(ids) for ids in within[m]])),
            "fired_query_s": fired_s,
            "fired_over_stage_one": fired_s / t["stage one"],
        }
        lines.append(
            f"| {m} | {figures['references']:.1f} | {ms(fired_s)} | {figures['fired_over_stage_one']:.2f} |"
        )
    return results, lines


def catalog_and_photos(
    protocol: str, folder: Path, items: int, scale: Scale
) -> tuple[list[str], list[np.ndarray], list[np.ndarray]]:
    """A small protocol's catalog (item ids and images, one a reference) and its val photos' first
    views, decoded."""
    paths = small_protocol(protocol, folder, items, 1, synthetic=scale.synthetic)
    _, item_ids, _, images = load_catalog_images(paths["catalog"])
    queries = read_queries_csv(paths["val"])
    return item_ids, images, [decode_image(q.images[0].read_bytes(), ImageLimits()) for q in queries]


# variant -> (2D backend, options): the CNN's forward on each runtime (onnxruntime is the CPU default)
STAGE_ONE_VARIANTS = {
    "rootsift_vlad": ("rootsift_vlad", {}),
    "cnn (onnxruntime)": ("cnn", {}),
    "cnn (torch)": ("cnn", {"runtime": "torch"}),
    "cnn_vlad (onnxruntime)": ("cnn_vlad", {}),
    "cnn_vlad (torch)": ("cnn_vlad", {"cnn": {"runtime": "torch"}}),
}


def stage_one_cost(scale: Scale, workdir: Path) -> tuple[dict, list[str]]:
    """Seconds to embed one grocery val photo (one view) per 2D backend and CNN runtime, fitted on a
    16-item catalog."""
    repeats = scale.pick(5, 2, 1)
    folder, items = workdir / "stage-one-cost", scale.pick(16, 16, 4)
    item_ids, images, photos = catalog_and_photos("grocery", folder, items, scale)
    variants = {}
    for name, (backend, options) in STAGE_ONE_VARIANTS.items():
        embedder = embedder_class(backend).from_options(options)
        embedder.fit(images, item_ids)

        def embed_each(embedder=embedder) -> None:
            for photo in photos:
                embedder.embed_views([photo])

        variants[name] = embed_each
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


def text_read_cost(scale: Scale, workdir: Path) -> tuple[dict, list[str]]:
    """Seconds to read one grocery val photo's words at each detector size, in the region of the item
    geometry matched best (stage two's read: ``sift_ransac`` against the catalog images), and to score
    them against an 8-item pool, beside stage one's embedding of the same photo (``cnn_vlad``), in one
    run; Skipped where the reader's package (an optional install) is missing."""
    from roboeye.backends import SiftRansacScorer, reader_class
    from roboeye.backends.text_reader import Region
    from roboeye.rerank import OUTLINE_MARGIN
    from roboeye.text import CatalogText, words_of

    try:
        readers = {side: reader_class("rapidocr").from_options({"det_side": side}) for side in TEXT_DET_SIDES}
    except CheckpointError as exc:
        raise Skipped(str(exc)) from exc
    repeats = scale.pick(3, 1, 1)
    item_ids, images, photos = catalog_and_photos(
        "grocery_packages", workdir / "text-cost", scale.pick(16, 16, 2), scale
    )
    embedder = embedder_class("cnn_vlad").from_options({})
    embedder.fit(images, item_ids)
    pairs = zip(item_ids, images, strict=True)
    text = CatalogText({item: words_of(readers[736].read(image)) for item, image in pairs})
    pool = list(dict.fromkeys(item_ids))[:8]
    query_words = [words_of(readers[736].read(photo)) for photo in photos]
    variants = {"stage one (cnn_vlad)": lambda: [embedder.embed_views([photo]) for photo in photos]}
    for side, reader in readers.items():
        variants[f"read, det_side {side}"] = lambda reader=reader: [reader.read(photo) for photo in photos]
    scorer = SiftRansacScorer()
    references = [ReferenceData(r, scorer.precompute_reference(image)) for r, image in enumerate(images)]

    def region_of(photo: np.ndarray) -> Region | None:
        query = scorer.prepare_query(photo)
        best = references[int(np.argmax(scorer.score(query, references)))]
        outline = scorer.item_outline(query, best, photo.shape[:2])
        return None if outline is None else Region(outline, OUTLINE_MARGIN * max(photo.shape[:2]))

    regions = [region_of(photo) for photo in photos]
    variants["read in the item's region, det_side 736"] = lambda: [
        readers[736].read_lines(photo, region) for photo, region in zip(photos, regions, strict=True)
    ]
    variants["score words, 8-item pool"] = lambda: [text.score(words, pool) for words in query_words]
    heading = (
        f"{len(photos)} grocery Packages val photos a round ({sum(r is not None for r in regions)} with "
        f"a matched item's region), {repeats} rounds interleaved"
    )
    timings = interleaved(variants, repeats=repeats)
    return per_photo_table(timings, len(photos), "stage one (cnn_vlad)", heading)
