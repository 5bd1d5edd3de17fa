"""Re-index job steps around ``roboeye index build`` and ``roboeye gate train`` (mounted from a ConfigMap).

    publish.py clean   --staging /catalog/.staging
    publish.py promote --staging /catalog/.staging --root /catalog --keep 5

The build and the gate training publish into a staging root of their own, so the services, which
watch ``/catalog/CURRENT``, never load the gate-less version the build publishes first. ``promote``
verifies the staged version (every checksum), renames it into the root (same volume: atomic), points
``CURRENT`` at it, removes the staging root and prunes versions beyond the newest ``--keep``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from roboeye.bundle import publish, read_manifest, read_pointer, resolve_bundle


def clean(staging: Path) -> None:
    if staging.exists():
        print(f"removing {staging} left by an earlier run", flush=True)
        shutil.rmtree(staging)


def promote(staging: Path, root: Path, keep: int) -> str:
    bundle = resolve_bundle(staging)
    manifest = read_manifest(bundle)  # verifies every file's checksum
    if not manifest.data.get("gate"):  # `index build` writes "gate": null
        raise SystemExit(f"{bundle} has no gate: did `roboeye gate train` run?")
    version = bundle.name
    root.mkdir(parents=True, exist_ok=True)
    target = root / version
    if target.exists():
        raise SystemExit(f"{target} already exists: published versions are never replaced")
    bundle.rename(target)
    read_manifest(target)
    publish(root, version)
    print(f"published {version} in {root}", flush=True)
    shutil.rmtree(staging)
    prune(root, keep)
    return version


def prune(root: Path, keep: int) -> list[str]:
    """Remove the oldest version directories beyond ``keep`` (names sort by creation time); never CURRENT."""
    current = read_pointer(root).version
    versions = sorted(
        p.name
        for p in root.iterdir()
        if p.is_dir() and not p.name.startswith(".") and (p / "manifest.json").is_file()
    )
    removed = [v for v in versions[: max(len(versions) - keep, 0)] if v != current]
    for name in removed:
        shutil.rmtree(root / name)
        print(f"pruned {name}", flush=True)
    return removed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    steps = parser.add_subparsers(dest="step", required=True)
    step_clean = steps.add_parser("clean", help="remove a staging root left by a failed run")
    step_clean.add_argument("--staging", type=Path, required=True)
    step_promote = steps.add_parser("promote", help="verify, move into the root, publish, prune")
    step_promote.add_argument("--staging", type=Path, required=True)
    step_promote.add_argument("--root", type=Path, required=True)
    step_promote.add_argument("--keep", type=int, default=5, help="versions to keep (at least 2)")
    args = parser.parse_args(argv)
    if args.step == "clean":
        clean(args.staging)
    else:
        promote(args.staging, args.root, max(args.keep, 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
