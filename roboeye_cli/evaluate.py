"""``roboeye eval``: a policy's figures, the ablation and the report, in process or through a service."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from roboeye.gate import LABEL_RULES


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
    if bool(args.bundle) == bool(args.server):
        raise ValueError("eval needs exactly one of --bundle or --server")
    from indexer.csv_files import read_queries_csv, seeded_sample
    from indexer.evaluate import run_queries, summarise
    from roboeye.answers import RerankPolicy

    if args.shift:
        from indexer.shifts import check_shift

        check_shift(args.shift)
    queries = seeded_sample(read_queries_csv(args.queries), args.max_queries, args.seed)
    galleries, gallery = _galleries(args, queries)
    if args.ablation or args.report:
        if args.server:
            raise ValueError("--ablation and --report run in process: give --bundle, not --server")
        if args.min_confidence is not None:
            raise ValueError("--min-confidence applies to a policy run; the ablation uses the bundle's")
        if args.answers or args.views_on_demand or args.max_views or args.shift:
            raise ValueError(
                "--answers, --views-on-demand, --max-views and --shift are for a policy run: leave out "
                "--ablation and --report"
            )
        return _eval_ablation(args, queries, galleries, gallery)
    catalog_items = None  # through a server every query counts as one of a catalog item
    if args.server:
        from services.embed_gate.client import IdentifierClient

        identify = IdentifierClient(args.server).identify
    else:
        from indexer.evaluate import local_engine

        engine = local_engine(args.bundle)
        identify, catalog_items = engine.identify, set(engine.catalog.index.item_of_reference.tolist())
    outcomes = run_queries(
        identify,
        queries,
        RerankPolicy(args.policy),
        galleries=galleries,
        min_confidence=args.min_confidence,
        views_on_demand=args.views_on_demand,
        max_views=args.max_views,
        shift=(args.shift, args.seed) if args.shift else None,
    )
    summary = summarise(outcomes, catalog_items)
    summary = {"policy": args.policy, "gallery": gallery, "shift": args.shift or "none", **summary}
    if args.answers:
        from indexer.csv_files import write_csv
        from indexer.evaluate import ANSWER_COLUMNS, answer_rows

        write_csv(args.answers, ANSWER_COLUMNS, answer_rows(outcomes, catalog_items))
    if not args.json:
        from indexer.evaluate import open_set_markdown

        for key, value in summary.items():
            if key != "open_set":
                print(f"{key:>24}  {value:.4f}" if isinstance(value, float) else f"{key:>24}  {value}")
        if "open_set" in summary:
            print(open_set_markdown(summary["open_set"]))
    print(json.dumps(summary))
    return 0


def _eval_ablation(args: argparse.Namespace, queries: list, galleries: dict | None, gallery: str) -> int:
    from indexer.ablation import ablation_table, gate_decisions, markdown_table
    from indexer.calibration import part_weight_rankings
    from indexer.confidence_training import evidence_open_set_figures
    from indexer.evaluate import open_set_markdown
    from indexer.evidence import EmbeddedQuery, collect_evidence, in_catalog_evidence, with_pool_margin
    from roboeye.identify import IdentifyCatalog
    from roboeye.ranking import Fusion
    from roboeye.rerank import RerankCatalog

    catalog, rerank = IdentifyCatalog.load(args.bundle), RerankCatalog.load(args.bundle)
    pool_sizes = sorted(set(args.pool_sizes))
    log = (lambda m: print(m, file=sys.stderr)) if not args.json else None
    evidence = collect_evidence(
        catalog, rerank, queries, max(pool_sizes + [catalog.pool_size]), galleries, progress=log
    )
    all_evidence = with_pool_margin(evidence, catalog.pool_margin)  # as serving verifies the pool
    # Recall@k is over the catalog's items, as a policy run's; the open-set figures are over all queries
    evidence = in_catalog_evidence(all_evidence, catalog.index.item_of_reference)
    if log and len(evidence) < len(all_evidence):
        log(f"{len(all_evidence) - len(evidence)} queries of items not in the catalog: open-set figures only")
    gate = catalog.manifest.content.gate
    learned = gate.training.get("learned_fusion") if gate else None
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
        other_fusions={"learned re-scorer (fitted at calibration)": Fusion.from_dict(learned)}
        if learned
        else None,
        two_d_variants={
            ", ".join(f"{k}={v:g}" for k, v in weights.items()): ranked
            for weights, ranked in part_weight_rankings(catalog, embedded, galleries)
        },
        pool_margin=catalog.pool_margin,
    )
    title = f"{args.queries} on {catalog.version}"
    open_set = evidence_open_set_figures(catalog, all_evidence, gate_decisions(all_evidence))
    if args.json:
        print(
            json.dumps({"title": title, "rows": [r.as_dict() for r in ablation.rows], "open_set": open_set})
        )
    else:
        print(markdown_table(ablation, title))
        if open_set is not None:
            print(open_set_markdown(open_set))
    if args.report:
        from indexer.report import write_report

        page = write_report(
            args.report, catalog, rerank, evidence, ablation, title, seed=args.seed, open_set=open_set
        )
        print(f"report: {page}", file=sys.stderr)
    return 0


def add_commands(commands: argparse._SubParsersAction) -> None:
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
        "--label-rule", choices=list(LABEL_RULES), default="mrr", help="gate labels for precision/recall"
    )
    evaluate.add_argument(
        "--fusion-weights", type=float, nargs="*", default=[], help="extra fusion weights w to tabulate at K"
    )
    evaluate.add_argument("--report", type=Path, help="also write an HTML report (with images) to DIR")
    evaluate.add_argument(
        "--views-on-demand",
        action="store_true",
        help="send each query's first view, and the next (with those before) while the answer says "
        "another view may settle it; reports mean_views_used",
    )
    evaluate.add_argument(
        "--max-views", type=int, help="send at most the first N views of each query (also on demand)"
    )
    evaluate.add_argument(
        "--shift",
        help="send every view as another camera would take it, seeded by --seed: jpeg30, half_resolution, "
        "blur1.5, colour_cast or rotate15 (indexer/shifts.py)",
    )
    evaluate.add_argument(
        "--answers",
        type=Path,
        help="also write every query's answer to this CSV (verdict, confidence, top 3, fired, views)",
    )
    evaluate.add_argument(
        "--min-confidence",
        type=float,
        help="the verdicts' operating point, in [0, 1] (default: the bundle's; not with --ablation)",
    )
    evaluate.set_defaults(func=_cmd_eval)
