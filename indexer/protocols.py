"""``roboeye protocol``: write catalog and query CSVs for the development data sets in ../shared/datasets.

The CSVs point at the images in place (absolute paths); nothing is copied.
Protocols (see ../shared/datasets/README.md):

- grocery: catalog = the 81 iconic images; train = query_train; val = query_val.
- grocery_packages: the same restricted to the 31 packaged SKUs (catalog and queries).
- coil100: catalog = poses 0/90/180/270; val = the other multiples of 15 degrees;
  train = poses 5, 50, 95, ... (every 45 degrees from 5).
- eth80: catalog = views 000-000, 090-000, 090-090, 090-180, 090-270; the other 36
  views alternate between train and val.
- coil100_mv: the coil100 catalog; each query is three views 30 degrees apart
  (p, p+30, p+60), none of them a catalog pose: val starts at 15 and 45 (+ multiples
  of 90), train starts at 5 + multiples of 45.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path

from indexer.csv_files import write_csv

ETH80_CATALOG_VIEWS = {"000-000", "090-000", "090-090", "090-180", "090-270"}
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
    return "train" if pose % 45 == 5 else None


def _eth80_split(row: dict[str, str], index: int) -> str | None:
    view = row["view_or_role"].split(":")[1]
    if view in ETH80_CATALOG_VIEWS:
        return "catalog"
    return "train" if index % 2 == 0 else "val"


def _coil_multiview(folder: Path, out: Path) -> dict[str, int]:
    """coil100 with 3-view queries (p, p+30, p+60 degrees); rows of a query share its query_id."""
    poses: dict[str, dict[int, str]] = {}
    for row in _manifest(folder):
        poses.setdefault(row["object_id"], {})[int(row["view_or_role"].split(":")[1])] = str(
            folder / row["path"]
        )
    catalog, queries = [], {"train": [], "val": []}
    counts = {"train": 0, "val": 0}
    for obj, by_pose in poses.items():
        catalog += [[obj, by_pose[p]] for p in sorted(by_pose) if p % 90 == 0]
        starts = {
            "val": [s for s in range(0, 360, 15) if s % 90 in (15, 45)],
            "train": list(range(5, 360, 45)),
        }
        for part, part_starts in starts.items():
            for start in part_starts:
                views = [(start + d) % 360 for d in (0, 30, 60)]
                if any(v % 90 == 0 or v not in by_pose for v in views):
                    continue
                qid = f"{part}-mv-{counts[part]:05d}"
                counts[part] += 1
                queries[part] += [[qid, obj, by_pose[v]] for v in views]
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "catalog.csv", ["item_id", "image"], catalog)
    for part, part_rows in queries.items():
        write_csv(out / f"queries_{part}.csv", ["query_id", "item_id", "image"], part_rows)
    return {"catalog": len(catalog), **counts}


def write_protocol(name: str, datasets: Path, out: Path) -> dict[str, int]:
    """Write ``catalog.csv``, ``queries_train.csv`` and ``queries_val.csv``; returns the row counts."""
    if name == "coil100_mv":
        return _coil_multiview((datasets / "coil100").resolve(), out)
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

    catalog, queries = [], {"train": [], "val": []}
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
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "catalog.csv", ["item_id", "image"], catalog)
    for part, part_rows in queries.items():
        write_csv(out / f"queries_{part}.csv", ["query_id", "item_id", "image"], part_rows)
    return {"catalog": len(catalog), "train": len(queries["train"]), "val": len(queries["val"])}
