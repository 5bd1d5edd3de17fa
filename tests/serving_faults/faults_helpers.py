"""Helpers of the fault tests: timed Identify calls, load runs and their one-line report, health."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc

ALWAYS = pb.RERANK_POLICY_ALWAYS


@dataclass
class Outcome:
    started: float
    seconds: float
    code: grpc.StatusCode
    response: pb.IdentifyResponse | None


def identify_once(stub: pb_grpc.IdentifierStub, request: pb.IdentifyRequest, timeout: float) -> Outcome:
    start = time.monotonic()
    try:
        response = stub.Identify(request, timeout=timeout)
        return Outcome(start, time.monotonic() - start, grpc.StatusCode.OK, response)
    except grpc.RpcError as exc:
        return Outcome(start, time.monotonic() - start, exc.code(), None)


def load_run(
    target: str,
    request: pb.IdentifyRequest,
    count: int,
    concurrency: int,
    timeout: float = 5.0,
    pause: float = 0.0,
) -> list[Outcome]:
    """``count`` calls from ``concurrency`` threads, in start order."""
    with grpc.insecure_channel(target) as channel:
        stub = pb_grpc.IdentifierStub(channel)

        def call(_: int) -> Outcome:
            time.sleep(pause)
            return identify_once(stub, request, timeout)

        with ThreadPoolExecutor(concurrency) as pool:
            outcomes = list(pool.map(call, range(count)))
    return sorted(outcomes, key=lambda o: o.started)


def report(name: str, outcomes: list[Outcome]) -> None:
    """One line of figures per fault run (shown with pytest -s; quoted in the closing notes)."""
    ok = [o.seconds for o in outcomes if o.code == grpc.StatusCode.OK]
    codes = sorted({o.code.name for o in outcomes})
    p50, p99 = (np.percentile(ok, 50) * 1000, np.percentile(ok, 99) * 1000) if ok else (float("nan"),) * 2
    print(
        f"\n[{name}] tried {len(outcomes)}, OK {len(ok)}, codes {codes}, p50 {p50:.0f} ms, p99 {p99:.0f} ms"
    )


def health(target: str, service: str = "") -> int:
    with grpc.insecure_channel(target) as channel:
        return (
            health_pb2_grpc.HealthStub(channel)
            .Check(health_pb2.HealthCheckRequest(service=service), timeout=2)
            .status
        )
