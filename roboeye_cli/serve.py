"""``roboeye serve rerank|embed-gate``: the two services."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from services.common.batching import BatchingConfig
from services.common.catalog_service import AdminConfig
from services.common.tls import ChannelTls, ServerTls


def _server_tls(args: argparse.Namespace) -> ServerTls | None:
    if not args.tls_cert:
        return None
    return ServerTls(args.tls_cert, args.tls_key, args.tls_client_ca)


def _admin(args: argparse.Namespace, feedback_clients: tuple[str, ...]) -> AdminConfig | None:
    if args.admin_port is None:
        return None
    tls = (
        ServerTls(args.admin_tls_cert, args.admin_tls_key, args.admin_client_ca)
        if args.admin_tls_cert
        else None
    )
    return AdminConfig(
        f"{args.admin_host}:{args.admin_port}",
        tls,
        tuple(args.admin_allow or ()),
        feedback_clients,
    )


def _batching(args: argparse.Namespace) -> BatchingConfig:
    return BatchingConfig(args.max_batch, args.max_delay_ms / 1000, args.max_queue)


def _service_options(args: argparse.Namespace, feedback_clients: tuple[str, ...] = ()) -> dict:
    """The settings both services take, from the flags both define (embed-gate adds who may record
    feedback on its Admin listener)."""
    return {
        "bundle": args.bundle,
        "address": f"{args.host}:{args.port}",
        "batching": _batching(args),
        "max_concurrent_rpcs": args.max_concurrent_rpcs,
        "watch_seconds": args.watch_seconds,
        "tls": _server_tls(args),
        "allow_clients": tuple(args.allow_client or ()),
        "admin": _admin(args, feedback_clients),
        "drain_seconds": args.drain_seconds,
        "grace_seconds": args.grace_seconds,
    }


TORCH_THREADS = 1  # torch intra-op threads per call, by default (see _limit_torch_threads)


def _limit_torch_threads(count: int) -> None:
    """Calls run on worker threads, where torch's own intra-op threads only contend with the rest: inside
    the embed-gate service on 2 cores one per call embedded faster than two (``python -m bench.run
    --only torch_threads``, ``bench/services.py``). Worker threads follow what the main thread sets."""
    if count < 1:
        raise ValueError(f"--torch-threads must be at least 1, got {count}")
    import torch

    torch.set_num_threads(count)


def _cmd_serve_rerank(args: argparse.Namespace) -> int:
    from services.geometric_rerank.server import RerankConfig, serve

    _limit_torch_threads(args.torch_threads)
    serve(RerankConfig(**_service_options(args)), args.metrics_port)
    return 0


def _cmd_serve_embed_gate(args: argparse.Namespace) -> int:
    from services.embed_gate.server import EmbedGateConfig, serve

    reranker_tls = None
    if args.reranker_ca:
        reranker_tls = ChannelTls(args.reranker_ca, args.reranker_cert, args.reranker_key, args.reranker_name)
    _limit_torch_threads(args.torch_threads)
    config = EmbedGateConfig(
        reranker=args.reranker,
        default_deadline_seconds=args.deadline_seconds,
        reranker_tls=reranker_tls,
        feedback_store=args.feedback_store,
        **_service_options(args, tuple(args.feedback_allow or ())),
    )
    serve(config, args.metrics_port)
    return 0


def add_commands(commands: argparse._SubParsersAction) -> None:
    serve = commands.add_parser("serve", help="run a service").add_subparsers(dest="service", required=True)
    rerank = serve.add_parser("rerank", help="the geometric re-ranking service")
    embed_gate = serve.add_parser("embed-gate", help="the identification service")
    for sub in (rerank, embed_gate):
        sub.add_argument("--bundle", type=Path, required=True, help="bundle directory or publish root")
        sub.add_argument("--port", type=int, required=True, help="gRPC port (0 = any free port)")
        sub.add_argument("--host", default="127.0.0.1", help="interface to bind")
        sub.add_argument("--metrics-port", type=int, help="serve Prometheus /metrics on this port")
        sub.add_argument(
            "--max-batch",
            type=int,
            help="micro-batch size limit (default: 8 for a backend that gains from batches, else 1)",
        )
        sub.add_argument(
            "--max-delay-ms", type=float, default=2.0, help="micro-batch wait after the first call"
        )
        sub.add_argument("--max-queue", type=int, default=64, help="queued calls before RESOURCE_EXHAUSTED")
        sub.add_argument(
            "--torch-threads",
            type=int,
            default=TORCH_THREADS,
            help="torch intra-op threads per call (the CNN embedder, the gate, deep backends on CPU): calls "
            "run side by side, and more than one each were slower",
        )
        sub.add_argument(
            "--max-concurrent-rpcs", type=int, default=64, help="calls in flight before refusing"
        )
        sub.add_argument("--watch-seconds", type=float, help="poll the publish pointer this often and swap")
        sub.add_argument("--drain-seconds", type=float, default=0.0, help="keep serving after SIGTERM")
        sub.add_argument(
            "--grace-seconds", type=float, default=5.0, help="time in-flight calls get to finish"
        )
        sub.add_argument("--tls-cert", type=Path, help="PEM certificate: serve TLS")
        sub.add_argument("--tls-key", type=Path, help="PEM private key for --tls-cert")
        sub.add_argument("--tls-client-ca", type=Path, help="PEM CA: require client certificates (mTLS)")
        sub.add_argument(
            "--allow-client", action="append", metavar="NAME",
            help="with mTLS, a certificate name (DNS/URI SAN or CN) that may call the service (repeat)",
        )  # fmt: skip
        sub.add_argument(
            "--admin-port", type=int, help="serve Admin (Reload) on this port; absent = no Admin"
        )
        sub.add_argument(
            "--admin-host",
            default="127.0.0.1",
            help="Admin interface; not loopback needs mTLS + --admin-allow",
        )
        sub.add_argument("--admin-tls-cert", type=Path, help="PEM certificate of the Admin listener")
        sub.add_argument("--admin-tls-key", type=Path, help="PEM private key for --admin-tls-cert")
        sub.add_argument("--admin-client-ca", type=Path, help="PEM CA Admin clients must chain to")
        sub.add_argument(
            "--admin-allow",
            action="append",
            metavar="NAME",
            help="a client certificate name that may call Admin",
        )
    embed_gate.add_argument("--reranker", required=True, help="HOST:PORT of the re-ranking service")
    embed_gate.add_argument(
        "--deadline-seconds", type=float, default=2.0, help="deadline of calls without one"
    )
    embed_gate.add_argument("--reranker-ca", type=Path, help="PEM CA of the re-ranker: connect with TLS")
    embed_gate.add_argument("--reranker-cert", type=Path, help="client certificate for the re-ranker (mTLS)")
    embed_gate.add_argument("--reranker-key", type=Path, help="private key for --reranker-cert")
    embed_gate.add_argument("--reranker-name", help="name to check in the re-ranker's certificate")
    embed_gate.add_argument(
        "--feedback-store",
        default=os.environ.get("ROBOEYE_FEEDBACK_STORE"),
        metavar="DSN",
        help="record exception-station feedback through Admin here: sqlite:///PATH or postgresql://... "
        "(default $ROBOEYE_FEEDBACK_STORE, so a password need not be on the command line; unset: none)",
    )
    embed_gate.add_argument(
        "--feedback-allow",
        action="append",
        metavar="NAME",
        help="a client certificate name (an exception station) that may call RecordFeedback only (repeat)",
    )
    rerank.set_defaults(func=_cmd_serve_rerank)
    embed_gate.set_defaults(func=_cmd_serve_embed_gate)
