"""``roboeye index add`` / ``index remove``: publish a catalog change without re-embedding the rest.

A new version shares every file of the published one it does not change by hard
link (``roboeye.bundle.share_file``): the fitted embedder, the gate, and the
reference segments (packed images and re-ranking features). ``add`` embeds only
the new references with the bundle's own fitted embedder, writes them as one new
segment and appends their vectors to the index (trained IVF/PQ parts kept);
``remove`` drops the references of the removed items from the reference table
and re-fills the index from the stored vectors of the rest. Segment rows nobody
points at stay on disk, shared, until the next full build.

The embedder and the gate were fitted on the catalog as it was at the last full
build; each change says when the catalog has moved far enough from that fit to
warrant one (``DriftPolicy``).
"""

from __future__ import annotations

import hashlib
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from indexer.build import (
    IndexSettings,
    catalog_words,
    checked_recall,
    embed_references,
    printed_items,
    read_catalog,
    take_text_lines,
    text_block,
    write_catalog_text,
    write_version,
)
from roboeye.backends import TextReader, scorer_class
from roboeye.bundle import Changes, Content, Manifest, new_version_name, publish_root_of, read_manifest
from roboeye.catalog import (
    CATALOG_TEXT_FILE,
    REFERENCES_FILE,
    CatalogIndex,
    ReferenceStore,
    load_catalog_text,
    load_embedder,
    load_index,
    load_reference_store,
    load_text_reader,
    write_reference_table,
    write_segment,
)
from roboeye.index_spec import INDEX_FILES, extend_index, refill_index
from roboeye.text import Word


@dataclass(frozen=True)
class DriftPolicy:
    """When a catalog change advises a full rebuild (re-fit the embedder, re-train the index)."""

    max_changed_share: float = 0.2  # added + removed references since the fit, over the fitted count


@dataclass
class CatalogChange:
    """What ``add_items`` / ``remove_items`` published, and the advice that goes with it."""

    manifest: Manifest
    added_references: int
    removed_references: int
    seconds: float
    advice: list[str] = field(default_factory=list)  # empty: no reason to rebuild yet


@dataclass
class _Published:
    manifest: Manifest
    store: ReferenceStore
    index: CatalogIndex


def _load(bundle_path: Path) -> _Published:
    # Checksums are not re-read here: shared files keep their recorded hashes, and every
    # service re-verifies them when it loads the new version.
    manifest = read_manifest(bundle_path, verify_checksums=False)
    store = load_reference_store(manifest, with_features=False)
    return _Published(manifest, store, load_index(manifest, store.item_ids, exact_on_disk=False))


def _drift_advice(content: Content, added_items: int, policy: DriftPolicy) -> list[str]:
    fit, changes = content.fit, content.changes_since_fit
    changed = changes.added_references + changes.removed_references
    share = changed / max(1, fit.reference_count)
    advice = []
    if share > policy.max_changed_share:
        advice.append(
            f"{changed} references ({share:.0%} of the {fit.reference_count} the embedder was fitted on) "
            f"were added or removed since the last full build, over {policy.max_changed_share:.0%}: "
            "run roboeye index build (and gate train) to re-fit the embedder, index and gate"
        )
    if added_items and content.embedder.fitted_on_queries:
        advice.append(
            f"the embedder learned its whitening from labelled photos, which the {added_items} new item(s) "
            "lack: their 2D ranking is close to random until a full build with --train-queries covering them"
        )
    return advice


def _checked_recall(index: CatalogIndex, block: dict[str, Any]) -> dict[str, Any]:
    """Re-measure a compressed index's recall after the change; refuse it below the recorded floor."""
    if index.spec.kind == "exact":
        return dict(block)
    recall = dict(block.get("recall") or {"k": 16, "sample": 500})
    floor = float(block.get("min_recall", IndexSettings.min_recall))
    sample = min(int(recall["sample"]), index.index.ntotal)
    value = checked_recall(index.index, index.spec, int(recall["k"]), sample, floor)
    return {**block, "recall": {**recall, "value": round(value, 5), "sample": sample}}


def _changed_text(
    old: Manifest,
    added: dict[str, list[Word]],
    added_brands: dict[str, str],
    added_printed: set[str],
    removed: set[str],
) -> tuple[dict[str, list[Word]], dict[str, str], set[str]]:
    """The items' words, brands and printed items after the change: the removed items' gone, the
    added references' words joined to their items' (new or known), a brand given now replacing the
    one before, an item printed once its new references show words."""
    text = load_catalog_text(old)
    words = {} if text is None else {item: list(text.words(item)) for item in text.items()}
    brands = {} if text is None else text.brands()
    printed = set() if text is None else {item for item in words if text.prints_words(item)}
    for item in removed:
        words.pop(item, None)
        brands.pop(item, None)
    for item, found in added.items():
        known = {w.key for w in words.get(item, [])}
        words[item] = words.get(item, []) + [w for w in found if w.key not in known]
    return words, {**brands, **added_brands}, (printed | added_printed) - removed


def _reference_reader(manifest: Manifest) -> TextReader | None:
    """The reader for the new references' words: the bundle's, only where its build read the references
    (``--no-read-references`` records a reader for the queries alone)."""
    text = manifest.content.text
    return load_text_reader(manifest) if text is not None and "references" in text.sources else None


class _KnownViews:
    """``index add``'s ``skip``: a row whose image the catalog already holds for its item (the same bytes),
    or an earlier row of the same file adds, is left out, so a retried or re-exported addition adds
    nothing twice. Only the references of the rows' own items are read."""

    def __init__(self, store: ReferenceStore) -> None:
        self._store = store
        self._references: dict[str, list[int]] = defaultdict(list)
        for ref_id, item in enumerate(store.item_ids):
            self._references[item].append(ref_id)
        self._held: dict[str, set[str]] = {}
        self.skipped = 0

    def __call__(self, item_id: str, blob: bytes) -> bool:
        held = self._held.get(item_id)
        if held is None:
            references = self._references.get(item_id, [])
            held = self._held[item_id] = {_digest(self._store.image_bytes(r)) for r in references}
        digest = _digest(blob)
        if digest in held:
            self.skipped += 1
            return True
        held.add(digest)
        return False


def _digest(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


def _publish_change(
    old: _Published,
    store: ReferenceStore,
    index: CatalogIndex,
    write_files: Callable[[Path], None],
    update: dict[str, Any],
    added_items: int,
    policy: DriftPolicy,
    words: dict[str, list[Word]],
    brands: dict[str, str],
    printed: set[str],
    read_seconds: float = 0.0,
    new_sources: tuple[str, ...] = (),
) -> tuple[Manifest, list[str]]:
    content = old.manifest.content
    before_text = content.text
    reader = load_text_reader(old.manifest)
    sources = tuple(dict.fromkeys((before_text.sources if before_text else ()) + new_sources))
    read_seconds += before_text.read_seconds if before_text else 0
    text = text_block(words, brands, reader, sources, read_seconds, printed)
    before = content.changes_since_fit
    changes = Changes(
        before.added_references + update.get("added_references", 0),
        before.removed_references + update.get("removed_references", 0),
        before.added_items + update.get("added_items", 0),
    )
    content = replace(
        content,
        reference_count=len(store.item_ids),
        item_count=len(set(store.item_ids)),
        changes_since_fit=changes,
        index=_checked_recall(index, content.index),
        update={**update, "parent": old.manifest.version},
        text=None if text is None else text[1],
    )
    live = {s.images_file for s in store.segments} | {s.features_file for s in store.segments}
    segment_files = {s.images_file for s in old.store.segments} | {
        s.features_file for s in old.store.segments
    }
    replaced = INDEX_FILES | {REFERENCES_FILE, CATALOG_TEXT_FILE} | (segment_files - live)

    def write_all(staging: Path) -> None:
        write_files(staging)
        write_reference_table(staging, store)
        if text is not None:
            write_catalog_text(staging, text[0])

    version = new_version_name()
    root = publish_root_of(old.manifest.directory)
    manifest = write_version(root, index.index, content, write_all, old.manifest, replaced, version)
    return manifest, _drift_advice(content, added_items, policy)


def add_items(
    bundle_path: Path,
    catalog_csv: Path,
    progress: Callable[[str], None] = print,
    policy: DriftPolicy = DriftPolicy(),
) -> CatalogChange:
    """Embed the rows of ``catalog_csv`` (``item_id,image``) with the bundle's fitted embedder, append
    them to the catalog and publish a new version; unchanged references are shared, not re-embedded.
    Rows the catalog already holds are left out; where that leaves none, nothing is published."""
    start = time.perf_counter()
    old = _load(bundle_path)
    known = _KnownViews(old.store)
    new = read_catalog(catalog_csv, skip=known)
    if known.skipped:
        held = f"{known.skipped} row(s) the catalog holds already (the same item and image)"
        progress(f"{catalog_csv}: {held} left out")
    if not new.item_ids:
        progress(f"nothing new to add: {old.manifest.version} is unchanged")
        return CatalogChange(old.manifest, 0, 0, time.perf_counter() - start)
    manifest = old.manifest
    embedder = load_embedder(manifest)
    scorer = scorer_class(manifest.content.scorer.backend).from_config(manifest.content.scorer.config)
    vectors, features = embed_references(new.images, embedder, scorer, _reference_reader(manifest))
    lines, read_seconds = take_text_lines(features)
    added = catalog_words(new.item_ids, lines, new.text.texts)
    printed = printed_items(new.item_ids, lines)
    words, brands, printed = _changed_text(manifest, added, new.text.brands, printed, set())
    progress(f"embedded {len(vectors)} new references ({time.perf_counter() - start:.1f} s)")
    extend_index(old.index.index, old.index.spec, vectors)
    item_ids = list(old.store.item_ids) + new.item_ids
    index = CatalogIndex(old.index.index, item_ids, old.index.spec)
    tag = f"s{len(old.store.segments)}-{new_version_name()}"
    store = ReferenceStore(
        item_ids,
        list(old.store.names) + new.names,
        list(old.store.segments),  # the new segment is appended when it is written
        np.concatenate([old.store.segment_of, np.full(len(new.item_ids), len(old.store.segments))]),
        np.concatenate([old.store.row_of, np.arange(len(new.item_ids))]),
    )

    def write_files(staging: Path) -> None:
        store.segments.append(write_segment(staging, new.blobs, features, tag))

    added_items = len(set(new.item_ids) - set(old.store.item_ids))
    update = {
        "op": "add",
        "catalog": str(catalog_csv),
        "added_references": len(new.item_ids),
        "added_items": added_items,
    }
    new_sources = ("catalog",) if new.text else ()
    published, advice = _publish_change(
        old, store, index, write_files, update, added_items, policy, words, brands, printed, read_seconds,
        new_sources,
    )  # fmt: skip
    seconds = time.perf_counter() - start
    progress(f"published {published.directory}: +{len(new.item_ids)} references ({seconds:.1f} s)")
    return CatalogChange(published, len(new.item_ids), 0, seconds, advice)


def remove_items(
    bundle_path: Path,
    item_ids: Sequence[str],
    progress: Callable[[str], None] = print,
    policy: DriftPolicy = DriftPolicy(),
) -> CatalogChange:
    """Drop every reference of ``item_ids`` and publish a new version; the rest keep their vectors
    and features (reference ids are renumbered in order)."""
    start = time.perf_counter()
    if not item_ids:
        raise ValueError("name at least one item to remove")
    old = _load(bundle_path)
    known = set(old.store.item_ids)
    unknown = [i for i in dict.fromkeys(item_ids) if i not in known]
    if unknown:
        shown = ", ".join(repr(i) for i in unknown[:5]) + (" ..." if len(unknown) > 5 else "")
        raise ValueError(f"{len(unknown)} item(s) to remove are not in the catalog: {shown}")
    removed = set(item_ids)
    keep = np.asarray([i for i, item in enumerate(old.store.item_ids) if item not in removed], np.int64)
    if len(keep) == 0:
        raise ValueError("removing these items would leave the catalog empty")
    vectors = old.index.vectors(keep)
    spec = old.index.spec
    kept_items = [old.store.item_ids[i] for i in keep]
    index = CatalogIndex(refill_index(old.index.index, spec, vectors), kept_items, spec)
    live = sorted(set(old.store.segment_of[keep].tolist()))
    renumber = {old_s: new_s for new_s, old_s in enumerate(live)}
    store = ReferenceStore(
        kept_items,
        [old.store.names[i] for i in keep],
        [old.store.segments[s] for s in live],
        np.asarray([renumber[s] for s in old.store.segment_of[keep].tolist()], np.int64),
        old.store.row_of[keep],
    )
    removed_refs = len(old.store.item_ids) - len(keep)
    update = {"op": "remove", "removed_items": len(removed), "removed_references": removed_refs}
    words, brands, printed = _changed_text(old.manifest, {}, {}, set(), removed)
    published, advice = _publish_change(
        old, store, index, lambda _: None, update, 0, policy, words, brands, printed
    )
    seconds = time.perf_counter() - start
    progress(f"published {published.directory}: -{removed_refs} references of {len(removed)} items")
    return CatalogChange(published, 0, removed_refs, seconds, advice)
