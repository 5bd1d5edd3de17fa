"""Prometheus metrics of both services (base units, ``_total`` counters, histograms) and their interceptor.

Metrics are module-level so several servers in one process (tests) share one
registry; the ``service`` label tells them apart.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import grpc
from prometheus_client import Counter, Gauge, Histogram, start_http_server

from roboeye.confidence import CONFIDENCE_BUCKETS, TOP_SCORE_2D_BUCKETS

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)

GRPC_STARTED = Counter(
    "grpc_server_started_total", "RPCs started on the server.", ["grpc_service", "grpc_method"]
)
GRPC_HANDLED = Counter(
    "grpc_server_handled_total",
    "RPCs completed on the server, by status code.",
    ["grpc_service", "grpc_method", "grpc_code"],
)
GRPC_SECONDS = Histogram(
    "grpc_server_handling_seconds",
    "Time to handle an RPC, by method.",
    ["grpc_service", "grpc_method"],
    buckets=LATENCY_BUCKETS,
)
STAGE_SECONDS = Histogram(
    "roboeye_stage_seconds", "Time spent per pipeline stage.", ["service", "stage"], buckets=LATENCY_BUCKETS
)
RERANK_REFERENCES = Histogram(
    "roboeye_rerank_references",
    "Pool references stage two verified per answer it scored (the pool margin leaves the far ones out).",
    buckets=(1, 2, 4, 8, 16, 32, 64, 128),
)
GATE_DECISIONS = Counter(
    "roboeye_gate_decisions_total", "Re-rank decisions, by policy and outcome.", ["policy", "decision"]
)
DEGRADED = Counter("roboeye_degraded_answers_total", "Answers that fell back to the 2D ranking.", ["reason"])
VERDICTS = Counter(
    "roboeye_verdicts_total",
    "Identify answers by verdict (identified, ambiguous, not_in_catalog; unspecified: no calibrator).",
    ["verdict"],
)
AMBIGUOUS = Counter(
    "roboeye_ambiguous_answers_total",
    "AMBIGUOUS answers by why: label (sure of the look, not of the words), candidates (one of the listed "
    "items), unsure.",
    ["ambiguity"],
)
TOP_SCORE_2D = Histogram(
    "roboeye_answer_top_score_2d",
    "The Identify answers' top 2D score (stage one's best item); calibration's is in the manifest.",
    buckets=TOP_SCORE_2D_BUCKETS,
)
CONFIDENCE = Histogram(
    "roboeye_answer_confidence",
    "The calibrated answers' confidence (P(the top item is the true one)).",
    buckets=CONFIDENCE_BUCKETS,
)
CALIBRATION_IDENTIFIED_SHARE = Gauge(
    "roboeye_calibration_identified_share",
    "The share of the calibration answers that were IDENTIFIED (out of fold), of the served catalog.",
    ["service"],
)
CALIBRATION_TARGET_PRECISION = Gauge(
    "roboeye_calibration_target_precision",
    "The precision of IDENTIFIED answers the served catalog was calibrated for (--target-precision).",
    ["service"],
)
FEEDBACK_RECORDS = Counter(
    "roboeye_feedback_records_total",
    "Exception-station feedback recorded, by the answer's verdict and whether its top item was the true one "
    "(outcome right|wrong; an item the catalog lacked is wrong).",
    ["verdict", "outcome"],
)
BATCH_SIZE = Histogram(
    "roboeye_batch_size",
    "Requests per micro-batch.",
    ["service", "batcher"],
    buckets=(1, 2, 4, 8, 16, 32, 64),
)
QUEUE_DEPTH = Gauge("roboeye_queue_depth", "Requests waiting in a micro-batch queue.", ["service", "batcher"])
REJECTED = Counter("roboeye_rejected_calls_total", "Calls refused before any work.", ["service", "reason"])
CATALOG_INFO = Gauge(
    "roboeye_catalog_info",
    "The catalog being served (value 1).",
    ["service", "version", "embedder", "scorer"],
)
CATALOG_ITEMS = Gauge("roboeye_catalog_items", "Items in the served catalog.", ["service"])
CATALOG_CREATED = Gauge(
    "roboeye_catalog_created_timestamp_seconds", "Creation time of the served catalog.", ["service"]
)
RELOADS = Counter(
    "roboeye_catalog_reloads_total", "Catalog reload attempts, by result.", ["service", "result"]
)


_catalog_labels: dict[str, tuple[str, str, str, str]] = {}


def set_catalog(service: str, version: str, embedder: str, scorer: str, items: int, created: float) -> None:
    """Publish the served catalog, replacing the previous version's info series."""
    if service in _catalog_labels:
        CATALOG_INFO.remove(*_catalog_labels[service])
    _catalog_labels[service] = (service, version, embedder, scorer)
    CATALOG_INFO.labels(*_catalog_labels[service]).set(1)
    CATALOG_ITEMS.labels(service).set(items)
    CATALOG_CREATED.labels(service).set(created)


def set_calibration(service: str, identified_share: float | None, target_precision: float | None) -> None:
    """Publish the served catalog's calibration IDENTIFIED share and target precision; NaN without a
    calibrator (no comparison with NaN holds, so the drift and precision alerts stay silent)."""
    share = math.nan if identified_share is None else identified_share
    CALIBRATION_IDENTIFIED_SHARE.labels(service).set(share)
    target = math.nan if target_precision is None else target_precision
    CALIBRATION_TARGET_PRECISION.labels(service).set(target)


def serve_metrics(port: int, host: str = "127.0.0.1") -> int:
    """Start the /metrics HTTP endpoint; returns the bound port (port 0 picks a free one)."""
    server, _ = start_http_server(port, addr=host)
    return server.server_port


class _MethodSeries:
    """One method's label children, looked up once: the per-call cost is then an increment and an observe."""

    def __init__(self, full_method: str) -> None:
        _, self.service, self.method = full_method.split("/")
        self.started = GRPC_STARTED.labels(self.service, self.method)
        self.seconds = GRPC_SECONDS.labels(self.service, self.method)
        self._handled: dict[grpc.StatusCode, Any] = {}

    def handled(self, code: grpc.StatusCode) -> Any:
        child = self._handled.get(code)
        if child is None:
            child = self._handled.setdefault(code, GRPC_HANDLED.labels(self.service, self.method, code.name))
        return child


class MetricsInterceptor(grpc.ServerInterceptor):
    """Counts and times every unary RPC by method and final status code."""

    def __init__(self) -> None:
        self._series: dict[str, _MethodSeries] = {}  # by full method name: only registered methods get here

    def intercept_service(self, continuation: Callable, handler_call_details: grpc.HandlerCallDetails) -> Any:
        handler = continuation(handler_call_details)
        if handler is None or handler.unary_unary is None:
            return handler
        full_method = handler_call_details.method
        series = self._series.get(full_method)
        if series is None:
            series = self._series.setdefault(full_method, _MethodSeries(full_method))
        behaviour = handler.unary_unary

        def observed(request: Any, context: grpc.ServicerContext) -> Any:
            series.started.inc()
            start = time.perf_counter()
            code = grpc.StatusCode.UNKNOWN
            try:
                response = behaviour(request, context)
                code = context.code() or grpc.StatusCode.OK
                return response
            except Exception:
                code = context.code() or grpc.StatusCode.UNKNOWN
                raise
            finally:
                series.handled(code).inc()
                series.seconds.observe(time.perf_counter() - start)

        return grpc.unary_unary_rpc_method_handler(
            observed,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )
