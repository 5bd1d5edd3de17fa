"""Pipeline cost per policy, shared SIFT features, gRPC overhead, micro-batching and torch threads per
call, on real photos.

Catalogs are built and calibrated by the README's recipe (catalog-only whitening, ``gate train`` on
the calibration photos) and queried with their val photos; see PIPELINES. Packages serves every
benchmark here; eth80 runs the gated pipeline a second time, on a protocol with more photos.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import numpy as np
import torch
from PIL import Image

from bench.common import Scale, built_bundle, interleaved, jpeg_of_size, ms
from bench.grpc_overhead import run as itemised_overhead
from indexer.csv_files import read_queries_csv, seeded_sample
from indexer.evaluate import local_engine
from roboeye.answers import IdentifyRequest, RerankPolicy
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from roboeye_cli.serve import TORCH_THREADS as SERVE_TORCH_THREADS
from services.common.batching import BatchingConfig
from services.common.convert import to_proto_view_features
from services.common.server import client_options
from services.embed_gate.client import IdentifierClient
from services.embed_gate.server import EmbedGateConfig
from services.embed_gate.server import create_server as create_embed_gate
from services.geometric_rerank.server import RerankConfig
from services.geometric_rerank.server import create_server as create_reranker

POLICIES = (RerankPolicy.NEVER, RerankPolicy.ALWAYS, RerankPolicy.AUTO)

# benchmark -> protocol, items, queries per item and split, calibration and val queries at most.
# grocery Packages is the README's gated benchmark, but its 43 calibration photos teach no gate (the
# margin rule stands in) and at 57 val queries 0.01 of Recall@1 is less than one query. eth80's
# calibration photos teach a learned gate (>= 20 queries whose top answer re-ranking changes), and
# 300 val queries make 0.01 three queries; both were chosen on the calibration photos alone.
PIPELINES = {
    "pipeline": ("grocery_packages", 31, 10, None),
    "pipeline_eth80": ("eth80", 80, 20, 300),
}
BENCHMARKS = (*PIPELINES, "shared_features", "grpc", "grpc_overhead", "batching", "torch_threads")
STAGES = ("decode", "embed", "search", "gate", "rerank")
TORCH_THREAD_COUNTS = (1, 2)  # what ``roboeye serve --torch-threads`` chooses between on 2 cores


class Stack:
    """Both services in this process on free loopback ports."""

    def __init__(self, root: Path, batching: BatchingConfig | None = None) -> None:
        options: dict = {"max_concurrent_rpcs": 256}
        if batching:
            options["batching"] = batching
        self.reranker = create_reranker(RerankConfig(root, **options))
        self.embed_gate = create_embed_gate(
            EmbedGateConfig(root, f"127.0.0.1:{self.reranker.port}", **options)
        )
        self.target = f"127.0.0.1:{self.embed_gate.port}"
        self.reranker_target = f"127.0.0.1:{self.reranker.port}"

    def close(self) -> None:
        self.embed_gate.stop(0)
        self.reranker.stop(0)


def pipeline(root: Path, queries: list, stack: Stack) -> tuple[dict, list[str]]:
    """Seconds per query for NEVER, ALWAYS and AUTO, in process and through gRPC, policies interleaved;
    the share of queries that stage two re-ranked (fire) and whose words it read (words)."""
    engine = local_engine(root)
    client = IdentifierClient(stack.target)
    results: dict[str, dict] = {}
    for where, identify in (("in_process", engine.identify), ("grpc", client.identify)):
        seconds = {p: [] for p in POLICIES}
        hits = {p: 0 for p in POLICIES}
        fired = {p: 0 for p in POLICIES}
        read = {p: 0 for p in POLICIES}
        stages = {p: dict.fromkeys(STAGES, 0.0) for p in POLICIES}
        identify(IdentifyRequest(views=[queries[0].images[0].read_bytes()]))  # warm-up
        for query in queries:
            views = [p.read_bytes() for p in query.images]
            for policy in POLICIES:
                start = time.perf_counter()
                answer = identify(IdentifyRequest(views=views, policy=policy))
                seconds[policy].append(time.perf_counter() - start)
                hits[policy] += answer.matches[0].item_id == query.item_id
                fired[policy] += answer.reranked
                read[policy] += any(match.text_score is not None for match in answer.matches)
                for stage in STAGES:
                    stages[policy][stage] += getattr(answer.timings, f"{stage}_seconds") / len(queries)
        mean = {p: float(np.mean(seconds[p])) for p in POLICIES}
        results[where] = {
            p.value: {
                "seconds_per_query": mean[p],
                "median_s": float(np.median(seconds[p])),
                "p95_s": float(np.percentile(seconds[p], 95)),
                "recall@1": hits[p] / len(queries),
                "fire_rate": fired[p] / len(queries),
                "words_read_rate": read[p] / len(queries),
                "stage_seconds": stages[p],
            }
            for p in POLICIES
        }
        results[where]["auto_over_never"] = mean[RerankPolicy.AUTO] / mean[RerankPolicy.NEVER]
        results[where]["always_over_never"] = mean[RerankPolicy.ALWAYS] / mean[RerankPolicy.NEVER]
        results[where]["fire_rate"] = fired[RerankPolicy.AUTO] / len(queries)
    client.close()
    results = {key: results["grpc"][key] for key in ("auto_over_never", "always_over_never", "fire_rate")} | {
        "queries": len(queries),
        **results,
    }
    catalog, gate = engine.catalog, engine.catalog.manifest.content.gate
    results["bundle"] = {
        "pool_size": catalog.pool_size,
        "fusion": catalog.fusion.describe(),
        "pool_margin": catalog.pool_margin,
        "gate": gate.kind if gate else None,
        "reads_words": catalog.reads_words,
    }
    lines = [
        f"{len(queries)} val queries; the calibrated bundle: K={catalog.pool_size}, "
        f"{catalog.fusion.describe()}, pool margin {catalog.pool_margin}, gate {results['bundle']['gate']}, "
        f"{'reads words' if catalog.reads_words else 'reads no words'}",
        "",
        "| where | policy | s/query | p95 s | R@1 | fire | words "
        "| decode | embed | search | gate | rerank (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for where in ("in_process", "grpc"):
        for p in POLICIES:
            r = results[where][p.value]
            st = r["stage_seconds"]
            stage_ms = " | ".join(ms(st[s]) for s in STAGES)
            lines.append(
                f"| {where} | {p.value} | {r['seconds_per_query']:.4f} | {r['p95_s']:.4f} | "
                f"{r['recall@1']:.3f} | {r['fire_rate']:.2f} | {r['words_read_rate']:.2f} | {stage_ms} |"
            )
        lines.append(
            f"| {where} | ratios | AUTO/NEVER {results[where]['auto_over_never']:.2f}, "
            f"ALWAYS/NEVER {results[where]['always_over_never']:.2f} | | | | | | | | | |"
        )
    return results, lines


def shared_features(root: Path, queries: list, stack: Stack, pool: int = 16) -> tuple[dict, list[str]]:
    """One Rerank call of ``pool`` pairs with the views only, and with stage one's SIFT features beside
    them (the re-ranker then neither decodes nor detects), interleaved per query."""
    catalog = local_engine(root).catalog
    seconds: dict[str, list[float]] = {"views only": [], "views + features": []}
    with grpc.insecure_channel(stack.reranker_target, options=client_options("roboeye.v1.Reranker")) as ch:
        rerank = pb_grpc.RerankerStub(ch).Rerank
        for query in queries:
            views = [p.read_bytes() for p in query.images]
            images = [np.asarray(Image.open(p).convert("RGB")) for p in query.images]
            embedding, features = catalog.embedder.embed_queries_and_features([images])[0]
            ids = catalog.stage_one(embedding, pool).ref_ids.tolist()
            plain = pb.RerankRequest(catalog_version=catalog.version, views=views, reference_ids=ids)
            with_features = pb.RerankRequest(
                catalog_version=catalog.version, views=views, reference_ids=ids,
                view_features=to_proto_view_features(features),
            )  # fmt: skip
            for name, request in (("views only", plain), ("views + features", with_features)):
                start = time.perf_counter()
                rerank(request, timeout=60)
                seconds[name].append(time.perf_counter() - start)
    median = {name: float(np.median(s[1:])) for name, s in seconds.items()}  # the first was a warm-up
    results = {name.replace(" ", "_"): {"median_s": m} for name, m in median.items()}
    results["features_over_views"] = median["views + features"] / median["views only"]
    lines = [
        f"| Rerank call, {pool} pairs | median ms |",
        "|---|---|",
        *(f"| {name} | {ms(m)} |" for name, m in median.items()),
        f"| ratio | {results['features_over_views']:.2f} |",
    ]
    return results, lines


VIEW_BYTES = (20_000, 50_000, 200_000, 2_000_000)


def grpc_overhead(
    root: Path, queries: list, stack: Stack, repeats: int, view_bytes: tuple[int, ...] = VIEW_BYTES
) -> tuple[dict, list[str]]:
    """The same NEVER Identify in process and through the service: 1 and 3 views, 20 KB to 2 MB views.

    The overhead is measured per call as the client's latency minus the server's own
    total time for that call (transport, serialisation, interceptors), which the
    embedding's run-to-run noise does not blur; the difference of medians is shown too.
    """
    engine = local_engine(root)
    client = IdentifierClient(stack.target)
    image = np.asarray(Image.open(queries[0].images[0]).convert("RGB"))
    results = {}
    lines = [
        "| views | view bytes | in-process ms | gRPC ms | overhead ms (per call) |",
        "|---|---|---|---|---|",
    ]
    for target in view_bytes:
        data = jpeg_of_size(image, target)
        for count in (1, 3):
            request = IdentifyRequest(views=[data] * count, policy=RerankPolicy.NEVER)
            per_call: list[float] = []

            def through_grpc(r: IdentifyRequest = request, out: list[float] = per_call) -> None:
                start = time.perf_counter()
                answer = client.identify(r)
                out.append(time.perf_counter() - start - answer.timings.total_seconds)

            t = interleaved(
                {"in_process": lambda r=request: engine.identify(r), "grpc": through_grpc}, repeats=repeats
            )
            overhead = float(np.median(per_call[1:]))  # the first call was the warm-up
            key = f"{count}x{len(data) // 1000}KB"
            results[key] = {
                "view_bytes": len(data),
                "in_process": t["in_process"].as_dict(),
                "grpc": t["grpc"].as_dict(),
                "overhead_s": overhead,
                "difference_of_medians_s": t["grpc"].median - t["in_process"].median,
            }
            lines.append(
                f"| {count} | {len(data):,} | {ms(t['in_process'].median)} | {ms(t['grpc'].median)} | "
                f"{ms(overhead)} |"
            )
    client.close()
    return results, lines


def _load(call, concurrency: int, count: int) -> tuple[float, float, int]:
    """Answered calls/s, p99 latency (s) and refused calls, for ``count`` calls on ``concurrency`` threads."""

    def timed(_: int) -> float | None:
        start = time.perf_counter()
        try:
            call()
        except grpc.RpcError:
            return None  # refused (RESOURCE_EXHAUSTED) or failed: counted, not timed
        return time.perf_counter() - start

    start = time.perf_counter()
    with ThreadPoolExecutor(concurrency) as pool:
        latencies = list(pool.map(timed, range(count)))
    elapsed = time.perf_counter() - start
    answered = [s for s in latencies if s is not None]
    p99 = float(np.percentile(answered, 99)) if answered else float("nan")
    return len(answered) / elapsed, p99, len(latencies) - len(answered)


def batching(root: Path, queries: list, scale: Scale) -> tuple[dict, list[str]]:
    """Throughput and p99 at concurrency 1..64, with micro-batching (8, 2 ms) and without (batch 1).

    The two settings alternate over rounds (on, off, on, off, ...) so that drift in the machine's load
    falls on both; each row is the median over rounds, with the rounds' range beside it.
    """
    rounds = scale.pick(3, 1, 1)
    levels = scale.pick((1, 4, 16, 64), (1, 4, 16), (1, 4))
    views = [queries[0].images[0].read_bytes()]
    settings = {"on": BatchingConfig(8, 0.002, 256), "off": BatchingConfig(1, 0.0, 256)}
    measured: dict[str, list[tuple[float, float, int]]] = {}
    for _ in range(rounds):
        for label, config in settings.items():
            for key, figures in _batching_round(root, views, config, levels, scale).items():
                measured.setdefault(f"{key[0]}/{label}/c{key[1]}", []).append(figures)
    results: dict[str, dict] = {}
    lines = [
        f"| service | batching | concurrency | calls/s (median of {rounds}) | range | p99 ms | refused |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, runs in sorted(measured.items(), key=lambda kv: kv[0].split("/")[0]):
        rates = [qps for qps, _, _ in runs]
        p99 = float(np.median([p for _, p, _ in runs]))
        refused = sum(r for _, _, r in runs)
        results[key] = {
            "calls_per_s": float(np.median(rates)),
            "calls_per_s_rounds": rates,
            "p99_s": p99,
            "refused": refused,
        }
        service, label, level = key.split("/")
        lines.append(
            f"| {service} | {label} | {level[1:]} | {np.median(rates):.1f} | "
            f"{min(rates):.1f}-{max(rates):.1f} | {p99 * 1000:.0f} | {refused} |"
        )
    for service in ("embed_gate", "geometric_rerank"):
        gains = [
            results[f"{service}/on/c{c}"]["calls_per_s"] / results[f"{service}/off/c{c}"]["calls_per_s"]
            for c in levels
        ]
        results[f"{service}/on_over_off"] = dict(zip([f"c{c}" for c in levels], gains, strict=True))
        lines.append(
            f"| {service} | on/off | | "
            + ", ".join(f"c{c} {g:.2f}x" for c, g in zip(levels, gains, strict=True))
            + " | | | |"
        )
    return results, lines


def _batching_round(
    root: Path, views: list[bytes], config: BatchingConfig, levels: tuple[int, ...], scale: Scale
) -> dict[tuple[str, int], tuple[float, float, int]]:
    """(service, concurrency) -> (calls/s, p99 s, refused) for one stack under ``config``."""
    stack = Stack(root, config)
    out: dict[tuple[str, int], tuple[float, float, int]] = {}
    try:
        with (
            grpc.insecure_channel(stack.target, options=client_options("roboeye.v1.Identifier")) as channel,
            grpc.insecure_channel(
                stack.reranker_target, options=client_options("roboeye.v1.Reranker")
            ) as rchan,
        ):
            identify = pb_grpc.IdentifierStub(channel).Identify
            rerank = pb_grpc.RerankerStub(rchan).Rerank
            id_request = pb.IdentifyRequest(views=views, rerank_policy=pb.RERANK_POLICY_NEVER)
            version = local_engine(root).catalog.version
            rr_request = pb.RerankRequest(catalog_version=version, views=views, reference_ids=list(range(4)))
            calls = {
                "embed_gate": lambda f=identify, r=id_request: f(r, timeout=60),
                "geometric_rerank": lambda f=rerank, r=rr_request: f(r, timeout=60),
            }
            for service, call in calls.items():
                call()
                for concurrency in levels:
                    count = scale.pick(max(24, 3 * concurrency), max(8, 2 * concurrency), 2 * concurrency)
                    out[(service, concurrency)] = _load(call, concurrency, count)
    finally:
        stack.close()
    return out


def torch_threads(root: Path, queries: list, scale: Scale) -> tuple[dict, list[str]]:
    """The embed stage inside embed-gate (NEVER, two calls side by side) with torch on each of
    TORCH_THREAD_COUNTS intra-op threads per call. The counts alternate over rounds, so that drift in
    the machine's load falls on each; each row is the median over rounds of the rounds' medians."""
    rounds, calls = scale.pick((3, 20), (1, 8), (1, 2))
    request = IdentifyRequest(views=[queries[0].images[0].read_bytes()], policy=RerankPolicy.NEVER)
    medians: dict[int, list[float]] = {threads: [] for threads in TORCH_THREAD_COUNTS}
    for _ in range(rounds):
        for threads in TORCH_THREAD_COUNTS:
            torch.set_num_threads(threads)  # before the stack: its worker threads follow the main thread
            stack = Stack(root)
            client = IdentifierClient(stack.target)
            try:
                client.identify(request)  # warm-up
                with ThreadPoolExecutor(2) as pool:
                    answers = list(pool.map(client.identify, [request] * calls))
            finally:
                client.close()
                stack.close()
            medians[threads].append(float(np.median([a.timings.embed_seconds for a in answers])))
    results = {
        f"threads_{threads}": {"embed_median_s": float(np.median(runs)), "embed_median_s_rounds": runs}
        for threads, runs in medians.items()
    }
    lines = [
        f"| torch threads per call | embed ms (median of {rounds}) | range |",
        "|---|---|---|",
        *(
            f"| {threads} | {ms(float(np.median(runs)))} | {ms(min(runs))}-{ms(max(runs))} |"
            for threads, runs in medians.items()
        ),
    ]
    return results, lines


def _stacked(root: Path, benchmarks: dict[str, Callable[[Stack], tuple[dict, list[str]]]]) -> dict:
    stack = Stack(root)
    try:
        return {name: bench(stack) for name, bench in benchmarks.items()}
    finally:
        stack.close()


def run(scale: Scale, workdir: Path, wanted: set[str]) -> dict[str, tuple[dict, list[str]]]:
    """The ``wanted`` ones of PIPELINES, shared_features, grpc, grpc_overhead, batching and torch_threads,
    with torch on ``roboeye serve``'s threads per call (the services run in this process; in-process rows
    alike) but in torch_threads, which sets its own."""
    threads = torch.get_num_threads()
    torch.set_num_threads(SERVE_TORCH_THREADS)
    try:
        return _run(scale, workdir, wanted)
    finally:
        torch.set_num_threads(threads)


def _run(scale: Scale, workdir: Path, wanted: set[str]) -> dict[str, tuple[dict, list[str]]]:
    out: dict[str, tuple[dict, list[str]]] = {}
    for name in [n for n in PIPELINES if n in wanted and n != "pipeline"]:
        root, paths = _pipeline_bundle(workdir, name, scale)
        queries = seeded_sample(read_queries_csv(paths["val"]), scale.pick(PIPELINES[name][3], 12, 4), seed=0)
        out |= _stacked(root, {name: lambda stack, r=root, q=queries: pipeline(r, q, stack)})
    if not wanted & set(BENCHMARKS) - {"pipeline_eth80"}:
        return out
    root, paths = _pipeline_bundle(workdir, "pipeline", scale)
    queries = read_queries_csv(paths["val"])[: scale.pick(None, 12, 4)]
    benchmarks = {
        "pipeline": lambda stack: pipeline(root, queries, stack),
        "shared_features": lambda stack: shared_features(root, queries[: scale.pick(30, 6, 3)], stack),
        "grpc": lambda stack: grpc_overhead(
            root, queries, stack, scale.pick(20, 5, 1), scale.pick(VIEW_BYTES, VIEW_BYTES, VIEW_BYTES[:1])
        ),
        "grpc_overhead": lambda stack: itemised_overhead(
            root, queries[0].images[0], stack.target, scale.pick(400, 100, 3), scale.pick(100, 25, 2)
        ),
    }
    out |= _stacked(root, {name: bench for name, bench in benchmarks.items() if name in wanted})
    if "batching" in wanted:
        out["batching"] = batching(root, queries, scale)
    if "torch_threads" in wanted:
        out["torch_threads"] = torch_threads(root, queries, scale)
    return out


# items, queries per item and split: the one root a tiny run builds for every pipeline (and the rerank
# benchmark: 32 references)
TINY_PIPELINE = (16, 1)


def _pipeline_bundle(workdir: Path, name: str, scale: Scale) -> tuple[Path, dict[str, Path]]:
    """PIPELINES[name]'s calibrated root; at the tiny scale one synthetic root serves them all."""
    if scale.synthetic:
        return built_bundle(workdir, name, *TINY_PIPELINE, synthetic=True)
    return built_bundle(workdir, *PIPELINES[name])
