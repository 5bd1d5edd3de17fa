"""Where the per-Identify gRPC overhead goes, itemised side by side in one run.

Every variant serves ``roboeye.v1.Identifier`` on loopback with the same ~50 KB view, and each adds
one layer to the one before, so neighbouring rows differ by that layer alone:

- ``bare``: a servicer that returns a canned answer, no interceptors (gRPC and (de)serialisation);
- ``+ error mapping``: DomainErrorInterceptor;
- ``+ metrics``: the services' own stack (start_server: metrics, error mapping, health, reflection);
- ``+ servicer``: the real IdentifierServicer (deadline, cancel callback, lease, conversions, stage
  metrics) over an engine that answers at once with a real answer;
- ``+ batcher``: as before, the engine's embed call going through the service's MicroBatcher;
- ``+ channel options``: as before, the stub on a channel with the clients' options (retries of
  UNAVAILABLE, round robin, message limits) instead of a default channel;
- ``+ client conversions``: as before, through IdentifierClient (domain request and answer <-> proto);
- ``bare, servicer sleeps``: as "bare", the servicer sleeps as long as one embedding takes;
- ``+ engine sleeps`` / ``+ engine embeds the view``: as "+ client conversions", the engine first
  sleeps as long as one embedding takes, or embeds the view for real (each compared with that row);
- ``real service``: the real embed-gate, NEVER.

Every row's figure is the client's latency minus the server's own reported ``total_seconds`` (0 where
the servicer does no work), as the "grpc" table measures the real service.

A second table times the pieces in process, without a server: (de)serialisation, metrics, conversions
and one batcher hand-off.
"""

from __future__ import annotations

import time
import timeit
from collections.abc import Callable, Iterator
from concurrent import futures
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import grpc
import numpy as np
from PIL import Image

from bench.common import jpeg_of_size, ms
from indexer.evaluate import local_engine
from roboeye.answers import Identification, IdentifyRequest, RerankPolicy, StageTimings
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common import convert
from services.common.batching import BatchingConfig, MicroBatcher
from services.common.metrics import MetricsInterceptor
from services.common.server import client_options, start_server
from services.common.status import DomainErrorInterceptor
from services.embed_gate.client import IdentifierClient
from services.embed_gate.server import SERVICE, SERVICE_NAMES, EmbedGateConfig, IdentifierServicer, _observe

VIEW_BYTES = 50_000


class _Canned(pb_grpc.IdentifierServicer):
    """Answers ``response`` at once, or after sleeping ``sleep`` seconds (then reported as its total)."""

    def __init__(self, response: pb.IdentifyResponse, sleep: float = 0.0) -> None:
        self.response, self.sleep = response, sleep

    def Identify(self, request: pb.IdentifyRequest, context: grpc.ServicerContext) -> pb.IdentifyResponse:  # noqa: N802
        if not self.sleep:
            return self.response
        start = time.perf_counter()
        time.sleep(self.sleep)
        answer = pb.IdentifyResponse()
        answer.CopyFrom(self.response)
        answer.timings.total_seconds = time.perf_counter() - start
        return answer


class _InstantEngine:
    """IdentifyEngine's ``identify`` with the work replaced by a real answer recorded earlier (its
    timings zeroed), or by ``work``, whose duration it reports as the answer's ``total_seconds``."""

    def __init__(self, answer: Identification, use_embed: bool, work: Callable[[], object] | None) -> None:
        self.answer, self.use_embed, self.work = answer, use_embed, work

    def identify(
        self, request: IdentifyRequest, embed: Callable | None = None, cancelled=None
    ) -> Identification:
        start = time.perf_counter()
        if self.use_embed and embed is not None:
            embed([None] * len(request.views))
        if self.work is None:
            return self.answer
        self.work()
        return replace(self.answer, timings=StageTimings(total_seconds=time.perf_counter() - start))


@dataclass
class _Served:
    engine: _InstantEngine
    batcher: MicroBatcher


class _Holder:
    """BundleHolder's ``lease`` over one object (the servicer needs nothing else)."""

    def __init__(self, served: _Served) -> None:
        self.served = served

    @contextmanager
    def lease(self, version: str = "") -> Iterator[_Served]:
        yield self.served


def _server(servicer: pb_grpc.IdentifierServicer, interceptors: list | None) -> tuple[grpc.Server, int]:
    """``interceptors`` None: the services' own stack (start_server); a list: a plain server with those."""
    register = lambda s: pb_grpc.add_IdentifierServicer_to_server(servicer, s)  # noqa: E731
    if interceptors is None:
        running = start_server("127.0.0.1:0", register, SERVICE_NAMES)
        return running.server, running.port
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=16), interceptors=interceptors)
    register(server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    return server, port


def run(
    root: Path, image_path: Path, real_target: str, repeats: int, work_repeats: int
) -> tuple[dict, list[str]]:
    """Each row's per-call overhead: the client's latency minus the server's reported total (0 where
    the servicer does no work), medians over ``repeats`` interleaved rounds (``work_repeats`` for
    the rows with work)."""
    view = jpeg_of_size(np.asarray(Image.open(image_path).convert("RGB")), VIEW_BYTES)
    request = IdentifyRequest(views=[view], policy=RerankPolicy.NEVER)
    engine = local_engine(root)
    answer = replace(engine.identify(request), timings=StageTimings())
    images = engine.decode(request).images
    embed = engine.catalog.embedder.embed_queries_and_features
    embedded = embed([images])[0]
    embed_seconds = float(np.median([_seconds(lambda: embed([images])) for _ in range(5)]))
    canned = convert.to_proto_identification(answer)
    message = convert.to_proto_identify_request(request)
    config = EmbedGateConfig(root, "unused:0")
    batcher = MicroBatcher(SERVICE, "embed", lambda items: [embedded] * len(items), BatchingConfig(1, 0.0))

    def servicer(use_embed: bool, work: Callable[[], object] | None = None) -> IdentifierServicer:
        served = _Served(_InstantEngine(answer, use_embed, work), batcher)
        return IdentifierServicer(_Holder(served), config)  # type: ignore[arg-type]

    layers = [  # name, servicer, interceptors (None: start_server's), client
        ("bare", _Canned(canned), [], "stub"),
        ("+ error mapping", _Canned(canned), [DomainErrorInterceptor()], "stub"),
        ("+ metrics", _Canned(canned), None, "stub"),
        ("+ servicer", servicer(False), None, "stub"),
        ("+ batcher", servicer(True), None, "stub"),
        ("+ channel options", servicer(True), None, "options"),
        ("+ client conversions", servicer(True), None, "client"),
    ]
    sleep = f"sleeps {embed_seconds * 1000:.0f} ms"
    working = [  # as "bare" and as the last layer, with the engine's work
        (f"bare, servicer {sleep}", _Canned(canned, embed_seconds), [], "stub"),
        (f"+ engine {sleep}", servicer(True, lambda: time.sleep(embed_seconds)), None, "client"),
        ("+ engine embeds the view", servicer(True, lambda: embed([images])), None, "client"),
    ]  # fmt: skip
    servers, closables, calls = [], [], {}
    for name, handler, interceptors, kind in layers + working:
        server, port = _server(handler, interceptors)
        servers.append(server)
        calls[name] = _caller(f"127.0.0.1:{port}", kind, message, request, closables)
    calls["real service"] = _caller(real_target, "client", message, request, closables)
    light = [name for name, *_ in layers]
    samples: dict[str, list[float]] = {name: [] for name in calls}
    try:
        for call in calls.values():
            for _ in range(10):  # warm-up: connections, caches
                call()
        # The rows without work in rounds of their own: a call right after one that computed for tens
        # of milliseconds runs cold, which the work rows measure.
        heavy = [name for name in calls if name not in light]
        for group, rounds in ((light, repeats), (heavy, work_repeats)):
            for _ in range(rounds):
                for name in group:
                    start = time.perf_counter()
                    reported = calls[name]()
                    samples[name].append(time.perf_counter() - start - reported)
    finally:
        for closable in closables:
            closable.close()
        for server in servers:
            server.stop(0)
        batcher.close()
    results: dict[str, dict] = {"view_bytes": len(view), "repeats": repeats, "layers": {}}
    lines = [
        f"| layer ({len(view):,}-byte view) | overhead median ms | p25 | p75 | added ms |",
        "|---|---|---|---|---|",
    ]
    # each layer adds to the one before; a row with work adds to the same row without
    base_of = dict(zip(light[1:], light, strict=False)) | {
        working[0][0]: "bare",
        working[1][0]: light[-1],
        working[2][0]: light[-1],
        "real service": light[-1],
    }
    for name, s in samples.items():
        p25, median, p75 = (float(v) for v in np.percentile(s, [25, 50, 75]))
        results["layers"][name] = {"median_s": median, "p25_s": p25, "p75_s": p75}
        base = results["layers"].get(base_of.get(name, ""))
        added = "" if base is None else f"{ms(median - base['median_s'])} (vs {base_of[name]})"
        lines.append(f"| {name} | {ms(median)} | {ms(p25)} | {ms(p75)} | {added} |")
    results["overhead_s"] = results["layers"]["real service"]["median_s"]
    pieces = _pieces(message, canned, answer, request, embedded)
    results["pieces_s"] = pieces
    lines += ["", "| piece, in process | µs per call |", "|---|---|"]
    lines += [f"| {name} | {seconds * 1e6:.1f} |" for name, seconds in pieces.items()]
    return results, lines


def _seconds(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _caller(
    target: str, kind: str, message: pb.IdentifyRequest, request: IdentifyRequest, closables: list
) -> Callable[[], float]:
    """A call of ``target`` returning the server's reported total seconds: through a stub on a default
    channel ("stub"), on a channel with the clients' options ("options"), or IdentifierClient."""
    if kind == "client":
        client = IdentifierClient(target)
        closables.append(client)
        return lambda: client.identify(request).timings.total_seconds
    options = client_options(SERVICE_NAMES[0]) if kind == "options" else None
    channel = grpc.insecure_channel(target, options=options)
    closables.append(channel)
    identify = pb_grpc.IdentifierStub(channel).Identify
    return lambda: identify(message, timeout=10).timings.total_seconds


def _pieces(
    message: pb.IdentifyRequest,
    response: pb.IdentifyResponse,
    answer: Identification,
    request: IdentifyRequest,
    embedded: tuple,
) -> dict[str, float]:
    """Seconds per call of each piece the layers add, timed without a server."""
    wire, answer_wire = message.SerializeToString(), response.SerializeToString()
    interceptor = MetricsInterceptor()
    handler = grpc.unary_unary_rpc_method_handler(lambda r, c: response)

    class _Details(grpc.HandlerCallDetails):
        method = "/roboeye.v1.Identifier/Identify"
        invocation_metadata = ()

    class _Context:
        def code(self) -> None:
            return None

    details, context = _Details(), _Context()
    lookup = lambda _: handler  # noqa: E731
    wrapped = interceptor.intercept_service(lookup, details)
    answer_batch = lambda items: [embedded] * len(items)  # noqa: E731
    inline = MicroBatcher(SERVICE, "embed", answer_batch, BatchingConfig(1, 0.0))
    worker = MicroBatcher(SERVICE, "embed", answer_batch, BatchingConfig(2, 0.0))  # the hand-off path
    pieces = {
        "request: serialise (client)": lambda: message.SerializeToString(),
        "request: parse (server)": lambda: pb.IdentifyRequest.FromString(wire),
        "answer: serialise (server)": lambda: response.SerializeToString(),
        "answer: parse (client)": lambda: pb.IdentifyResponse.FromString(answer_wire),
        "metrics interceptor: wrap per call": lambda: interceptor.intercept_service(lookup, details),
        "metrics interceptor: count and time": lambda: wrapped.unary_unary(message, context),
        "stage metrics (_observe)": lambda: _observe(answer, RerankPolicy.NEVER),
        "convert: request from proto": lambda: convert.from_proto_identify_request(message, 2.0),
        "convert: answer to proto": lambda: convert.to_proto_identification(answer),
        "convert: request to proto (client)": lambda: convert.to_proto_identify_request(request),
        "convert: answer from proto (client)": lambda: convert.from_proto_identification(response),
        "batcher at batch 1: on the caller thread": lambda: inline.submit(None, time.monotonic() + 10),
        "batcher at batch 1: through a worker thread": lambda: worker.submit(None, time.monotonic() + 10),
    }
    try:
        out = {}
        for name, fn in pieces.items():
            number = 200
            out[name] = min(timeit.repeat(fn, number=number, repeat=5)) / number
    finally:
        inline.close()
        worker.close()
    return out
