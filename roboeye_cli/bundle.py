"""``roboeye bundle promote|prune|clean``: the pointers of a publish root (``roboeye.bundle.publish``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _cmd_promote(args: argparse.Namespace) -> int:
    from roboeye.bundle import promote

    manifest = promote(args.root, args.keep)
    print(f"published {manifest.version} in {args.root}")
    return 0


def _cmd_prune(args: argparse.Namespace) -> int:
    from roboeye.bundle import prune

    for name in prune(args.root, args.keep):
        print(f"pruned {name}")
    return 0


def _cmd_clean(args: argparse.Namespace) -> int:
    from roboeye.bundle import clean

    for name in clean(args.root):
        print(f"removed {name}, left by an unfinished run")
    return 0


def add_commands(commands: argparse._SubParsersAction) -> None:
    from roboeye.bundle.publish import MIN_KEEP

    bundle = commands.add_parser("bundle", help="publish, prune and clean bundle versions").add_subparsers(
        dest="action", required=True
    )
    promote = bundle.add_parser(
        "promote",
        help="publish ROOT/STAGED: verify its pin and every checksum, refuse it without a gate, switch "
        "ROOT/CURRENT atomically",
    )
    promote.add_argument(
        "--keep", type=int, help=f"then prune all but the newest KEEP versions (at least {MIN_KEEP})"
    )
    prune = bundle.add_parser(
        "prune", help="remove the oldest versions beyond the newest KEEP (never the published or staged one)"
    )
    prune.add_argument("--keep", type=int, required=True, help=f"versions to keep (at least {MIN_KEEP})")
    clean = bundle.add_parser(
        "clean",
        help="remove what an unfinished re-index left: the staged version and unfinished writes "
        "(run it when nothing else writes to ROOT)",
    )
    for sub, func in ((promote, _cmd_promote), (prune, _cmd_prune), (clean, _cmd_clean)):
        sub.add_argument("root", type=Path, metavar="ROOT", help="publish root")
        sub.set_defaults(func=func)
