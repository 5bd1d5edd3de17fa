"""Paths to ../shared and small protocols built from its real photos, for tests that need them."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DATASETS = SHARED / "datasets"


def require(path: Path) -> Path:
    """``path`` under ../shared, or skip the test saying what is missing."""
    if not path.exists():
        pytest.skip(f"shared data not found: {path} (needs the shared/ folder beside the checkout)")
    return path


def require_datasets() -> Path:
    if not (DATASETS / "coil100" / "manifest.csv").is_file():
        pytest.skip(f"real photos not found: {DATASETS} is absent (the shared folder beside the repo)")
    return DATASETS


def coil_subset(out: Path, objects: int = 8) -> tuple[Path, Path, Path]:
    """A small coil100 protocol: catalog poses 0/90/180/270, train poses 45/135, test poses 30/210/300."""
    datasets = require_datasets()
    with open(datasets / "coil100" / "manifest.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    chosen = sorted({r["object_id"] for r in rows})[:objects]
    catalog, train, test = (
        [["item_id", "image"]],
        [["query_id", "item_id", "image"]],
        [["query_id", "item_id", "image"]],
    )
    for r in rows:
        if r["object_id"] not in chosen:
            continue
        pose = int(r["view_or_role"].split(":")[1])
        image = str(datasets / "coil100" / r["path"])
        if pose % 90 == 0:
            catalog.append([r["object_id"], image])
        elif pose in (45, 135):
            train.append([f"train-{r['object_id']}-{pose}", r["object_id"], image])
        elif pose in (30, 210, 300):
            test.append([f"test-{r['object_id']}-{pose}", r["object_id"], image])
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, table in (("catalog.csv", catalog), ("train.csv", train), ("test.csv", test)):
        with open(out / name, "w", newline="") as handle:
            csv.writer(handle).writerows(table)
        paths.append(out / name)
    return paths[0], paths[1], paths[2]
