"""Catalog search at scale: exact inner product vs HNSW vs IVF-PQ with short-list re-ranking.

Synthetic 768-d catalogs with the structure real embeddings have: a low
intrinsic dimension (a 48-d latent space mapped linearly into 768-d), items in
clusters (product families), and near-duplicate references per item. Queries
are new noisy views of catalog items. The same indexes are checked on real
RootSIFT-VLAD descriptors of coil100 photos.
"""

from __future__ import annotations

import time
from pathlib import Path

import faiss
import numpy as np

from bench.common import Scale, interleaved, ms, photo_rows
from roboeye.catalog import CatalogIndex, build_flat_index

DIM = 768
K = 16


def synthetic_catalog(n: int, queries: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 768) references and (queries, 768) query vectors, unit length, float32."""
    rng = np.random.default_rng(seed)
    latent, families = 48, max(n // 200, 10)
    mixing = rng.normal(size=(latent, DIM)).astype(np.float32) / np.sqrt(latent)
    centres = rng.normal(size=(families, latent)).astype(np.float32)
    items = n // 3
    item_latent = centres[rng.integers(families, size=items)] + 0.6 * rng.normal(size=(items, latent)).astype(
        np.float32
    )
    owner = rng.integers(items, size=n)  # about 3 near-duplicate references per item
    refs = item_latent[owner] + 0.15 * rng.normal(size=(n, latent)).astype(np.float32)
    base = refs @ mixing + 0.05 * rng.normal(size=(n, DIM)).astype(np.float32)
    picked = owner[rng.integers(n, size=queries)]
    q = (item_latent[picked] + 0.25 * rng.normal(size=(queries, latent)).astype(np.float32)) @ mixing
    q += 0.05 * rng.normal(size=(queries, DIM)).astype(np.float32)
    base, q = np.ascontiguousarray(base, np.float32), np.ascontiguousarray(q, np.float32)
    faiss.normalize_L2(base)
    faiss.normalize_L2(q)
    return base, q


class ShortListIndex:
    """IVF-PQ codes in RAM; the short list is re-scored exactly from float16 vectors mapped from disk."""

    def __init__(
        self, vectors: np.ndarray, folder: Path, nlist: int, m: int, shortlist: int, nprobe: int
    ) -> None:
        quantizer = faiss.IndexFlatIP(vectors.shape[1])
        train = vectors[
            np.random.default_rng(1).choice(len(vectors), min(len(vectors), 30 * nlist), replace=False)
        ]
        bits = min(8, int(np.log2(len(train))))  # 8 but in a tiny run: 8-bit codes need 256 to train
        self.index = faiss.IndexIVFPQ(quantizer, vectors.shape[1], nlist, m, bits, faiss.METRIC_INNER_PRODUCT)
        self.index.train(train)
        self.index.add(vectors)
        self.index.nprobe = nprobe
        self.shortlist = shortlist
        path = folder / f"vectors-{len(vectors)}.f16"
        vectors.astype(np.float16).tofile(path)
        self.disk = np.memmap(path, dtype=np.float16, mode="r", shape=vectors.shape)

    def ram_bytes_per_vector(self) -> float:
        codes = self.index.code_size + 8  # PQ code + stored id
        return codes + self.index.nlist * self.index.d * 4 / self.index.ntotal

    def search(self, q: np.ndarray, k: int) -> np.ndarray:
        _, candidates = self.index.search(q, self.shortlist)
        out = np.empty((len(q), k), np.int64)
        for row, cand in enumerate(candidates):
            cand = cand[cand >= 0]
            exact = self.disk[np.sort(cand)].astype(np.float32) @ q[row]
            out[row] = np.sort(cand)[np.argsort(-exact)[:k]]
        return out


def recall(found: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean([len(set(f) & set(t)) / len(t) for f, t in zip(found, truth, strict=True)]))


def compare(
    vectors: np.ndarray, queries: np.ndarray, folder: Path, repeats: int, hnsw: bool
) -> dict[str, dict]:
    n = len(vectors)
    out: dict[str, dict] = {}
    exact = faiss.IndexFlatIP(vectors.shape[1])
    exact.add(vectors)
    _, truth = exact.search(queries, K)
    indexes: dict[str, object] = {"exact": exact}
    build: dict[str, float] = {"exact": 0.0}
    memory: dict[str, float] = {"exact": vectors.shape[1] * 4}
    start = time.perf_counter()
    nlist = int(4 * np.sqrt(n))
    d = vectors.shape[1]
    m = max(x for x in range(1, d // 4 + 1) if d % x == 0)  # sub-vectors of about 4 dimensions
    shortlist = ShortListIndex(vectors, folder, nlist=nlist, m=m, shortlist=256, nprobe=32)
    build["ivfpq_rerank"] = time.perf_counter() - start
    indexes["ivfpq_rerank"] = shortlist
    memory["ivfpq_rerank"] = shortlist.ram_bytes_per_vector()
    if hnsw:
        start = time.perf_counter()
        graph = faiss.IndexHNSWFlat(vectors.shape[1], 32, faiss.METRIC_INNER_PRODUCT)
        graph.hnsw.efConstruction = 64
        graph.add(vectors)
        graph.hnsw.efSearch = 128
        build["hnsw"] = time.perf_counter() - start
        indexes["hnsw"] = graph
        memory["hnsw"] = vectors.shape[1] * 4 + 2 * 32 * 4  # vectors + about 2M links of 4 bytes
    for name, index in indexes.items():
        found = index.search(queries, K) if isinstance(index, ShortListIndex) else index.search(queries, K)[1]
        out[name] = {
            "recall@16": recall(found, truth),
            "build_s": build[name],
            "bytes_per_vector": memory[name],
        }
    one, batch = queries[:1], queries[:32]
    timings = interleaved(
        {f"{name}@1": (lambda i=index: i.search(one, K)) for name, index in indexes.items()}
        | {f"{name}@32": (lambda i=index: i.search(batch, K)) for name, index in indexes.items()},
        repeats=repeats,
    )
    for name in indexes:
        out[name]["qps_batch1"] = 1 / timings[f"{name}@1"].median
        out[name]["qps_batch32"] = len(batch) / timings[f"{name}@32"].median  # fewer than 32 in a small run
        out[name]["latency_batch1_ms"] = timings[f"{name}@1"].median * 1000
    for name in indexes:
        out[name]["speedup_batch1_over_exact"] = out[name]["qps_batch1"] / out["exact"]["qps_batch1"]
        out[name]["memory_over_exact"] = out[name]["bytes_per_vector"] / out["exact"]["bytes_per_vector"]
    return out


def real_descriptors(workdir: Path, count: int, synthetic: bool = False) -> np.ndarray:
    """RootSIFT-VLAD descriptors of ``count`` coil100 photos (``synthetic``: demo photos), with a codebook
    fitted on them."""
    from roboeye.backends import RootSiftVladEmbedder
    from roboeye.images import ImageLimits, decode_image

    rows = photo_rows(workdir, count, step=1 if synthetic else 3, synthetic=synthetic)
    images = [decode_image(Path(path).read_bytes(), ImageLimits()) for _, path in rows]
    embedder = RootSiftVladEmbedder()
    embedder.fit(images[: min(400, len(images))])
    return embedder.embed(images)


def container_search(vectors: np.ndarray, queries: np.ndarray, repeats: int) -> dict[str, dict]:
    """Global search vs search restricted by FAISS's id selector to containers of 10..1000 items."""
    items = [f"item-{i}" for i in range(len(vectors))]
    index = CatalogIndex(build_flat_index(vectors), items)
    rng = np.random.default_rng(0)
    variants = {"global": lambda: index.search(queries[0], K)}
    for size in (10, 100, 1000):
        container = [items[i] for i in rng.choice(len(items), size, replace=False)]
        variants[f"container_{size}"] = lambda c=container: index.search(queries[0], K, c)
    timings = interleaved(variants, repeats=repeats)
    return {
        name: {"latency_ms": t.median * 1000, "spread_ms": t.spread * 1000} for name, t in timings.items()
    }


def _row(catalog: str, name: str, r: dict) -> str:
    return (
        f"| {catalog} | {name} | {r['recall@16']:.3f} | {r['qps_batch1']:.0f} | {r['qps_batch32']:.0f} | "
        f"{r['bytes_per_vector']:.0f} | {r['build_s']:.1f} | {r['speedup_batch1_over_exact']:.1f} | "
        f"{r['memory_over_exact']:.3f} |"
    )


def run(scale: Scale, workdir: Path) -> tuple[dict, list[str]]:
    sizes = scale.pick([100_000, 1_000_000], [50_000], [2_000])
    results: dict[str, dict] = {}
    lines = [
        "| catalog | index | recall@16 | qps b=1 | qps b=32 | B/vector | build s | speed-up b=1 | memory |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n in sizes:
        vectors, queries = synthetic_catalog(n, 200)
        res = compare(vectors, queries, workdir, repeats=scale.pick(10, 5, 1), hnsw=n <= 100_000)
        results[f"synthetic_{n}"] = res
        lines += [_row(f"synthetic {n:,}", name, r) for name, r in res.items()]
        del vectors
    if len(sizes) > 1:
        exact = [results[f"synthetic_{n}"]["exact"]["latency_batch1_ms"] for n in sizes]
        ivf = [results[f"synthetic_{n}"]["ivfpq_rerank"]["latency_batch1_ms"] for n in sizes]
        results["estimate_10m"] = {
            "exact_latency_batch1_ms": exact[-1] * 10,  # linear scan
            "ivfpq_rerank_latency_batch1_ms": ivf[-1] * np.sqrt(10),  # nprobe fixed, lists grow with sqrt(n)
            "exact_ram_gb": 1e7 * DIM * 4 / 1e9,
            "ivfpq_ram_gb": 1e7 * results[f"synthetic_{sizes[-1]}"]["ivfpq_rerank"]["bytes_per_vector"] / 1e9,
        }
        lines.append(f"\n10^7 estimated from the trend: {results['estimate_10m']}")
    descriptors = real_descriptors(workdir, scale.pick(1500, 300, 20), scale.synthetic)
    held_out = np.random.default_rng(2).permutation(len(descriptors))
    real, real_q = descriptors[held_out[len(held_out) // 10 :]], descriptors[held_out[: len(held_out) // 10]]
    real_res = compare(real, real_q, workdir, repeats=3, hnsw=True)
    results["real_coil100_vlad"] = real_res
    photos = "demo" if scale.synthetic else "real coil100"
    lines += [_row(f"{photos} VLAD {len(real)}", name, r) for name, r in real_res.items()]
    container_refs = scale.pick(100_000, 100_000, 3_000)
    vectors, queries = synthetic_catalog(container_refs, 10)
    results["container"] = container_search(vectors, queries, repeats=scale.pick(30, 10, 1))
    lines.append(f"\n| container search ({container_refs:,} refs) | latency ms |\n|---|---|")
    lines += [f"| {name} | {ms(r['latency_ms'] / 1000)} |" for name, r in results["container"].items()]
    return results, lines
