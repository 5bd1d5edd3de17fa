"""Out-of-fold calibration evidence when the embedder learned from the calibration photos themselves.

With one labelled set, the queries an embedder was fitted on would flatter 2D: their
errors are not production's. Cross-fitting gives each of them evidence from an
embedder that never saw it: the fitted queries are cut into ``folds`` per item, in
file order (photos shot in sequence are near-duplicates, so a random cut would leave
near copies on both sides), and each fold is searched with an embedder of the same
backend and settings fitted on the catalog and the other folds.

The fold embedders' spaces differ (a learned whitening is only defined up to a
rotation), so a gate trained on this evidence must not see the embedding itself:
``GATE_INPUT`` is the 2D score profile alone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

from indexer.build import decode_catalog_image, embed_images, load_training_photos
from indexer.csv_files import LabelledQuery
from indexer.evaluate import Galleries
from indexer.evidence import QueryEvidence, collect_evidence
from roboeye.catalog import CatalogIndex, build_flat_index
from roboeye.gate import GateInput
from roboeye.identify import IdentifyCatalog
from roboeye.rerank import RerankCatalog

GATE_INPUT: GateInput = "profile"


def fold_of(queries: Sequence[LabelledQuery], folds: int) -> dict[str, int]:
    """query id -> fold: each item's queries in file order, cut into ``folds`` contiguous runs."""
    if folds < 2:
        raise ValueError(f"cross-fitting needs at least 2 folds, got {folds}")
    by_item: dict[str, list[LabelledQuery]] = {}
    for query in queries:
        by_item.setdefault(query.item_id, []).append(query)
    return {
        q.query_id: position * folds // len(group)
        for group in by_item.values()
        for position, q in enumerate(group)
    }


def cross_fitted_evidence(
    catalog: IdentifyCatalog,
    rerank: RerankCatalog,
    fitted: Sequence[LabelledQuery],
    scored: Sequence[LabelledQuery],
    folds: int,
    geo_depth: int,
    galleries: Galleries | None = None,
    progress: Callable[[str], None] = print,
) -> list[QueryEvidence]:
    """Evidence for the ``scored`` queries (a subset of ``fitted``, the embedder's training queries),
    each from an embedder fitted on the catalog and the ``fitted`` queries outside its fold."""
    fold = fold_of(fitted, folds)
    outside = [q.query_id for q in scored if q.query_id not in fold]
    if outside:
        raise ValueError(f"queries {outside[:5]} are not among the embedder's training queries")
    references = catalog.store.item_ids
    images = [
        decode_catalog_image(catalog.store.image_bytes(r), f"reference {r}") for r in range(len(references))
    ]
    photos = {q.query_id: load_training_photos([q]) for q in fitted}  # decoded once, used by k-1 folds
    evidence: list[QueryEvidence] = []
    for f in range(folds):
        held_out = [q for q in scored if fold[q.query_id] == f]
        if not held_out:
            continue
        training = [photo for q in fitted if fold[q.query_id] != f for photo in photos[q.query_id]]
        embedder = type(catalog.embedder).from_config(catalog.embedder.config())
        try:
            embedder.fit(images, references, training)
        except ValueError as exc:
            raise ValueError(f"cross-fitting fold {f + 1} of {folds}: {exc}") from exc
        index = CatalogIndex(build_flat_index(embed_images(images, embedder)), references)
        fold_catalog = replace(catalog, embedder=embedder, index=index, gate=None)
        evidence += collect_evidence(fold_catalog, rerank, held_out, geo_depth, galleries, geo_all_max=0)
        progress(
            f"cross-fitting: fold {f + 1}/{folds}, an embedder fitted on {len(training)} photos, "
            f"evidence for {len(held_out)} of its held-out queries"
        )
    order = {q.query_id: n for n, q in enumerate(scored)}
    return sorted(evidence, key=lambda ev: order[ev.query.query_id])
