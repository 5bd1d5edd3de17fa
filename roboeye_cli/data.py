"""``roboeye demo generate`` and ``roboeye protocol``: data to run on."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from indexer.demo import DemoConfig, generate_demo
from indexer.protocols import UNKNOWN_SEED, write_protocol


def _cmd_demo_generate(args: argparse.Namespace) -> int:

    config = DemoConfig(items=args.items, seed=args.seed, unknown_items=args.unknown_items)
    counts = generate_demo(args.out, config)
    print(json.dumps(counts))
    return 0


def _cmd_protocol(args: argparse.Namespace) -> int:
    print(
        json.dumps(write_protocol(args.name, args.datasets, args.out, args.unknown_share, args.unknown_seed))
    )
    return 0


def add_commands(commands: argparse._SubParsersAction) -> None:
    demo = commands.add_parser("demo", help="the synthetic demo catalog").add_subparsers(
        dest="action", required=True
    )
    generate = demo.add_parser("generate", help="write a seeded synthetic catalog and labelled queries")
    generate.add_argument("--out", type=Path, required=True, help="output folder")
    generate.add_argument("--items", type=int, default=DemoConfig.items, help="number of catalog items")
    generate.add_argument("--seed", type=int, default=DemoConfig.seed, help="random seed")
    generate.add_argument(
        "--unknown-items",
        type=int,
        default=DemoConfig.unknown_items,
        help="items drawn but left out of the catalog (half in the training queries, half in the test)",
    )
    generate.set_defaults(func=_cmd_demo_generate)

    protocol = commands.add_parser("protocol", help="write CSVs for a development data set protocol")
    protocol.add_argument(
        "name", choices=["grocery", "grocery_packages", "coil100", "coil100_mv", "eth80"], help="protocol"
    )
    protocol.add_argument("--datasets", type=Path, default=Path("../shared/datasets"), help="datasets folder")
    protocol.add_argument("--out", type=Path, required=True, help="output folder for the CSVs")
    protocol.add_argument(
        "--unknown-share",
        type=float,
        default=0.0,
        help="leave this seeded share of the items out of the catalog; their calib and val queries "
        "(half the items each) must come back NOT_IN_CATALOG",
    )
    protocol.add_argument(
        "--unknown-seed",
        type=int,
        default=UNKNOWN_SEED,
        help="which items --unknown-share leaves out: repeat an evaluation over a few seeds to see how "
        "much its figures depend on the few unknown items",
    )
    protocol.set_defaults(func=_cmd_protocol)
