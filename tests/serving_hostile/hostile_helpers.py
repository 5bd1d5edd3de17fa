"""Helpers of the hostile-input tests: measuring a block's time and memory, building
images, and calling the in-process servers."""

from __future__ import annotations

import io
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from PIL import Image
from prometheus_client import REGISTRY

from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc

ALWAYS = pb.RERANK_POLICY_ALWAYS
MiB = 1 << 20


# -- measuring ------------------------------------------------------------------------------------


def _rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


@dataclass
class Cost:
    seconds: float = 0.0
    peak_growth: int = 0  # bytes of resident memory above the start, at the highest sample


@contextmanager
def measured(name: str) -> Iterator[Cost]:
    """Wall time and peak RSS growth (sampled every 5 ms) of the block; servers run in this process."""
    cost, start_rss, stop = Cost(), _rss(), threading.Event()

    def sample() -> None:
        while not stop.wait(0.005):
            cost.peak_growth = max(cost.peak_growth, _rss() - start_rss)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    start = time.monotonic()
    try:
        yield cost
    finally:
        cost.seconds = time.monotonic() - start
        stop.set()
        sampler.join()
        cost.peak_growth = max(cost.peak_growth, _rss() - start_rss)
        print(f"\n[hostile] {name}: {cost.seconds:.2f} s, +{cost.peak_growth / MiB:.0f} MiB")


def status_of(call) -> tuple[grpc.StatusCode, str]:
    try:
        call()
    except grpc.RpcError as exc:
        return exc.code(), exc.details() or ""
    return grpc.StatusCode.OK, ""


def serving(port: int) -> bool:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=2).status
    return status == health_pb2.HealthCheckResponse.SERVING


def grey_png(width: int, height: int) -> bytes:
    """A flat greyscale PNG: tiny on the wire, ``width * height`` pixels once decoded."""
    buffer = io.BytesIO()
    Image.new("L", (width, height), 128).save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def reload_counts(service: str) -> dict[str, float]:
    def value(result: str) -> float:
        labels = {"service": service, "result": result}
        return REGISTRY.get_sample_value("roboeye_catalog_reloads_total", labels) or 0.0

    return {result: value(result) for result in ("swapped", "refused", "unchanged")}


@dataclass
class Stack:
    reranker: object
    embed_gate: object
    started: list = field(default_factory=list)

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.embed_gate.port}"


def identify(stack: Stack, request: pb.IdentifyRequest, timeout: float = 10) -> pb.IdentifyResponse:
    with grpc.insecure_channel(stack.target) as channel:
        return pb_grpc.IdentifierStub(channel).Identify(request, timeout=timeout)


def reload(port: int, bundle: str = "", timeout: float = 30) -> pb.ReloadResponse:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        return pb_grpc.AdminStub(channel).Reload(pb.ReloadRequest(bundle=bundle), timeout=timeout)


def rerank(port: int, request: pb.RerankRequest, timeout: float = 10) -> pb.RerankResponse:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        return pb_grpc.RerankerStub(channel).Rerank(request, timeout=timeout)


def still_healthy(stack: Stack, query_views: list[bytes]) -> None:
    assert serving(stack.embed_gate.port) and serving(stack.reranker.port)
    answer = identify(stack, pb.IdentifyRequest(views=query_views[:1], rerank_policy=ALWAYS))
    assert answer.matches and not answer.degraded, answer.degraded_reason
