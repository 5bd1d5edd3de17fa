"""A gRPC health probe for container HEALTHCHECKs and exec probes: exit 0 when the service is SERVING.

    python -m services.common.healthcheck --port 50051 --service roboeye.v1.Identifier

Exit codes follow grpc_health_probe: 0 SERVING, 1 bad arguments, 2 connection or RPC failure,
3 timeout, 4 NOT_SERVING (or UNKNOWN / SERVICE_UNKNOWN).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from services.common.tls import ChannelTls, secure_or_insecure_channel

SERVING, BAD_ARGUMENTS, RPC_FAILED, TIMED_OUT, NOT_SERVING = 0, 1, 2, 3, 4


def check(
    target: str,
    service: str = "",
    timeout: float = 2.0,
    ca: Path | None = None,
    cert: Path | None = None,
    key: Path | None = None,
    server_name: str | None = None,
) -> tuple[int, str]:
    """Ask ``target``'s grpc.health.v1 service about ``service``; returns (exit code, message).
    BAD_ARGUMENTS for a client certificate without its key (or the other way round), TLS options
    without ``ca``, or a TLS file that cannot be read."""
    if ca is None and (cert or key or server_name):
        return BAD_ARGUMENTS, "--tls-cert, --tls-key and --tls-name need --tls-ca"
    tls = None if ca is None else ChannelTls(ca, cert, key, server_name)
    try:
        channel = secure_or_insecure_channel(target, tls, [])
    except (OSError, ValueError) as exc:
        return BAD_ARGUMENTS, f"TLS: {exc}"
    with channel:
        try:
            response = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout
            )
        except grpc.RpcError as exc:
            if exc.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                return TIMED_OUT, f"{target}: no answer within {timeout} s"
            return RPC_FAILED, f"{target}: {exc.code().name}: {exc.details()}"
    name = health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)
    label = service or '""'
    if response.status == health_pb2.HealthCheckResponse.SERVING:
        return SERVING, f"{target} {label}: {name}"
    return NOT_SERVING, f"{target} {label}: {name}"


def build_parser() -> argparse.ArgumentParser:
    """The probe's flags (the deploy checks parse the manifests' exec probes with it)."""
    parser = argparse.ArgumentParser(prog="healthcheck", description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1", help="address of the service")
    parser.add_argument("--port", type=int, required=True, help="gRPC port of the service")
    parser.add_argument("--service", default="", help='health service name ("" = the whole server)')
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the answer")
    parser.add_argument("--tls-ca", type=Path, help="PEM CA of the server: connect with TLS")
    parser.add_argument("--tls-cert", type=Path, help="client certificate (mTLS)")
    parser.add_argument("--tls-key", type=Path, help="private key for --tls-cert")
    parser.add_argument("--tls-name", help="name to check in the server's certificate")
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        return BAD_ARGUMENTS if exc.code else SERVING
    code, message = check(
        f"{args.host}:{args.port}",
        args.service,
        args.timeout,
        args.tls_ca,
        args.tls_cert,
        args.tls_key,
        args.tls_name,
    )
    print(message, file=sys.stdout if code == SERVING else sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
