"""``roboeye index build|add|remove``: catalog bundles."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from roboeye.index_spec import AUTO_EXACT_BELOW, INDEX_KINDS
from roboeye_cli.options import DEFAULT_EMBEDDER, DEFAULT_SCORER, DEFAULT_TEXT_READER
from roboeye_cli.options import parse_options as _options


def _index_settings(args: argparse.Namespace):  # -> indexer.build.IndexSettings
    from indexer.build import IndexSettings

    return IndexSettings(
        kind=args.index,
        min_recall=args.min_recall,
        params=tuple(sorted(_options(args.index_option).items())),
    )


def _text_reader(args: argparse.Namespace):  # -> roboeye.backends.TextReader | None
    from roboeye.backends import reader_class
    from roboeye.errors import CheckpointError

    if args.text_reader == "none":
        return None
    name = DEFAULT_TEXT_READER if args.text_reader == "auto" else args.text_reader
    try:
        return reader_class(name).from_options(_options(args.text_option))
    except CheckpointError as exc:  # its package is an optional install
        if args.text_reader != "auto":
            raise
        print(f"note: no words are read ({exc}); see README, Reading the label", file=sys.stderr)
        return None


def _cmd_index_build(args: argparse.Namespace) -> int:
    from indexer.build import build_bundle
    from indexer.csv_files import first_share_per_item, read_item_text_csv, read_queries_csv
    from roboeye.backends import embedder_class, scorer_class

    embedder = embedder_class(args.embedder).from_options(_options(args.embedder_option))
    scorer = scorer_class(args.scorer).from_options(_options(args.scorer_option))
    reader = _text_reader(args)
    item_texts = read_item_text_csv(args.item_text) if args.item_text else None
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
        staged=args.stage,
        reader=reader,
        item_texts=item_texts,
        read_references=not args.no_read_references,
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


def add_commands(commands: argparse._SubParsersAction) -> None:
    index = commands.add_parser("index", help="catalog index bundles").add_subparsers(
        dest="action", required=True
    )
    build = index.add_parser(
        "build", help="embed a catalog into a new bundle version and publish (or stage) it"
    )
    build.add_argument("--catalog", type=Path, required=True, help="CSV with header item_id,image")
    build.add_argument("--out", type=Path, required=True, help="publish root (created if missing)")
    build.add_argument(
        "--stage",
        action="store_true",
        help="write the version and point OUT/STAGED at it, not CURRENT: `gate train --bundle OUT/STAGED "
        "--stage` calibrates it, `bundle promote OUT` publishes the result",
    )
    build.add_argument("--embedder", default=DEFAULT_EMBEDDER, help="2D backend id (default: %(default)s)")
    build.add_argument("--scorer", default=DEFAULT_SCORER, help="geometric backend id (default: %(default)s)")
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
        choices=["auto", *INDEX_KINDS],
        default="auto",
        help=f"auto: exact below {AUTO_EXACT_BELOW:,} references, ivfpq (IVF-PQ codes, exact re-scoring) "
        "above",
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
    build.add_argument(
        "--text-reader",
        default="auto",
        help=f"read each reference's words with this reader (auto: {DEFAULT_TEXT_READER} where installed; "
        "none: only the catalog's own text)",
    )
    build.add_argument(
        "--text-option", action="append", default=[], metavar="KEY=VALUE", help="text reader setting"
    )
    build.add_argument(
        "--no-read-references",
        action="store_true",
        help="keep the reader for the queries but take the items' words from the catalog's text alone "
        "(reading costs about a second a reference on one CPU core)",
    )
    build.add_argument(
        "--item-text",
        type=Path,
        help="CSV item_id with title, text and/or brand columns: the items' own words and makers (the "
        "catalog CSV may carry the same columns; where brands are given, an item's siblings, which only "
        "the words tell apart, are its brand's items)",
    )
    build.add_argument("--ray-actors", type=int, default=2, help="Ray actors holding the fitted backends")
    build.add_argument("--ray-batch-size", type=int, default=16, help="images per map_batches batch")
    build.set_defaults(func=_cmd_index_build)

    add = index.add_parser(
        "add", help="embed new references with the bundle's fitted embedder and publish a new version"
    )
    add.add_argument(
        "--catalog",
        type=Path,
        required=True,
        help="CSV item_id,image (title, text optional) of the references to add",
    )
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
