"""The ``roboeye`` command: offline jobs, services and clients. Each subcommand calls importable functions."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from roboeye.errors import RoboEyeError
from roboeye.gate import GATE_INPUTS, GateTrainingConfig
from roboeye.models import beit3_parity, beit3_train, vggt_parity, vggt_train
from services.common.batching import BatchingConfig
from services.common.tls import ChannelTls, ServerTls

if TYPE_CHECKING:
    from services.common.catalog_service import AdminConfig


def _options(pairs: list[str]) -> dict:
    """KEY=VALUE pairs; a VALUE that parses as JSON (numbers, true, lists) is taken as such."""
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"option {pair!r} is not KEY=VALUE")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def _index_settings(args: argparse.Namespace):  # -> indexer.build.IndexSettings
    from indexer.build import IndexSettings

    return IndexSettings(
        kind=args.index,
        min_recall=args.min_recall,
        params=tuple(sorted(_options(args.index_option).items())),
    )


def _cmd_index_build(args: argparse.Namespace) -> int:
    from indexer.build import build_bundle
    from indexer.csv_files import first_share_per_item, read_queries_csv
    from roboeye.backends import embedder_class, scorer_class

    embedder = embedder_class(args.embedder).from_options(_options(args.embedder_option))
    scorer = scorer_class(args.scorer).from_options(_options(args.scorer_option))
    training = []
    if args.train_queries:
        training = first_share_per_item(read_queries_csv(args.train_queries), args.train_share)
    engine = {}
    if args.ray is not None:
        from indexer.ray_build import RaySettings, ray_embed_step

        ray = RaySettings(address=args.ray or None, actors=args.ray_actors, batch_size=args.ray_batch_size)
        engine = {"embed_step": ray_embed_step(ray), "engine": ray.describe()}
    build_bundle(
        args.catalog,
        args.out,
        embedder,
        scorer,
        args.pool_size,
        args.fusion_weight,
        training_queries=training,
        index=_index_settings(args),
        **engine,
    )
    return 0


def _print_change(change) -> int:  # change: indexer.incremental.CatalogChange
    for line in change.advice:
        print(f"rebuild advised: {line}", file=sys.stderr)
    print(
        json.dumps(
            {
                "version": change.manifest.version,
                "added_references": change.added_references,
                "removed_references": change.removed_references,
                "seconds": round(change.seconds, 3),
                "rebuild_advised": bool(change.advice),
            }
        )
    )
    return 0


def _cmd_index_add(args: argparse.Namespace) -> int:
    from indexer.incremental import DriftPolicy, add_items

    return _print_change(add_items(args.bundle, args.catalog, policy=DriftPolicy(args.max_changed_share)))


def _cmd_index_remove(args: argparse.Namespace) -> int:
    from indexer.incremental import DriftPolicy, remove_items

    return _print_change(remove_items(args.bundle, args.items, policy=DriftPolicy(args.max_changed_share)))


def _cmd_gate_train(args: argparse.Namespace) -> int:
    from indexer.csv_files import read_queries_csv
    from indexer.gate_train import train_and_publish

    config = GateTrainingConfig(
        seed=args.seed,
        label_rule=args.label_rule,
        max_fire_rate=args.max_fire_rate,
        fallback_fire_rate=args.fallback_fire_rate,
        input_kind=args.gate_input,
        pool_sizes=tuple(args.pool_sizes),
        fusion_weights=tuple(args.fusion_weights),
    )
    train_and_publish(args.bundle, read_queries_csv(args.queries), config, max_queries=args.max_queries)
    return 0


def _galleries(args: argparse.Namespace, queries: list) -> tuple[dict | None, str]:
    """Per-query candidate items for ``--containers`` or ``--container-size``; (None, "global") otherwise."""
    from indexer.evaluate import container_galleries, random_galleries, read_containers_csv

    if args.containers and args.container_size:
        raise ValueError("give at most one of --containers and --container-size")
    if args.containers:
        return container_galleries(
            queries, read_containers_csv(args.containers)
        ), f"containers {args.containers}"
    if args.container_size:
        if not args.bundle:
            raise ValueError("--container-size needs --bundle (the catalog's items are read from it)")
        from roboeye.bundle import read_manifest
        from roboeye.catalog import load_reference_store

        items = load_reference_store(read_manifest(args.bundle), with_features=False).item_ids
        galleries = random_galleries(queries, items, args.container_size, args.seed)
        return galleries, f"random containers of {args.container_size} items (seed {args.seed})"
    return None, "global"


def _cmd_eval(args: argparse.Namespace) -> int:
    from indexer.csv_files import read_queries_csv, seeded_sample
    from indexer.evaluate import run_queries, summarise
    from roboeye.identification import RerankPolicy

    queries = seeded_sample(read_queries_csv(args.queries), args.max_queries, args.seed)
    galleries, gallery = _galleries(args, queries)
    if args.ablation or args.report:
        if args.server:
            raise ValueError("--ablation and --report run in process: give --bundle, not --server")
        return _eval_ablation(args, queries, galleries, gallery)
    if args.server:
        from services.embed_gate.client import IdentifierClient

        identify = IdentifierClient(args.server).identify
    else:
        from indexer.evaluate import local_engine

        identify = local_engine(args.bundle).identify
    summary = summarise(run_queries(identify, queries, RerankPolicy(args.policy), galleries=galleries))
    summary = {"policy": args.policy, "gallery": gallery, **summary}
    if not args.json:
        for key, value in summary.items():
            print(f"{key:>24}  {value:.4f}" if isinstance(value, float) else f"{key:>24}  {value}")
    print(json.dumps(summary))
    return 0


def _eval_ablation(args: argparse.Namespace, queries: list, galleries: dict | None, gallery: str) -> int:
    from indexer.ablation import EmbeddedQuery, ablation_table, collect_evidence, markdown_table
    from indexer.calibration import part_weight_rankings
    from roboeye.identify import IdentifyCatalog
    from roboeye.ranking import Fusion
    from roboeye.rerank import RerankCatalog

    catalog, rerank = IdentifyCatalog.load(args.bundle), RerankCatalog.load(args.bundle)
    pool_sizes = sorted(set(args.pool_sizes))
    log = (lambda m: print(m, file=sys.stderr)) if not args.json else None
    evidence = collect_evidence(
        catalog, rerank, queries, max(pool_sizes + [catalog.pool_size]), galleries, progress=log
    )
    learned = ((catalog.manifest.data.get("gate") or {}).get("training") or {}).get("learned_fusion")
    embedded = [EmbeddedQuery(e.query, e.stage.embedding, e.embed_seconds) for e in evidence]
    ablation = ablation_table(
        evidence,
        catalog.index.item_of_reference,
        catalog.fusion,
        catalog.pool_size,
        pool_sizes,
        args.label_rule,
        gallery,
        args.fusion_weights,
        other_fusions={"learned re-scorer (fitted at calibration)": Fusion.from_manifest({"fusion": learned})}
        if learned
        else None,
        two_d_variants=part_weight_rankings(catalog, embedded, galleries),
    )
    title = f"{args.queries} on {catalog.version}"
    if args.json:
        print(json.dumps({"title": title, "rows": [r.as_dict() for r in ablation.rows]}))
    else:
        print(markdown_table(ablation, title))
    if args.report:
        from indexer.report import write_report

        page = write_report(args.report, catalog, rerank, evidence, ablation, title, seed=args.seed)
        print(f"report: {page}", file=sys.stderr)
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from roboeye.identification import IdentifyRequest, RerankPolicy
    from services.embed_gate.client import IdentifierClient

    request = IdentifyRequest(
        views=[p.read_bytes() for p in args.images],
        candidate_item_ids=args.candidates or [],
        top_k=args.top_k,
        policy=RerankPolicy(args.policy),
    )
    answer = IdentifierClient(args.server).identify(request)
    gate = "-" if answer.gate_probability is None else f"{answer.gate_probability:.3f}"
    print(
        f"catalog {answer.catalog_version}  reranked={answer.reranked}  gate={gate}  "
        f"degraded={answer.degraded}{' (' + answer.degraded_reason + ')' if answer.degraded else ''}  "
        f"total {answer.timings.total_seconds * 1000:.1f} ms"
    )
    print(f"{'rank':>4}  {'item':<28} {'score':>7} {'2D':>7} {'geo':>7} {'2D rank':>7}")
    for rank, m in enumerate(answer.matches, start=1):
        geo = "-" if m.geometric_score is None else f"{m.geometric_score:.3f}"
        print(f"{rank:>4}  {m.item_id:<28} {m.score:>7.3f} {m.score_2d:>7.3f} {geo:>7} {m.rank_2d:>7}")
    return 0


def _server_tls(args: argparse.Namespace) -> ServerTls | None:
    if not args.tls_cert:
        return None
    return ServerTls(args.tls_cert, args.tls_key, args.tls_client_ca)


def _admin(args: argparse.Namespace) -> AdminConfig | None:
    from services.common.catalog_service import AdminConfig

    if args.admin_port is None:
        return None
    tls = (
        ServerTls(args.admin_tls_cert, args.admin_tls_key, args.admin_client_ca)
        if args.admin_tls_cert
        else None
    )
    return AdminConfig(f"{args.admin_host}:{args.admin_port}", tls, tuple(args.admin_allow or ()))


def _batching(args: argparse.Namespace) -> BatchingConfig:
    return BatchingConfig(args.max_batch, args.max_delay_ms / 1000, args.max_queue)


def _cmd_serve_rerank(args: argparse.Namespace) -> int:
    from services.geometric_rerank.server import RerankConfig, serve

    config = RerankConfig(
        bundle=args.bundle,
        address=f"{args.host}:{args.port}",
        batching=_batching(args),
        max_concurrent_rpcs=args.max_concurrent_rpcs,
        watch_seconds=args.watch_seconds,
        tls=_server_tls(args),
        allow_clients=tuple(args.allow_client or ()),
        admin=_admin(args),
        drain_seconds=args.drain_seconds,
        grace_seconds=args.grace_seconds,
    )
    serve(config, args.metrics_port)
    return 0


def _cmd_serve_embed_gate(args: argparse.Namespace) -> int:
    from services.embed_gate.server import EmbedGateConfig, serve

    reranker_tls = None
    if args.reranker_ca:
        reranker_tls = ChannelTls(args.reranker_ca, args.reranker_cert, args.reranker_key, args.reranker_name)
    config = EmbedGateConfig(
        bundle=args.bundle,
        reranker=args.reranker,
        address=f"{args.host}:{args.port}",
        default_deadline_seconds=args.deadline_seconds,
        batching=_batching(args),
        max_concurrent_rpcs=args.max_concurrent_rpcs,
        watch_seconds=args.watch_seconds,
        tls=_server_tls(args),
        allow_clients=tuple(args.allow_client or ()),
        admin=_admin(args),
        reranker_tls=reranker_tls,
        drain_seconds=args.drain_seconds,
        grace_seconds=args.grace_seconds,
    )
    serve(config, args.metrics_port)
    return 0


def _cmd_demo_generate(args: argparse.Namespace) -> int:
    from roboeye.demo import DemoConfig, generate_demo

    counts = generate_demo(args.out, DemoConfig(items=args.items, seed=args.seed))
    print(json.dumps(counts))
    return 0


def _cmd_protocol(args: argparse.Namespace) -> int:
    from indexer.protocols import write_protocol

    print(json.dumps(write_protocol(args.name, args.datasets, args.out)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="roboeye", description=__doc__)
    parser.add_argument("--log-level", default="WARNING", help="Python logging level (DEBUG, INFO, ...)")
    commands = parser.add_subparsers(dest="command", required=True)

    index = commands.add_parser("index", help="catalog index bundles").add_subparsers(
        dest="action", required=True
    )
    build = index.add_parser("build", help="embed a catalog into a new bundle version and publish it")
    build.add_argument("--catalog", type=Path, required=True, help="CSV with header item_id,image")
    build.add_argument("--out", type=Path, required=True, help="publish root (created if missing)")
    build.add_argument("--embedder", default="rootsift_vlad", help="2D backend id")
    build.add_argument("--scorer", default="sift_ransac", help="geometric backend id")
    build.add_argument(
        "--embedder-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="2D backend setting (repeat)",
    )
    build.add_argument(
        "--scorer-option", action="append", default=[], metavar="KEY=VALUE", help="geometric backend setting"
    )
    build.add_argument(
        "--train-queries",
        type=Path,
        help="labelled query CSV the embedder learns from (VLAD: learned whitening); the gate skips them",
    )
    build.add_argument(
        "--train-share",
        type=float,
        default=0.75,
        help="per item, learn from the first SHARE of its training queries in file order; the rest are "
        "left for gate training (a random split would leave near-duplicates of the learned photos)",
    )
    build.add_argument("--pool-size", type=int, default=16, help="K, the 2D candidates sent to re-ranking")
    build.add_argument(
        "--fusion-weight",
        type=float,
        default=0.5,
        help="w in score = (1-w)*2D + w*geometric after re-ranking",
    )
    build.add_argument(
        "--index",
        choices=["auto", "exact", "ivfpq", "hnsw"],
        default="auto",
        help="auto: exact below 100,000 references, ivfpq (IVF-PQ codes, exact re-scoring) above",
    )
    build.add_argument(
        "--index-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="index parameter (ivfpq: nlist m nbits nprobe k_factor; hnsw: hnsw_m ef_construction ef_search)",
    )
    build.add_argument(
        "--min-recall",
        type=float,
        default=0.95,
        help="refuse an index whose recall@16 against exact search (sampled references) is lower",
    )
    build.add_argument(
        "--ray",
        nargs="?",
        const="",
        metavar="ADDRESS",
        help="embed and extract features on Ray Data (pip install 'roboeye[ray]'); no ADDRESS: local Ray",
    )
    build.add_argument("--ray-actors", type=int, default=2, help="Ray actors holding the fitted backends")
    build.add_argument("--ray-batch-size", type=int, default=16, help="images per map_batches batch")
    build.set_defaults(func=_cmd_index_build)

    add = index.add_parser(
        "add", help="embed new references with the bundle's fitted embedder and publish a new version"
    )
    add.add_argument("--catalog", type=Path, required=True, help="CSV item_id,image of the references to add")
    remove = index.add_parser("remove", help="drop every reference of some items and publish a new version")
    remove.add_argument("--items", nargs="+", required=True, metavar="ID", help="item ids to remove")
    for sub in (add, remove):
        sub.add_argument("--bundle", type=Path, required=True, help="publish root (or a version in it)")
        sub.add_argument(
            "--max-changed-share",
            type=float,
            default=0.2,
            help="advise a full rebuild when this share of the fitted references was added or removed",
        )
    add.set_defaults(func=_cmd_index_add)
    remove.set_defaults(func=_cmd_index_remove)

    gate = commands.add_parser("gate", help="the re-ranking gate").add_subparsers(
        dest="action", required=True
    )
    train = gate.add_parser(
        "train",
        help="calibrate stage one, K and the fusion, train the gate (or fall back), publish a new version",
    )
    train.add_argument("--bundle", type=Path, required=True, help="bundle directory or publish root")
    train.add_argument(
        "--queries",
        type=Path,
        required=True,
        help="calibration CSV (query_id,item_id,image): photos from another capture session than the "
        "embedder's training photos, e.g. queries_calib.csv of roboeye protocol",
    )
    train.add_argument("--max-queries", type=int, help="use a seeded random sample of this many queries")
    train.add_argument("--seed", type=int, default=0, help="seed for sampling and training")
    train.add_argument(
        "--label-rule", choices=["mrr", "topk"], default="mrr", help="mrr: the paper; topk: published code"
    )
    train.add_argument(
        "--max-fire-rate",
        type=float,
        default=GateTrainingConfig.max_fire_rate,
        help="the threshold keeps the fire rate at most this",
    )
    train.add_argument(
        "--gate-input",
        choices=list(GATE_INPUTS),
        default=GateTrainingConfig.input_kind,
        help="embedding: the paper's gate input; +margin adds the top 2D score and its lead; "
        "+profile the top score and its lead over each of the next 7 items",
    )
    train.add_argument(
        "--fallback-fire-rate",
        type=float,
        default=GateTrainingConfig.fallback_fire_rate,
        help="when the queries cannot teach a gate: the margin rule re-ranks this share of them",
    )
    train.add_argument(
        "--pool-sizes",
        type=int,
        nargs="+",
        default=list(GateTrainingConfig.pool_sizes),
        help="candidate K (2D top references re-ranked); the best by ALWAYS Recall@1 is kept",
    )
    train.add_argument(
        "--fusion-weights",
        type=float,
        nargs="+",
        default=list(GateTrainingConfig.fusion_weights),
        help="candidate w of the fused score (1-w)*2D + w*geometric, chosen with K",
    )
    train.set_defaults(func=_cmd_gate_train)

    evaluate = commands.add_parser("eval", help="Recall@k, MRR, fire rate and latency of a policy")
    evaluate.add_argument("--bundle", type=Path, help="bundle directory or publish root (in-process run)")
    evaluate.add_argument("--server", help="HOST:PORT of a live Identifier instead of --bundle")
    evaluate.add_argument(
        "--queries", type=Path, required=True, help="CSV with header query_id,item_id,image"
    )
    evaluate.add_argument(
        "--policy", choices=["never", "always", "auto"], default="auto", help="re-rank policy"
    )
    evaluate.add_argument(
        "--max-queries", type=int, help="evaluate a seeded random sample of this many queries"
    )
    evaluate.add_argument("--seed", type=int, default=0, help="seed for sampling and random containers")
    evaluate.add_argument("--json", action="store_true", help="print only the JSON summary line")
    evaluate.add_argument(
        "--containers", type=Path, help="CSV container_id,item_id; the queries CSV then needs container_id"
    )
    evaluate.add_argument(
        "--container-size", type=int, help="search a random container of N items holding the true item"
    )
    evaluate.add_argument(
        "--ablation", action="store_true", help="print the paper's ablation and the K sweep as Markdown"
    )
    evaluate.add_argument(
        "--pool-sizes", type=int, nargs="+", default=[4, 8, 16, 32, 64], help="K values of the sweep"
    )
    evaluate.add_argument(
        "--label-rule", choices=["mrr", "topk"], default="mrr", help="gate labels for precision/recall"
    )
    evaluate.add_argument(
        "--fusion-weights", type=float, nargs="*", default=[], help="extra fusion weights w to tabulate at K"
    )
    evaluate.add_argument("--report", type=Path, help="also write an HTML report (with images) to DIR")
    evaluate.set_defaults(func=_cmd_eval)

    identify = commands.add_parser("identify", help="send images to a live Identifier and print the answer")
    identify.add_argument("--server", required=True, help="HOST:PORT of the Identifier")
    identify.add_argument("images", type=Path, nargs="+", help="1 to 3 views of one item")
    identify.add_argument(
        "--policy", choices=["never", "always", "auto"], default="auto", help="re-rank policy"
    )
    identify.add_argument("--top-k", type=int, default=5, help="how many items to return")
    identify.add_argument("--candidates", nargs="*", help="restrict the search to these item ids")
    identify.set_defaults(func=_cmd_identify)

    serve = commands.add_parser("serve", help="run a service").add_subparsers(dest="service", required=True)
    rerank = serve.add_parser("rerank", help="the geometric re-ranking service")
    embed_gate = serve.add_parser("embed-gate", help="the identification service")
    for sub in (rerank, embed_gate):
        sub.add_argument("--bundle", type=Path, required=True, help="bundle directory or publish root")
        sub.add_argument("--port", type=int, required=True, help="gRPC port (0 = any free port)")
        sub.add_argument("--host", default="127.0.0.1", help="interface to bind")
        sub.add_argument("--metrics-port", type=int, help="serve Prometheus /metrics on this port")
        sub.add_argument("--max-batch", type=int, default=8, help="micro-batch size limit")
        sub.add_argument(
            "--max-delay-ms", type=float, default=2.0, help="micro-batch wait after the first call"
        )
        sub.add_argument("--max-queue", type=int, default=64, help="queued calls before RESOURCE_EXHAUSTED")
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
    rerank.set_defaults(func=_cmd_serve_rerank)
    embed_gate.set_defaults(func=_cmd_serve_embed_gate)

    demo = commands.add_parser("demo", help="the synthetic demo catalog").add_subparsers(
        dest="action", required=True
    )
    generate = demo.add_parser("generate", help="write a seeded synthetic catalog and labelled queries")
    generate.add_argument("--out", type=Path, required=True, help="output folder")
    generate.add_argument("--items", type=int, default=40, help="number of catalog items")
    generate.add_argument("--seed", type=int, default=0, help="random seed")
    generate.set_defaults(func=_cmd_demo_generate)

    parity = commands.add_parser("parity", help="check a model against official-code fixtures")
    parity_models = parity.add_subparsers(dest="model", required=True)
    beit3 = parity_models.add_parser(
        "beit3", help="BEiT-3 vision path against a beit3_tiny.pt-format fixture"
    )
    beit3_parity.add_parity_arguments(beit3)
    beit3.set_defaults(func=beit3_parity.run_parity)
    vggt = parity_models.add_parser(
        "vggt", help="VGGT aggregator + track head against a vggt_tiny.pt fixture"
    )
    vggt_parity.add_parity_arguments(vggt)
    vggt.set_defaults(func=vggt_parity.run_parity)

    train_models = commands.add_parser("train", help="fine-tune a deep backend").add_subparsers(
        dest="model", required=True
    )
    embedder = train_models.add_parser("embedder", help="contrastive fine-tuning of the BEiT-3 embedder")
    beit3_train.add_train_embedder_arguments(embedder)
    embedder.set_defaults(func=beit3_train.run_train_embedder)
    matcher = train_models.add_parser("matcher", help="train the VGGT matcher's bottleneck adapters")
    vggt_train.add_train_matcher_arguments(matcher)
    matcher.set_defaults(func=vggt_train.run_train_matcher)

    protocol = commands.add_parser("protocol", help="write CSVs for a development data set protocol")
    protocol.add_argument(
        "name", choices=["grocery", "grocery_packages", "coil100", "coil100_mv", "eth80"], help="protocol"
    )
    protocol.add_argument("--datasets", type=Path, default=Path("../shared/datasets"), help="datasets folder")
    protocol.add_argument("--out", type=Path, required=True, help="output folder for the CSVs")
    protocol.set_defaults(func=_cmd_protocol)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if args.command == "eval" and bool(args.bundle) == bool(args.server):
        parser.error("eval needs exactly one of --bundle or --server")
    import grpc  # light; every client command can meet a status from a service

    try:
        return args.func(args)
    except (RoboEyeError, ValueError) as exc:
        print(f"roboeye: error: {exc}", file=sys.stderr)
        return 2
    except grpc.RpcError as exc:  # a service's answer: its status code and message, on one line
        print(f"roboeye: {exc.code().name}: {exc.details()}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
