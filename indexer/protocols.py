"""``roboeye protocol``: write catalog and query CSVs for the development data sets in ../shared/datasets.

The CSVs point at the images in place (absolute paths); nothing is copied.
Protocols (see ../shared/datasets/README.md). Each writes three query sets:
``train`` (what the embedder may learn from), ``calib`` (what gate training learns
K, the fusion, the gate and stage-one weights from: photos whose 2D errors look like
production's, so never the embedder's own capture session) and ``val`` (reported).

- grocery: catalog = the 81 iconic images; train = query_train; query_val (another
  capture session) is split per item, seeded, into calib and val halves.
- grocery_packages: the same restricted to the 31 packaged SKUs (catalog and queries).
  Both give each catalog row its item's own words from ``item_text.csv``: ``title``; in
  ``text``, the maker and volume; in ``brand``, the maker (what a warehouse catalog holds; the
  descriptions are left out). Produce has no maker, so no brand.
- coil100: catalog = poses 0/90/180/270; val = the other multiples of 15 degrees;
  train = poses 5, 50, 95, ... (every 45 degrees from 5); calib = poses 10, 25, 40, ...
  (15k + 10), which neither the embedder nor the report sees.
- eth80: catalog = views 000-000, 090-000, 090-090, 090-180, 090-270; of the other 36
  views, even ones are train and odd ones alternate between calib and val.
- coil100_mv: the coil100 catalog; each query is three views 30 degrees apart
  (p, p+30, p+60), none of them a catalog pose: val starts at 15 and 45 (+ multiples
  of 90), train starts at 5 + multiples of 45, calib at 10 + multiples of 45.

Open set (``unknown_share`` > 0): a seeded share of the items is left out of the
catalog, as new SKUs not yet indexed. Their references and training photos are
dropped (the embedder must not learn them); half of them keep their calib queries,
the other half their val queries, so the items the report calls unknown are ones
calibration never saw (with a single unknown item, it is in both). Those queries
must come back NOT_IN_CATALOG. ``unknown_items.csv`` lists them (item_id,split).
"""

from __future__ import annotations

import csv
import random
from collections.abc import Callable
from pathlib import Path

from indexer.csv_files import BRAND_COLUMN, TEXT_COLUMNS, write_csv

ETH80_CATALOG_VIEWS = {"000-000", "090-000", "090-090", "090-180", "090-270"}
QUERY_SPLITS = ("train", "calib", "val")
CALIBRATION_SEED = 0
UNKNOWN_SEED = 0
Split = Callable[[dict[str, str], int], str | None]  # (manifest row, index among the object's rows) -> split


def _manifest(folder: Path) -> list[dict[str, str]]:
    path = folder / "manifest.csv"
    if not path.is_file():
        raise ValueError(f"{path} does not exist; is the shared datasets folder present?")
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def _grocery_split(row: dict[str, str], _: int) -> str | None:
    return {"catalog_iconic": "catalog", "query_train": "train", "query_val": "val"}.get(row["view_or_role"])


def _coil_split(row: dict[str, str], _: int) -> str | None:
    pose = int(row["view_or_role"].split(":")[1])
    if pose % 90 == 0:
        return "catalog"
    if pose % 15 == 0:
        return "val"
    if pose % 15 == 10:
        return "calib"
    return "train" if pose % 45 == 5 else None


def _eth80_split(row: dict[str, str], index: int) -> str | None:
    view = row["view_or_role"].split(":")[1]
    if view in ETH80_CATALOG_VIEWS:
        return "catalog"
    return ("train", "calib", "train", "val")[index % 4]


def split_per_item(rows: list[list[str]], seed: int) -> tuple[list[list[str]], list[list[str]]]:
    """(query_id, item_id, image) rows -> (calib, val): per item, a seeded half of its rows to calib.

    An item with one row keeps it in val, so every reported item can be answered.
    """
    by_item: dict[str, list[list[str]]] = {}
    for row in rows:
        by_item.setdefault(row[1], []).append(row)
    calib_ids = set()
    for item, group in by_item.items():
        chosen = random.Random(f"{seed}:{item}").sample(range(len(group)), len(group) // 2)
        calib_ids.update(group[i][0] for i in chosen)
    return [r for r in rows if r[0] in calib_ids], [r for r in rows if r[0] not in calib_ids]


def unknown_items(
    items: list[str], queried: dict[str, set[str]], share: float, seed: int = UNKNOWN_SEED
) -> dict[str, set[str]]:
    """Split ("calib", "val") -> the items left out of the catalog whose queries that split keeps.

    ``round(share * items)`` items, seeded; half go to calib, the rest to val, each drawn first
    from the items that have queries in that split (``queried``: split -> item ids).
    """
    catalog = sorted(set(items))
    if not 0.0 <= share < 1.0:
        raise ValueError(f"the unknown share must be in [0, 1), got {share}")
    count = round(share * len(catalog))
    if share > 0 and count == 0:
        raise ValueError(f"an unknown share of {share} leaves none of the {len(catalog)} items out")
    order = random.Random(f"{seed}:unknown").sample(catalog, len(catalog))
    chosen: dict[str, set[str]] = {}
    for part, wanted in (("calib", count // 2), ("val", count - count // 2)):
        free = [i for i in order if not any(i in c for c in chosen.values())]
        ranked = [i for i in free if i in queried.get(part, ())] + [
            i for i in free if i not in queried.get(part, ())
        ]
        chosen[part] = set(ranked[:wanted])
    if not chosen["calib"]:  # a single unknown item: calibration and the report both see it
        chosen["calib"] = set(chosen["val"])
    return chosen


def _leave_out(
    catalog: list[list[str]], queries: dict[str, list[list[str]]], share: float, seed: int
) -> dict[str, set[str]]:
    """Drop the unknown items' references and the query rows of theirs each split does not keep."""
    queried = {part: {row[1] for row in rows} for part, rows in queries.items()}
    unknown = unknown_items([row[0] for row in catalog], queried, share, seed)
    left_out = unknown["calib"] | unknown["val"]
    catalog[:] = [row for row in catalog if row[0] not in left_out]
    for part, rows in queries.items():
        kept = unknown.get(part, set())
        rows[:] = [row for row in rows if row[1] not in left_out or row[1] in kept]
    return unknown


def _item_text(folder: Path) -> dict[str, list[str]]:
    """item id -> [title, maker and volume, maker] from the data set's ``item_text.csv``
    (``manufacturer_volume`` is "MAKER , VOLUME")."""
    with open(folder / "item_text.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {
        r["object_id"]: [r["title"], r["manufacturer_volume"], r["manufacturer_volume"].split(",")[0].strip()]
        for r in rows
    }


def _write(out: Path, catalog: list[list[str]], queries: dict[str, list[list[str]]], share: float,
           seed: int, catalog_header: tuple[str, ...] = ("item_id", "image")) -> dict[str, int]:  # fmt: skip
    unknown = _leave_out(catalog, queries, share, seed) if share > 0 else {}
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "catalog.csv", list(catalog_header), catalog)
    for part, part_rows in queries.items():
        write_csv(out / f"queries_{part}.csv", ["query_id", "item_id", "image"], part_rows)
    counts = {"catalog": len(catalog), **{part: len({r[0] for r in rows}) for part, rows in queries.items()}}
    if unknown:
        rows = [[item, part] for part, items in unknown.items() for item in sorted(items)]
        write_csv(out / "unknown_items.csv", ["item_id", "split"], rows)
        for part, items in unknown.items():
            counts[f"{part}_unknown_queries"] = len({r[0] for r in queries[part] if r[1] in items})
    return counts


def _coil_multiview(folder: Path, out: Path, share: float, seed: int) -> dict[str, int]:
    """coil100 with 3-view queries (p, p+30, p+60 degrees); rows of a query share its query_id."""
    poses: dict[str, dict[int, str]] = {}
    for row in _manifest(folder):
        poses.setdefault(row["object_id"], {})[int(row["view_or_role"].split(":")[1])] = str(
            folder / row["path"]
        )
    catalog: list[list[str]] = []
    queries: dict[str, list[list[str]]] = {part: [] for part in QUERY_SPLITS}
    counts = dict.fromkeys(QUERY_SPLITS, 0)
    for obj, by_pose in poses.items():
        catalog += [[obj, by_pose[p]] for p in sorted(by_pose) if p % 90 == 0]
        starts = {
            "val": [s for s in range(0, 360, 15) if s % 90 in (15, 45)],
            "train": list(range(5, 360, 45)),
            "calib": list(range(10, 360, 45)),
        }
        for part, part_starts in starts.items():
            for start in part_starts:
                views = [(start + d) % 360 for d in (0, 30, 60)]
                if any(v % 90 == 0 or v not in by_pose for v in views):
                    continue
                qid = f"{part}-mv-{counts[part]:05d}"
                counts[part] += 1
                queries[part] += [[qid, obj, by_pose[v]] for v in views]
    return _write(out, catalog, queries, share, seed)


def write_protocol(
    name: str, datasets: Path, out: Path, unknown_share: float = 0.0, unknown_seed: int = UNKNOWN_SEED
) -> dict[str, int]:
    """Write ``catalog.csv`` and ``queries_{train,calib,val}.csv`` (and ``unknown_items.csv`` with an
    ``unknown_share``, the items ``unknown_seed`` draws); returns the catalog's row count and each
    split's query count."""
    if name == "coil100_mv":
        return _coil_multiview((datasets / "coil100").resolve(), out, unknown_share, unknown_seed)
    folders = {
        "grocery": "grocery_store",
        "grocery_packages": "grocery_store",
        "coil100": "coil100",
        "eth80": "eth80",
    }
    if name not in folders:
        raise ValueError(f"unknown protocol {name!r}; known: {sorted(folders)}")
    folder = (datasets / folders[name]).resolve()
    rows = _manifest(folder)
    split: Split = {"grocery_store": _grocery_split, "coil100": _coil_split, "eth80": _eth80_split}[
        folders[name]
    ]
    keep: set[str] | None = None
    if name == "grocery_packages":
        with open(folder / "objects.csv", newline="") as handle:
            keep = {r["object_id"] for r in csv.DictReader(handle) if r["group"] == "Packages"}

    catalog: list[list[str]] = []
    queries: dict[str, list[list[str]]] = {part: [] for part in QUERY_SPLITS}
    seen: dict[str, int] = {}
    for row in rows:
        obj = row["object_id"]
        if keep is not None and obj not in keep:
            continue
        index = seen[obj] = seen.get(obj, -1) + 1
        part = split(row, index)
        image = str(folder / row["path"])
        if part == "catalog":
            catalog.append([obj, image])
        elif part in queries:
            queries[part].append([f"{part}-{len(queries[part]):05d}", obj, image])
    header = ("item_id", "image")
    if folders[name] == "grocery_store":
        queries["calib"], queries["val"] = split_per_item(queries["val"], CALIBRATION_SEED)
        texts = _item_text(folder)
        catalog = [row + texts.get(row[0], ["", "", ""]) for row in catalog]
        header += (*TEXT_COLUMNS, BRAND_COLUMN)
    return _write(out, catalog, queries, unknown_share, unknown_seed, header)
