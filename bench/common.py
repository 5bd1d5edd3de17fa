"""Shared benchmark plumbing: pinned threads, interleaved timing with warm-up, medians and spreads."""

from __future__ import annotations

import csv
import io
import os
import platform
import random
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeVar

import cv2
import faiss
import numpy as np
import torch
from PIL import Image

from indexer.build import build_bundle
from indexer.csv_files import read_queries_csv, write_csv
from indexer.demo import DemoConfig, generate_demo
from indexer.gate_train import train_and_publish
from indexer.protocols import write_protocol
from roboeye.backends import TextReader, reader_class
from roboeye.errors import CheckpointError
from roboeye.gate import GateTrainingConfig
from roboeye_cli.options import DEFAULT_TEXT_READER, default_backends

THREADS = int(os.environ.get("ROBOEYE_BENCH_THREADS", "2"))
T = TypeVar("T")


DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
BENCH_DATASETS = ("coil100", "eth80", "grocery_store")  # what the real-photo benchmarks read


class Skipped(Exception):
    """A benchmark that cannot run here (an optional package or a dataset is missing); its message
    says why."""


@dataclass(frozen=True)
class Scale:
    """How big a run is: ``full`` (``make bench``), ``quick`` (``make bench QUICK=1``) or ``tiny``, the
    smoke run of every benchmark that ``make test`` holds (tests/test_bench_smoke.py): the smallest sizes,
    on a synthetic demo catalog in place of the real photos. Tiny figures only show that a benchmark
    still runs and reports; they measure nothing."""

    name: Literal["full", "quick", "tiny"] = "full"

    @property
    def synthetic(self) -> bool:
        """Whether photos come from the demo generator instead of ../shared/datasets."""
        return self.name == "tiny"

    def pick(self, full: T, quick: T, tiny: T) -> T:
        """The value for this scale."""
        return {"full": full, "quick": quick, "tiny": tiny}[self.name]


def pin_threads(threads: int = THREADS) -> dict[str, int]:
    """Pin every library's thread pool, so variants compare like for like; returns what was set."""
    torch.set_num_threads(threads)
    faiss.omp_set_num_threads(threads)
    cv2.setNumThreads(threads)
    return {
        "torch": torch.get_num_threads(),
        "faiss": faiss.omp_get_max_threads(),
        "opencv": cv2.getNumThreads(),
    }


def machine() -> dict[str, object]:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "faiss": faiss.__version__,
        "opencv": cv2.__version__,
        "threads": pin_threads(),
    }


@dataclass
class Timing:
    median: float
    p25: float
    p75: float
    samples: list[float]

    @property
    def spread(self) -> float:
        return self.p75 - self.p25

    def as_dict(self) -> dict[str, float]:
        return {"median_s": self.median, "p25_s": self.p25, "p75_s": self.p75, "n": len(self.samples)}


def _timing(samples: list[float]) -> Timing:
    q = statistics.quantiles(samples, n=4) if len(samples) > 1 else [samples[0]] * 3
    return Timing(statistics.median(samples), q[0], q[2], samples)


def interleaved(
    variants: dict[str, Callable[[], object]], repeats: int, warmup: int = 1
) -> dict[str, Timing]:
    """Run each variant ``warmup`` times, then ``repeats`` rounds of every variant in turn."""
    for fn in variants.values():
        for _ in range(warmup):
            fn()
    samples: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            start = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - start)
    return {name: _timing(s) for name, s in samples.items()}


def jpeg_of_size(image: np.ndarray, target_bytes: int) -> bytes:
    """Re-encode ``image``, scaled up with sensor-like noise, until its JPEG reaches ``target_bytes``."""
    rng = np.random.default_rng(0)
    data = b""
    for side in (96, 128, 160, 200, 256, 320, 400, 512, 640, 800, 1024, 1280, 1600, 2000, 2400):
        scaled = np.asarray(Image.fromarray(image).resize((side, side), Image.Resampling.BICUBIC), np.float32)
        noisy = np.clip(scaled + rng.normal(0, 12, scaled.shape), 0, 255).astype(np.uint8)
        buffer = io.BytesIO()
        Image.fromarray(noisy).save(buffer, "JPEG", quality=92)
        data = buffer.getvalue()
        if len(data) >= target_bytes:
            break
    return data


def ms(seconds: float) -> str:
    return f"{seconds * 1000:.2f}"


def shared_datasets() -> Path:
    """DATASETS, where the real photos are; Skipped where one of the datasets the benchmarks read is not."""
    missing = [name for name in BENCH_DATASETS if not (DATASETS / name / "manifest.csv").is_file()]
    if missing:
        raise Skipped(f"no {', '.join(missing)} photos (manifest.csv) in {DATASETS}")
    return DATASETS


def small_protocol(
    name: str, out: Path, items: int, queries_per_item: int, seed: int = 0, synthetic: bool = False
) -> dict[str, Path]:
    """A seeded subset of a development protocol: ``items`` catalog items, their references, some
    queries; ``synthetic``: demo items in place of protocol ``name``'s photos (``synthetic_protocol``)."""
    if synthetic:
        return synthetic_protocol(out, items, queries_per_item, seed)
    full = out / "full"
    write_protocol(name, shared_datasets(), full)
    catalog = list(csv.DictReader(open(full / "catalog.csv", newline="")))
    rng = random.Random(seed)
    chosen = set(rng.sample(sorted({r["item_id"] for r in catalog}), items))
    paths = {"catalog": out / "catalog.csv"}
    write_csv(
        paths["catalog"],
        ["item_id", "image"],
        [[r["item_id"], r["image"]] for r in catalog if r["item_id"] in chosen],
    )
    for split in ("train", "calib", "val"):
        rows = [
            r
            for r in csv.DictReader(open(full / f"queries_{split}.csv", newline=""))
            if r["item_id"] in chosen
        ]
        by_item: dict[str, list[dict[str, str]]] = {}
        for r in rows:
            by_item.setdefault(r["item_id"], []).append(r)
        picked = [
            r
            for item in sorted(by_item)
            for r in rng.sample(by_item[item], min(queries_per_item, len(by_item[item])))
        ]
        paths[split] = out / f"queries_{split}.csv"
        write_csv(
            paths[split],
            ["query_id", "item_id", "image"],
            [[r["query_id"], r["item_id"], r["image"]] for r in picked],
        )
    return paths


def synthetic_protocol(out: Path, items: int, queries_per_item: int, seed: int = 0) -> dict[str, Path]:
    """``small_protocol``'s files over ``items`` seeded demo items of two reference views each: the demo's
    training queries, and its test queries split per item into calibration and val halves; generated
    once per ``out``."""
    if not (out / "queries_test.csv").is_file():  # the demo writes it last
        generate_demo(out, DemoConfig(items, 2, queries_per_item, 2 * queries_per_item, size=256, seed=seed))
    test = read_queries_csv(out / "queries_test.csv")
    halves: dict[str, list] = {"calib": [], "val": []}
    for n, query in enumerate(test):  # the demo writes each item's test queries in a row
        halves["calib" if n % (2 * queries_per_item) < queries_per_item else "val"].append(query)
    for split, queries in halves.items():
        write_csv(
            out / f"queries_{split}.csv",
            ["query_id", "item_id", "image"],
            [[q.query_id, q.item_id, q.images[0].relative_to(out).as_posix()] for q in queries],
        )
    splits = {split: out / f"queries_{split}.csv" for split in ("train", "calib", "val")}
    return {"catalog": out / "catalog.csv", **splits}


def photo_rows(
    workdir: Path, count: int, skip: int = 0, step: int = 1, synthetic: bool = False
) -> list[list[str]]:
    """``count`` catalog rows (item id, absolute image path) of every ``step``-th photo after the first
    ``skip``: coil100's in its manifest's order, or (``synthetic``) demo items' reference views."""
    wanted = skip + count * step
    if synthetic:
        folder = workdir / f"synthetic-photos-{wanted}"
        catalog = synthetic_protocol(folder, (wanted + 1) // 2, 1)["catalog"]
        rows = [[r["item_id"], str(folder / r["image"])] for r in csv.DictReader(open(catalog, newline=""))]
    else:
        folder = shared_datasets() / "coil100"
        manifest = list(csv.DictReader(open(folder / "manifest.csv", newline="")))
        rows = [[f"coil-{r['object_id']}", str(folder / r["path"])] for r in manifest]
    return rows[skip:wanted:step]


def default_text_reader() -> TextReader | None:
    """The reader of ``index build --text-reader auto`` (its default): the default reader where its
    package, an optional install, is there; else None (no words are read)."""
    try:
        return reader_class(DEFAULT_TEXT_READER).from_options({})
    except CheckpointError:
        return None


def built_bundle(
    workdir: Path,
    name: str = "coil100",
    items: int = 30,
    queries_per_item: int = 2,
    max_queries: int | None = None,
    synthetic: bool = False,
) -> tuple[Path, dict[str, Path]]:
    """A published root over a small real-photo protocol (``synthetic``: demo items, whatever ``name``)
    on the default backends, its references' words read as ``index build`` reads them by default
    (``default_text_reader``), calibrated on its calibration queries (the README's recipe: catalog-only
    whitening, ``gate train`` on queries_calib, on a seeded sample of ``max_queries`` of them when
    given); built once per workdir."""
    folder = workdir / f"{'synthetic' if synthetic else name}-{items}"
    root = folder / "root"
    paths = small_protocol(name, folder, items, queries_per_item, synthetic=synthetic)
    if not (root / "CURRENT").exists():
        build_bundle(
            paths["catalog"],
            root,
            *default_backends(),
            progress=lambda _: None,
            reader=default_text_reader(),
        )
        train_and_publish(
            root,
            read_queries_csv(paths["calib"]),
            GateTrainingConfig(),
            max_queries=max_queries,
            progress=lambda _: None,
        )
    return root, paths
