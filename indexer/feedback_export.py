"""``roboeye feedback export``: the exception stations' records as the offline jobs' CSV inputs.

``catalog_additions.csv`` (item_id,image) holds the views of the records marked new item, for
``roboeye index add``: a new item id is added, an id the catalog has gains views. ``queries_feedback.csv``
(query_id,item_id,image; a record's views are the rows of one query) holds the other records, labelled
answers of items the catalog had, for ``roboeye gate train --queries``. Views of new items are left out
of it: once added they are the item's own references, and would flatter its calibration. The images are
written under ``images/`` beside the CSVs, named by their sha256, each atomically and before the CSVs
that name them, so a reader never meets a CSV row whose image is missing or half written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from indexer.csv_files import write_csv
from roboeye.feedback import FeedbackStore
from roboeye.files import write_atomic

CATALOG_ADDITIONS = "catalog_additions.csv"
QUERIES_FEEDBACK = "queries_feedback.csv"
IMAGES = "images"


@dataclass(frozen=True)
class ExportCounts:
    records: int
    new_item_views: int  # rows of catalog_additions.csv
    query_views: int  # rows of queries_feedback.csv
    images_written: int  # not in DIR/images before


def export_feedback(store: FeedbackStore, out: Path, since: float | None = None) -> ExportCounts:
    """Write the records committed at or after ``since`` (Unix time; None: all) under ``out``."""
    records = store.records(since)
    images = out / IMAGES
    images.mkdir(parents=True, exist_ok=True)
    written = 0
    additions: list[list[str]] = []
    queries: list[list[str]] = []
    for record in records:
        for view in record.views:
            path = images / view.file_name
            if not path.is_file():  # named by its content: one there already is the same bytes
                write_atomic(path, store.image(view.sha256))
                written += 1
            image = f"{IMAGES}/{view.file_name}"
            if record.new_item:
                additions.append([record.true_item_id, image])
            else:
                queries.append([f"feedback-{record.record_id}", record.true_item_id, image])
    additions = [list(row) for row in dict.fromkeys(map(tuple, additions))]  # a view sent twice adds once
    write_csv(out / CATALOG_ADDITIONS, ["item_id", "image"], additions)
    write_csv(out / QUERIES_FEEDBACK, ["query_id", "item_id", "image"], queries)
    return ExportCounts(len(records), len(additions), len(queries), written)
