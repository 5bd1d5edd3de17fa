"""The CSV inputs of the offline jobs.

Catalog: ``item_id,image`` (one row per reference image), optionally with the item's own
words in ``title`` and ``text`` columns (any row of the item may carry them; they add up) and its
maker in ``brand`` (its words count as the item's too; every row that gives one must agree).
Item text: ``item_id`` with ``title``, ``text`` and/or ``brand`` (``index build --item-text``). Queries:
``query_id,item_id,image`` (rows sharing a query_id are the views of one query,
in order). Image paths are relative to the CSV's folder (absolute paths work too).
"""

from __future__ import annotations

import csv
import io
import random
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from roboeye.files import write_atomic

TEXT_COLUMNS = ("title", "text")  # an item's own words, as a catalog holds them
BRAND_COLUMN = "brand"  # the item's maker: its items are the siblings only their words tell apart


@dataclass
class CatalogRow:
    item_id: str
    image: Path
    text: list[str] = field(default_factory=list)  # the row's non-empty TEXT_COLUMNS and brand
    brand: str = ""


def _texts(row: dict[str, str]) -> list[str]:
    return [value.strip() for c in (*TEXT_COLUMNS, BRAND_COLUMN) if (value := row.get(c) or "").strip()]


def _brand(row: dict[str, str]) -> str:
    return (row.get(BRAND_COLUMN) or "").strip()


@dataclass
class ItemTexts:
    """The catalog's own words and makers, per item (catalog CSV columns or ``--item-text``)."""

    texts: dict[str, list[str]] = field(default_factory=dict)  # item id -> its text columns
    brands: dict[str, str] = field(default_factory=dict)  # item id -> its brand, where given

    def add(self, item_id: str, texts: list[str], brand: str, where: str) -> None:
        """Join one row's texts; ValueError at ``where`` if its brand contradicts one given before."""
        if texts:
            self.texts.setdefault(item_id, []).extend(texts)
        if brand:
            known = self.brands.setdefault(item_id, brand)
            if known != brand:
                raise ValueError(f"{where}: item {item_id!r} has brand {brand!r}, and {known!r} before")

    def join(self, other: ItemTexts, where: str) -> None:
        """Add ``other``'s texts and brands (ValueError at ``where`` on a contradicting brand)."""
        for item_id in dict.fromkeys([*other.texts, *other.brands]):
            self.add(item_id, other.texts.get(item_id, []), other.brands.get(item_id, ""), where)

    def __bool__(self) -> bool:
        return bool(self.texts or self.brands)


@dataclass
class LabelledQuery:
    query_id: str
    item_id: str
    images: list[Path] = field(default_factory=list)
    container_id: str = ""


def read_csv_rows(path: Path, required: tuple[str, ...], allow_empty: bool = False) -> list[dict[str, str]]:
    """The rows of a CSV input whose header has the ``required`` columns, each filled in; ValueError
    naming the file otherwise (also where it has no rows, unless ``allow_empty``). UTF-8, with or
    without the byte-order mark Excel writes."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            missing = [c for c in required if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: header lacks column(s) {missing}; expected {','.join(required)}")
            rows = list(reader)
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text; save it as UTF-8 CSV") from None
    for line, row in enumerate(rows, start=2):
        empty = [c for c in required if not (row.get(c) or "").strip()]
        if empty:
            raise ValueError(f"{path}:{line}: empty {', '.join(empty)}")
    if not rows and not allow_empty:
        raise ValueError(f"{path} has a header but no rows")
    return rows


def read_catalog_csv(path: Path, allow_empty: bool = False) -> list[CatalogRow]:
    base = path.parent
    return [
        CatalogRow(r["item_id"].strip(), base / r["image"].strip(), _texts(r), _brand(r))
        for r in read_csv_rows(path, ("item_id", "image"), allow_empty)
    ]


def read_item_text_csv(path: Path) -> ItemTexts:
    """Each item's texts and brand, from a CSV with ``item_id`` and at least one of TEXT_COLUMNS
    and BRAND_COLUMN."""
    rows = read_csv_rows(path, ("item_id",))
    columns = (*TEXT_COLUMNS, BRAND_COLUMN)
    if not set(columns) & set(rows[0]):
        raise ValueError(f"{path}: header has none of the text columns {', '.join(columns)}")
    out = ItemTexts()
    for line, row in enumerate(rows, start=2):
        out.add(row["item_id"].strip(), _texts(row), _brand(row), f"{path}:{line}")
    return out


def read_queries_csv(path: Path) -> list[LabelledQuery]:
    base = path.parent
    queries: dict[str, LabelledQuery] = {}
    for line, row in enumerate(read_csv_rows(path, ("query_id", "item_id", "image")), start=2):
        qid, item = row["query_id"].strip(), row["item_id"].strip()
        query = queries.setdefault(
            qid, LabelledQuery(qid, item, container_id=(row.get("container_id") or "").strip())
        )
        if query.item_id != item:
            raise ValueError(f"{path}:{line}: query {qid} has rows for items {query.item_id!r} and {item!r}")
        query.images.append(base / row["image"].strip())
    return list(queries.values())


def seeded_sample(queries: Sequence[LabelledQuery], limit: int | None, seed: int) -> list[LabelledQuery]:
    """``limit`` queries drawn with ``seed``, in file order (all of them when ``limit`` is None or larger)."""
    if limit is None or limit >= len(queries):
        return list(queries)
    return [queries[i] for i in sorted(random.Random(seed).sample(range(len(queries)), limit))]


def first_share_per_item(queries: Sequence[LabelledQuery], share: float) -> list[LabelledQuery]:
    """Per item, the first ``share`` of its queries in file order (all but one at most, one at least).

    Photos shot in sequence are near-duplicates of their neighbours, so a random split
    would leave the rest near copies of what was learned from; a cut in file order does not.
    """
    if not 0.0 < share <= 1.0:
        raise ValueError(f"the share of training queries must be in (0, 1], got {share}")
    by_item: dict[str, list[LabelledQuery]] = {}
    for query in queries:
        by_item.setdefault(query.item_id, []).append(query)
    keep = set()
    for group in by_item.values():
        count = len(group) if share == 1.0 else max(1, min(round(share * len(group)), len(group) - 1))
        keep.update(q.query_id for q in group[:count])
    return [q for q in queries if q.query_id in keep]


def write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    """Write a CSV atomically (``write_atomic``): a reader sees the old file or the whole new one."""
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(header)
    writer.writerows(rows)
    write_atomic(path, text.getvalue().encode())
