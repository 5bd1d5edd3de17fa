"""Growing catalogs through the product path: index kinds at 10^5 and 10^6, incremental add, Ray build.

- ``index_kinds``: ``indexer.build.index_vectors`` builds each kind and measures its recall,
  its files are written as a bundle stores them and read back as a service reads them
  (``roboeye.index_spec.read_index``: an ivfpq index's exact copy stays on disk, read row by
  row), queries go through ``CatalogIndex``. Vectors are
  synthetic (``bench.search.synthetic_catalog``: 768-d, BEiT-3's dimension, clustered on a
  48-d latent space, queries are noisy views of catalog items): uniform random unit vectors
  would do for speed, but no index recalls their neighbours, so recall needs structure.
  Resident memory is measured in a fresh process that loads the index and answers the
  queries: anonymous (private) memory and file-backed pages mapped from the bundle.
- ``incremental``: ``indexer.incremental.add_items`` of 1% new references (real coil photos,
  embedded with the bundle's fitted embedder) to a 10^5-reference bundle vs a full rebuild.
  The 10^5 old references are synthetic vectors of the embedder's dimension, with one real
  photo's bytes and 16 of its keypoints each (add shares them by hard link and never reads them). A
  full rebuild of 10^5 photos takes hours here, so its time is the measured rate of
  ``build_bundle`` on real photos times 10^5, plus the measured index build at 10^5.
- ``ray_build``: ``build_bundle`` on the same real photos, single process vs local Ray.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import faiss
import numpy as np

from bench.common import Scale, interleaved, photo_rows, small_protocol
from bench.search import K, recall, synthetic_catalog
from indexer.build import IndexSettings, build_bundle, index_vectors, read_catalog, write_version
from indexer.incremental import add_items
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
from roboeye.bundle import Fit, read_manifest
from roboeye.catalog import CatalogIndex, load_embedder, load_index, write_reference_files
from roboeye.index_spec import (
    INDEX_FILE,
    INDEX_FILES,
    IndexSpec,
    apply_search_params,
    build_index,
    read_index,
    write_index,
)


def _status_mib() -> dict[str, float]:
    out = {}
    for line in open("/proc/self/status"):
        if line.startswith(("RssAnon", "RssFile")):
            key, value = line.split(":")
            out[key] = int(value.split()[0]) / 1024
    return out


def memory_probe(index_path: str, spec_json: str, queries_path: str) -> None:
    """Child process: load the index as a service does, answer the queries, print RSS growth (MiB)."""
    before = _status_mib()
    index = read_index(Path(index_path), IndexSpec.from_manifest(json.loads(spec_json)))
    queries = np.load(queries_path)
    for q in queries:
        index.search(q.reshape(1, -1), K)
    after = _status_mib()
    print(json.dumps({k: after[k] - before[k] for k in after}))


def _resident(index_path: Path, spec: IndexSpec, queries_path: Path) -> dict[str, float]:
    code = "import sys; from bench.catalogs import memory_probe; memory_probe(*sys.argv[1:])"
    args = [sys.executable, "-c", code, str(index_path), json.dumps(spec.as_manifest()), str(queries_path)]
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    out = subprocess.run(
        args, capture_output=True, text=True, check=True, cwd=Path(__file__).parents[1], env=env
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def index_kinds(n: int, workdir: Path, repeats: int) -> dict[str, dict]:
    vectors, queries = synthetic_catalog(n, 200)
    items = [f"item-{i}" for i in range(n)]
    np.save(workdir / "queries.npy", queries)
    results: dict[str, dict] = {}
    catalogs: dict[str, CatalogIndex] = {}
    for kind in ("exact", "ivfpq"):
        start = time.perf_counter()
        index, spec = index_vectors(vectors, IndexSettings(kind=kind, min_recall=0.0))
        build = time.perf_counter() - start
        folder = workdir / f"{kind}-{n}"
        folder.mkdir(exist_ok=True)
        files = write_index(index, folder)
        path = folder / INDEX_FILE
        del index
        catalogs[kind] = CatalogIndex(read_index(path, spec), items, spec)
        results[kind] = {
            "factory": spec.factory,
            "params": spec.params(),
            "build_s": build,  # train + add + the recall measurement the build records
            "train_add_s": spec.extra["build_seconds"],
            "build_recall_on_references": spec.extra["recall"]["value"] if kind != "exact" else 1.0,
            "file_mib": sum((folder / name).stat().st_size for name in files) / 2**20,
            "resident_mib": _resident(path, spec, workdir / "queries.npy"),
        }
    del vectors
    truth = np.stack([catalogs["exact"].search(q, K)[1] for q in queries])
    one, batch = queries[:1], queries[:32]
    timings = interleaved(
        {f"{k}@1": (lambda c=c: c.search(one[0], K)) for k, c in catalogs.items()}
        | {f"{k}@32": (lambda c=c: c.index.search(batch, K)) for k, c in catalogs.items()},
        repeats=repeats,
    )
    for kind, catalog in catalogs.items():
        found = np.stack([catalog.search(q, K)[1] for q in queries])
        r = results[kind]
        r["recall@16"] = recall(found, truth)
        r["qps_batch1"] = 1 / timings[f"{kind}@1"].median
        r["qps_batch32"] = len(batch) / timings[f"{kind}@32"].median
        r["resident_total_mib"] = r["resident_mib"]["RssAnon"] + r["resident_mib"]["RssFile"]
    exact, ivf = results["exact"], results["ivfpq"]
    results["ratios"] = {
        "qps_batch1": ivf["qps_batch1"] / exact["qps_batch1"],
        "qps_batch32": ivf["qps_batch32"] / exact["qps_batch32"],
        "anon_memory": ivf["resident_mib"]["RssAnon"] / exact["resident_mib"]["RssAnon"],
        "total_resident_memory": ivf["resident_total_mib"] / exact["resident_total_mib"],
    }
    return results


def _write_catalog(path: Path, rows: list[list[str]]) -> Path:
    with open(path, "w", newline="") as handle:
        csv.writer(handle).writerows([["item_id", "image"], *rows])
    return path


def incremental(workdir: Path, references: int, fit_photos: int, synthetic: bool = False) -> dict:
    """A 10^5-reference bundle (see the module docstring), then ``add_items`` of 1% new photos
    (``synthetic``: demo photos in place of coil's)."""
    rows = photo_rows(workdir, fit_photos + references // 100, synthetic=synthetic)
    sample_csv = _write_catalog(workdir / "fit.csv", rows[:fit_photos])
    start = time.perf_counter()
    seed = build_bundle(
        sample_csv, workdir / "seed", RootSiftVladEmbedder(), SiftRansacScorer(), progress=lambda _: None
    )
    rate = fit_photos / (time.perf_counter() - start)  # the whole build, fit included, per photo
    embedder = load_embedder(seed)
    vectors, _ = synthetic_catalog(references, 1)
    vectors = np.ascontiguousarray(vectors[:, : embedder.dim])
    faiss.normalize_L2(vectors)
    start = time.perf_counter()
    index, spec = index_vectors(vectors, IndexSettings(kind="exact"))
    index_seconds = time.perf_counter() - start
    photo = read_catalog(sample_csv)
    blob, features = photo.blobs[0], SiftRansacScorer().precompute_reference(photo.images[0])
    features = {key: value[:16] for key, value in features.items()}  # 16 keypoints: a lighter fixture
    root = workdir / "big"
    item_ids = [f"item-{i // 3}" for i in range(references)]
    counts = {"reference_count": references, "item_count": len(set(item_ids))}
    content = replace(seed.content, **counts, index=spec.as_manifest(), fit=Fit(**counts))

    def write_files(staging: Path) -> None:
        for name in seed.files:
            if name not in INDEX_FILES | {"references.json"} and not name.startswith("reference_"):
                (staging / name).write_bytes((seed.directory / name).read_bytes())
        write_reference_files(staging, item_ids, [f"r{i}" for i in range(references)], [blob] * references,
                              [features] * references)  # fmt: skip

    write_version(root, index, content, write_files)
    del index
    new_csv = _write_catalog(workdir / "new.csv", rows[fit_photos:])
    change = add_items(root, new_csv, progress=lambda _: None)
    # equal answers: the added index vs one built from scratch over the same vectors
    after = read_manifest(root)
    added = load_index(after, item_ids + read_catalog(new_csv, decode=False).item_ids)
    scratch = build_index(IndexSpec("exact"), added.vectors())
    queries = vectors[np.random.default_rng(5).choice(references, 100, replace=False)] + 0.01
    same = bool(np.array_equal(added.index.search(queries, K)[1], scratch.search(queries, K)[1]))
    unchanged = bool(np.array_equal(added.vectors(np.arange(references)), vectors))
    rebuild = references / rate + index_seconds
    return {
        "references": references,
        "added": change.added_references,
        "add_seconds": change.seconds,
        "build_rate_images_per_s": rate,
        "index_build_seconds_at_1e5": index_seconds,
        "full_rebuild_seconds_estimated": rebuild,
        "speedup": rebuild / change.seconds,
        "answers_equal_scratch_index": same,
        "unchanged_vectors_identical": unchanged,
        "rebuild_advised": change.advice,
    }


def ray_build(workdir: Path, items: int, synthetic: bool = False) -> dict:
    from indexer.ray_build import RaySettings, ray_embed_step

    paths = small_protocol("coil100", workdir / "ray", items=items, queries_per_item=1, synthetic=synthetic)
    count = len(paths["catalog"].read_text().splitlines()) - 1
    out: dict = {"images": count}
    built = {}
    for name, extra in (
        ("single", {}),
        ("ray_2_actors", {"embed_step": ray_embed_step(RaySettings(actors=2)), "engine": "ray (local)"}),
    ):
        start = time.perf_counter()
        built[name] = build_bundle(
            paths["catalog"], workdir / f"ray-{name}", RootSiftVladEmbedder(), SiftRansacScorer(),
            progress=lambda _: None, **extra,
        )  # fmt: skip
        seconds = time.perf_counter() - start
        out[name] = {"seconds": seconds, "images_per_s": count / seconds}
    out["ray_over_single"] = out["ray_2_actors"]["images_per_s"] / out["single"]["images_per_s"]
    a, b = (read_manifest(m.directory) for m in built.values())
    out["features_identical"] = a.files["reference_features.npz"] == b.files["reference_features.npz"]
    va = load_index(a, [""] * a.content.reference_count).vectors()
    vb = load_index(b, [""] * b.content.reference_count).vectors()
    out["max_vector_difference"] = float(np.abs(va - vb).max())
    return out


def run(scale: Scale, workdir: Path) -> tuple[dict, list[str]]:
    results: dict = {}
    lines = [
        "Index kinds (synthetic 768-d clustered vectors; product path):",
        "",
        "| refs | index | recall@16 | q/s b=1 | q/s b=32 | RSS anon MiB | RSS file MiB | build s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n in scale.pick([100_000, 1_000_000], [20_000], [1_000]):
        res = index_kinds(n, workdir, repeats=scale.pick(10, 5, 1))
        results[f"index_{n}"] = res
        for kind in ("exact", "ivfpq"):
            r = res[kind]
            lines.append(
                f"| {n:,} | {kind} {r['factory']} | {r['recall@16']:.4f} | {r['qps_batch1']:.0f} | "
                f"{r['qps_batch32']:.0f} | {r['resident_mib']['RssAnon']:.0f} | "
                f"{r['resident_mib']['RssFile']:.0f} | {r['build_s']:.1f} |"
            )
        q = res["ratios"]
        lines.append(
            f"| {n:,} | ivfpq / exact | | {q['qps_batch1']:.1f}x | {q['qps_batch32']:.1f}x | "
            f"{q['anon_memory']:.3f}x | (total {q['total_resident_memory']:.3f}x) | |"
        )
        for kind in ("exact", "ivfpq"):
            shutil.rmtree(workdir / f"{kind}-{n}")
    inc = incremental(workdir, scale.pick(100_000, 10_000, 500), scale.pick(200, 40, 6), scale.synthetic)
    results["incremental"] = inc
    lines += [
        "",
        f"Incremental add of {inc['added']} references to {inc['references']:,}: {inc['add_seconds']:.1f} s; "
        f"full rebuild {inc['full_rebuild_seconds_estimated']:.0f} s (estimated: measured "
        f"{inc['build_rate_images_per_s']:.2f} images/s x {inc['references']:,} + index "
        f"{inc['index_build_seconds_at_1e5']:.1f} s): {inc['speedup']:.0f}x; answers equal a scratch index: "
        f"{inc['answers_equal_scratch_index']}; unchanged vectors identical: "
        f"{inc['unchanged_vectors_identical']}",
    ]
    try:
        import ray  # noqa: F401
    except ImportError:
        lines.append("\nRay build: skipped (ray not installed: pip install 'roboeye[ray]')")
        return results, lines
    rb = ray_build(workdir, scale.pick(50, 10, 3), scale.synthetic)
    results["ray_build"] = rb
    lines += [
        "",
        "| build of real photos | images | seconds | images/s |",
        "|---|---|---|---|",
        f"| single process | {rb['images']} | {rb['single']['seconds']:.1f} | "
        f"{rb['single']['images_per_s']:.2f} |",
        f"| Ray, 2 actors (local) | {rb['images']} | {rb['ray_2_actors']['seconds']:.1f} | "
        f"{rb['ray_2_actors']['images_per_s']:.2f} |",
        f"\nRay / single: {rb['ray_over_single']:.2f}x; features identical: {rb['features_identical']}; "
        f"max vector difference {rb['max_vector_difference']:.2e}",
    ]
    return results, lines


def ivfpq_sweep(n: int, workdir: Path, repeats: int = 10) -> dict:
    """Recall@16 and q/s at batch 1 of one built ivfpq index under other nprobe / k_factor settings
    (query-time parameters, as ``--index-option`` records them), next to exact search."""
    vectors, queries = synthetic_catalog(n, 200)
    index, spec = index_vectors(vectors, IndexSettings(kind="ivfpq", min_recall=0.0))
    exact = faiss.IndexFlatIP(vectors.shape[1])
    exact.add(vectors)
    _, truth = exact.search(queries, K)
    out: dict = {"build_seconds": spec.extra["build_seconds"], "factory": spec.factory}
    variants = {"exact": lambda: exact.search(queries[:1], K)}
    for nprobe in (32, 64, 128):
        for k_factor in (16, 32):
            setting = IndexSpec(**{**spec.params(), "kind": "ivfpq", "nprobe": nprobe, "k_factor": k_factor})
            apply_search_params(setting, index)
            name = f"nprobe={nprobe},k_factor={k_factor}"
            out[name] = {"recall@16": recall(index.search(queries, K)[1], truth)}
            variants[name] = lambda s=setting: (apply_search_params(s, index), index.search(queries[:1], K))
    timings = interleaved(variants, repeats=repeats)
    for name, t in timings.items():
        out.setdefault(name, {})["qps_batch1"] = 1 / t.median
    for name in out:
        if isinstance(out[name], dict) and name != "exact":
            out[name]["speedup_batch1"] = out[name]["qps_batch1"] / out["exact"]["qps_batch1"]
    return out


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory(prefix="roboeye-sweep-") as tmp:
        print(json.dumps(ivfpq_sweep(int(sys.argv[1]), Path(tmp)), indent=1))
