"""Starting the services as separate processes, for tests, the demo and benchmarks."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

SERVING_LINE = re.compile(r"serving .* on (\S+):(\d+)")


class ServiceProcess:
    """A service started as ``roboeye serve ...`` in its own process, port 0, port read from its output."""

    def __init__(self, name: str, args: Sequence[str]) -> None:
        self.name = name
        self.process = subprocess.Popen(
            [sys.executable, "-m", "roboeye_cli", "serve", *args, "--port", "0"],
            stdout=subprocess.PIPE,
            text=True,
        )
        self.target = self._read_target()

    def _read_target(self) -> str:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            match = SERVING_LINE.search(line)
            if match:
                return f"{match.group(1)}:{match.group(2)}"
        raise RuntimeError(f"{self.name} exited with code {self.process.wait()} before serving")

    def wait_serving(self, timeout: float = 60.0) -> None:
        with grpc.insecure_channel(self.target) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                try:
                    status = stub.Check(health_pb2.HealthCheckRequest(), timeout=2).status
                    if status == health_pb2.HealthCheckResponse.SERVING:
                        return
                except grpc.RpcError:
                    pass
                time.sleep(0.2)
        raise TimeoutError(f"{self.name} at {self.target} did not become SERVING in {timeout} s")

    def stop(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()


def start_both(bundle: Path) -> tuple[ServiceProcess, ServiceProcess]:
    """The re-ranker, then embed-gate pointed at it, both serving ``bundle``; if either fails to come
    up, whatever was started is stopped before the error goes on."""
    reranker = ServiceProcess("rerank", ["rerank", "--bundle", str(bundle)])
    started = [reranker]
    try:
        reranker.wait_serving()
        embed_gate = ServiceProcess(
            "embed-gate", ["embed-gate", "--bundle", str(bundle), "--reranker", reranker.target]
        )
        started.append(embed_gate)
        embed_gate.wait_serving()
    except BaseException:
        for service in reversed(started):
            service.stop()
        raise
    return reranker, embed_gate
