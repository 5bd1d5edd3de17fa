"""Bundle versions on disk: staging, checksums, reading a version back with validation.

A publish root holds one directory per version and pointer files naming versions::

    ROOT/CURRENT                         "20261213T001500.250000Z-3fa2c1 <sha256 of its manifest.json>"
    ROOT/STAGED                          the same, for a version built but not yet published
    ROOT/20261213T001500.250000Z-3fa2c1/ manifest.json, index.faiss, references.json, ...

A version directory is written under a temporary name, fsynced, and renamed into
place (``write_version``); only then may a pointer name it (``roboeye.bundle.publish``).
A written directory is never modified; a new gate or catalog is a new version.

What a loaded bundle may be: its directory is named after its manifest's
version, it holds exactly the files its manifest lists (plain names, each
checksummed), and when reached through a pointer its manifest hashes to the
value the pointer pins, so a directory copied or rewritten after publishing
cannot pose as the published one. A one-line pointer (no hash, written before
pinning) is still read.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from roboeye.bundle.manifest import MANIFEST, Content, FileEntry, Manifest, check_file_name, parse_manifest
from roboeye.errors import BundleError
from roboeye.files import fsync_dir, sha256_file, write_atomic

POINTER = "CURRENT"  # the published version: what services load
STAGED = "STAGED"  # a version built (and calibrated) but not yet published: ``promote`` publishes it
POINTERS = (POINTER, STAGED)
VERSION_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_SHA256 = re.compile(r"[0-9a-f]{64}")
_MAX_POINTER_BYTES = 512
DIRECTORY_MODE = 0o755  # services may run under another uid than the indexer


def check_version_name(name: str) -> str:
    """``name`` if it is a plain version name (no path separators, no dot first), else BundleError."""
    if not VERSION_NAME.fullmatch(name):
        raise BundleError(
            "a version name is 1-128 letters, digits, '.', '_' or '-', starting with a letter or digit"
        )
    return name


def new_version_name() -> str:
    """The UTC time to the microsecond, then a random suffix: names sort in creation order (``prune``
    relies on it), also of versions made within one second."""
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ") + "-" + secrets.token_hex(3)


def check_publish_root(root: Path) -> Path:
    """``root`` unless it is itself a version (holds a manifest): versions go beside it, not in it."""
    if (root / MANIFEST).is_file():
        raise BundleError(
            f"{root} is a bundle version (it holds {MANIFEST}), not a publish root: "
            f"write to its publish root {root.parent} instead"
        )
    return root


@contextmanager
def staged_version(root: Path, version: str | None = None) -> Iterator[tuple[Path, str]]:
    """Yield a private staging directory; on success it is renamed to ``root/version`` (no pointer moves).

    On any error the staging directory is removed and nothing under ``root`` changes.
    """
    check_publish_root(root)
    root.mkdir(parents=True, exist_ok=True)
    version = version or new_version_name()
    if (root / version).exists():
        raise BundleError(
            f"version {version} already exists in {root}; published bundles are never rewritten"
        )
    check_version_name(version)
    staging = Path(tempfile.mkdtemp(dir=root, prefix=f".staging-{version}-"))
    try:
        staging.chmod(DIRECTORY_MODE)  # mkdtemp makes it 0700
        yield staging, version
        for child in staging.iterdir():
            with open(child, "rb") as handle:
                os.fsync(handle.fileno())
        fsync_dir(staging)
        os.rename(staging, root / version)
        fsync_dir(root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def share_file(source: Path, target: Path) -> None:
    """Written files are immutable, so a new version may share them by hard link (copy if it cannot)."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def write_manifest(
    directory: Path, version: str, content: Content, known: Mapping[str, FileEntry] | None = None
) -> Manifest:
    """Checksum every file already in ``directory`` and write the manifest last.

    ``known``: name -> the entry of a file shared from another version (``share_file``); its
    recorded checksum is reused rather than re-hashing gigabytes, and still verified on load.
    """
    known = known or {}
    files = {
        p.name: known[p.name] if p.name in known else FileEntry(sha256_file(p), p.stat().st_size)
        for p in sorted(directory.iterdir())
        if p.is_file() and p.name != MANIFEST
    }
    created = datetime.now(UTC).isoformat(timespec="seconds")
    manifest = Manifest(directory, version, created, content, files)
    write_atomic(directory / MANIFEST, json.dumps(manifest.as_json(), indent=2, sort_keys=True).encode())
    return manifest


def write_version(
    root: Path,
    content: Content,
    write_files: Callable[[Path], None],
    shared: Manifest | None = None,
    replaced: frozenset[str] = frozenset(),
    version: str | None = None,
) -> Manifest:
    """Write a complete version under ``root`` (no pointer moves): every file of ``shared`` but the
    ``replaced`` ones hard-linked with its recorded checksum, then ``write_files(directory)`` writes
    the rest, then the manifest."""
    with staged_version(root, version) as (staging, version):
        kept = {n: e for n, e in (shared.files if shared else {}).items() if n not in replaced}
        for name in kept:
            share_file(shared.directory / name, staging / name)
        write_files(staging)
        manifest = write_manifest(staging, version, content, known=kept)
    return Manifest(root / version, version, manifest.created_at, content, manifest.files)


@dataclass(frozen=True)
class Pointer:
    """What a pointer file says: a version and the sha256 of its manifest (None: unpinned)."""

    version: str
    manifest_sha256: str | None


def read_pointer(root: Path, name: str = POINTER) -> Pointer:
    """Parse ``root/name``; its content is never quoted back (it may be any file)."""
    path = root / name
    try:
        with open(path, "rb") as handle:
            raw = handle.read(_MAX_POINTER_BYTES + 1)
    except OSError as exc:
        raise BundleError(f"cannot read {path}: {exc.strerror}") from None
    try:
        fields = raw.decode("ascii").split() if len(raw) <= _MAX_POINTER_BYTES else []
    except UnicodeDecodeError:
        fields = []
    if not 1 <= len(fields) <= 2 or not VERSION_NAME.fullmatch(fields[0]):
        raise BundleError(f"{path} does not hold a version name (expected 'VERSION [SHA256]')")
    if len(fields) == 2 and not _SHA256.fullmatch(fields[1]):
        raise BundleError(f"{path} does not hold a manifest hash after the version name")
    return Pointer(fields[0], fields[1] if len(fields) == 2 else None)


def is_publish_root(path: Path) -> bool:
    return (path / POINTER).is_file()


def _pointer_file(path: Path) -> tuple[Path, str] | None:
    """(root, pointer name) when ``path`` is read through a pointer: a publish root or a pointer file."""
    if path.name in POINTERS and path.is_file():
        return path.parent, path.name
    return (path, POINTER) if is_publish_root(path) else None


def resolve_bundle(path: Path) -> Path:
    """Accept a bundle directory, a publish root (its CURRENT) or a pointer file; return the directory."""
    through = _pointer_file(path)
    if through is not None:
        root, name = through
        version = read_pointer(root, name).version
        bundle = root / version
        if not (bundle / MANIFEST).is_file():
            raise BundleError(f"{root / name} names {version}, which has no {MANIFEST}")
        return bundle
    if (path / MANIFEST).is_file():
        return path
    raise BundleError(f"{path} is neither an index bundle (no {MANIFEST}) nor a publish root (no {POINTER})")


def publish_root_of(bundle: Path) -> Path:
    """The root a bundle was written in (its parent), where sibling versions are written."""
    return bundle.parent


def read_manifest(path: Path | str, verify_checksums: bool = True) -> Manifest:
    """Read and validate a bundle's manifest; with ``verify_checksums`` every file is re-hashed.

    Through a pointer (a publish root, or ``ROOT/STAGED``), the manifest must hash to what it pins.
    """
    path = Path(path)
    bundle = resolve_bundle(path)
    through = _pointer_file(path)
    pinned = read_pointer(*through).manifest_sha256 if through else None
    try:
        raw = (bundle / MANIFEST).read_bytes()
        data = json.loads(raw)
    except (OSError, ValueError):
        raise BundleError(f"cannot read {bundle / MANIFEST}: not a readable JSON manifest") from None
    digest = hashlib.sha256(raw).hexdigest()
    if through and pinned is not None and digest != pinned:
        raise BundleError(
            f"{bundle / MANIFEST} does not match the hash {through[0] / through[1]} pins: "
            "the version directory was changed or replaced after publishing"
        )
    manifest = parse_manifest(data, bundle, digest)
    if manifest.version != bundle.name:
        raise BundleError(
            f"{bundle} holds manifest version {manifest.version[:80]!r}: "
            "a version directory must be named after its manifest version"
        )
    for name in manifest.files:
        check_file_name(name)
    unlisted = sorted(p.name for p in bundle.iterdir() if p.name != MANIFEST and p.name not in manifest.files)
    if unlisted:
        shown = ", ".join(repr(n[:80]) for n in unlisted[:5])
        raise BundleError(f"bundle {bundle.name} holds files its manifest does not list: {shown}")
    if verify_checksums:
        for name, entry in manifest.files.items():
            file = bundle / name
            if not file.is_file() or file.is_symlink():
                raise BundleError(f"bundle {manifest.version} is incomplete: {name} is missing")
            if sha256_file(file) != entry.sha256:
                raise BundleError(f"bundle {manifest.version}: checksum mismatch for {name}")
    return manifest
