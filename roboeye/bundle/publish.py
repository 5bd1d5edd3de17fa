"""Moving the pointers: publish a version, stage one for later, promote the staged one, prune.

``CURRENT`` names the version services load; ``STAGED`` a complete version that is
not served yet. A re-index stages the build, stages the calibrated version gate
training makes from it (the build's version, never served, is removed then), and
``promote`` publishes that one after checking every checksum, so services only ever
see calibrated versions. Every pointer is replaced by an atomic rename and pins the
sha256 of the manifest it names.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from roboeye.bundle.manifest import MANIFEST, Manifest
from roboeye.bundle.store import POINTER, STAGED, check_version_name, read_manifest, read_pointer
from roboeye.errors import BundleError
from roboeye.files import fsync_dir, sha256_file, write_atomic

MIN_KEEP = 2  # the published version and the one before it, to roll back to


def _point(root: Path, name: str, version: str, manifest_sha256: str) -> None:
    write_atomic(root / name, f"{version} {manifest_sha256}\n".encode())


def publish(root: Path, version: str) -> None:
    """Point ``root/CURRENT`` at a complete ``root/version`` (atomic rename), pinning its manifest hash."""
    check_version_name(version)
    manifest = root / version / MANIFEST
    if not manifest.is_file():
        raise BundleError(f"cannot publish {version}: {manifest} does not exist")
    _point(root, POINTER, version, sha256_file(manifest))


def staged_version_of(root: Path) -> str | None:
    return read_pointer(root, STAGED).version if (root / STAGED).is_file() else None


def stage(manifest: Manifest) -> None:
    """Point ``STAGED`` at a version just written in its root; the version it named before, if never
    published, is removed (nothing can reach it any more)."""
    root = manifest.directory.parent
    replaced = staged_version_of(root)
    _point(root, STAGED, manifest.version, _manifest_hash(manifest))
    if replaced and replaced != manifest.version and replaced != _current(root):
        shutil.rmtree(root / check_version_name(replaced), ignore_errors=True)


def release(manifest: Manifest, staged: bool) -> None:
    """Publish a version just written (``CURRENT``), or stage it for ``promote``."""
    if staged:
        stage(manifest)
    else:
        publish(manifest.directory.parent, manifest.version)


def promote(root: Path, keep: int | None = None) -> Manifest:
    """Publish the staged version: its pin and every checksum verified, refused without a gate (AUTO
    would never re-rank); ``STAGED`` is removed, then versions beyond the newest ``keep`` are pruned.
    A ``keep`` prune would refuse is refused before anything changes."""
    if keep is not None:
        _check_keep(keep)
    if staged_version_of(root) is None:
        raise BundleError(f"{root / STAGED} does not exist: nothing is staged (index build --stage)")
    manifest = read_manifest(root / STAGED)  # pin and every checksum
    if manifest.content.gate is None:
        raise BundleError(
            f"staged version {manifest.version} has no gate: run `roboeye gate train --bundle "
            f"{root / STAGED} --stage` before promoting it"
        )
    _point(root, POINTER, manifest.version, manifest.sha256)
    (root / STAGED).unlink()
    fsync_dir(root)
    if keep is not None:
        prune(root, keep)
    return manifest


def versions(root: Path) -> list[str]:
    """The version directories under ``root``, oldest first (names start with their UTC creation time)."""
    if not root.is_dir():
        raise BundleError(f"{root} is not a publish root: no such directory")
    return sorted(
        p.name
        for p in root.iterdir()
        if p.is_dir() and not p.name.startswith(".") and (p / MANIFEST).is_file()
    )


def prune(root: Path, keep: int) -> list[str]:
    """Remove the oldest versions beyond the newest ``keep``; never the published or the staged one."""
    _check_keep(keep)
    spared = {_current(root), staged_version_of(root)}
    listed = versions(root)
    removed = [v for v in listed[: max(len(listed) - keep, 0)] if v not in spared]
    for name in removed:
        shutil.rmtree(root / name)
    return removed


def clean(root: Path) -> list[str]:
    """Drop what an unfinished re-index left: the staged version (unless published) and its pointer,
    and staging directories of writes that never finished. Run it when nothing else writes to ``root``."""
    if not root.is_dir():
        return []
    removed = sorted(p.name for p in root.glob(".staging-*") if p.is_dir())
    for name in removed:
        shutil.rmtree(root / name)
    staged = staged_version_of(root)
    if staged is not None:
        if staged != _current(root) and (root / staged).is_dir():
            shutil.rmtree(root / check_version_name(staged))
            removed.append(staged)
        (root / STAGED).unlink()
        fsync_dir(root)
    return removed


def _check_keep(keep: int) -> None:
    if keep < MIN_KEEP:
        raise BundleError(f"keep at least {MIN_KEEP} versions (the published one and a rollback), got {keep}")


def _current(root: Path) -> str | None:
    return read_pointer(root).version if (root / POINTER).is_file() else None


def _manifest_hash(manifest: Manifest) -> str:
    return manifest.sha256 or sha256_file(manifest.directory / MANIFEST)
