"""Versioned index bundles: writing, atomic publishing, loading with validation.

A publish root holds one directory per version and a ``CURRENT`` file naming
the published one::

    ROOT/CURRENT                      "20261213T001500Z-3fa2c1 <sha256 of its manifest.json>"
    ROOT/20261213T001500Z-3fa2c1/     manifest.json, index.faiss, references.json, ...

A version directory is written under a temporary name, fsynced, renamed into
place, and only then named by ``CURRENT`` (itself replaced by rename). A
published directory is never modified; a new gate or catalog is a new version.

What a loaded bundle may be: its directory is named after its manifest's
version, it holds exactly the files its manifest lists (plain names, each
checksummed), and when reached through ``CURRENT`` its manifest hashes to the
value ``CURRENT`` pins, so a directory copied or rewritten after publishing
cannot pose as the published one. A one-line ``CURRENT`` (no hash, written
before pinning) is still read.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from roboeye.errors import BundleError
from roboeye.files import fsync_dir, write_atomic

MANIFEST = "manifest.json"
POINTER = "CURRENT"
FORMAT_VERSION = 1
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


def check_file_name(name: str) -> str:
    """A manifest entry must be a plain file name inside the bundle: no '/', '\\', '..' or absolute path."""
    if not name or "/" in name or "\\" in name or ".." in name or name.startswith(".") or name == MANIFEST:
        raise BundleError(f"manifest lists an invalid file name {name[:80]!r}: plain names only")
    return name


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def new_version_name() -> str:
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + secrets.token_hex(3)


@contextmanager
def staged_version(root: Path, version: str | None = None) -> Iterator[tuple[Path, str]]:
    """Yield a private staging directory; on success it is renamed to ``root/version`` (not yet published).

    On any error the staging directory is removed and nothing under ``root`` changes.
    """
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
    """Published files are immutable, so a new version may share them by hard link (copy if it cannot)."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def write_manifest(
    directory: Path, version: str, content: dict[str, Any], known: dict[str, dict] | None = None
) -> dict[str, Any]:
    """Checksum every file already in ``directory`` and write the manifest last.

    ``known``: name -> the manifest entry of a file shared from a published version (``share_file``);
    its recorded checksum is reused rather than re-hashing gigabytes, and still verified on load.
    """
    known = known or {}
    files = {
        p.name: dict(known[p.name])
        if p.name in known
        else {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        for p in sorted(directory.iterdir())
        if p.is_file() and p.name != MANIFEST
    }
    manifest = {
        "format_version": FORMAT_VERSION,
        "version": version,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        **content,
        "files": files,
    }
    write_atomic(directory / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True).encode())
    return manifest


def publish(root: Path, version: str) -> None:
    """Point ``root/CURRENT`` at a complete ``root/version`` (atomic rename), pinning its manifest hash."""
    check_version_name(version)
    manifest = root / version / MANIFEST
    if not manifest.is_file():
        raise BundleError(f"cannot publish {version}: {manifest} does not exist")
    write_atomic(root / POINTER, f"{version} {sha256_file(manifest)}\n".encode())


@dataclass(frozen=True)
class Pointer:
    """What ``CURRENT`` says: the published version and the sha256 of its manifest (None: unpinned)."""

    version: str
    manifest_sha256: str | None


def read_pointer(root: Path) -> Pointer:
    """Parse ``root/CURRENT``; its content is never quoted back (it may be any file)."""
    path = root / POINTER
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


def resolve_bundle(path: Path) -> Path:
    """Accept a bundle directory or a publish root; return the bundle directory."""
    if is_publish_root(path):
        version = read_pointer(path).version
        bundle = path / version
        if not (bundle / MANIFEST).is_file():
            raise BundleError(f"{path / POINTER} names {version}, which has no {MANIFEST}")
        return bundle
    if (path / MANIFEST).is_file():
        return path
    raise BundleError(f"{path} is neither an index bundle (no {MANIFEST}) nor a publish root (no {POINTER})")


def publish_root_of(bundle: Path) -> Path:
    """The root a bundle was published in (its parent), where sibling versions are written."""
    return bundle.parent


@dataclass(frozen=True)
class Manifest:
    directory: Path
    data: dict[str, Any]
    sha256: str = ""  # of manifest.json as read

    @property
    def version(self) -> str:
        return self.data["version"]

    def file(self, name: str) -> Path:
        if name not in self.data["files"]:
            raise BundleError(f"bundle {self.version} has no file {name!r}")
        return self.directory / check_file_name(name)


def read_manifest(path: Path, verify_checksums: bool = True) -> Manifest:
    """Read and validate a bundle's manifest; with ``verify_checksums`` every file is re-hashed.

    Through a publish root, the manifest must hash to what ``CURRENT`` pins.
    """
    bundle = resolve_bundle(path)
    pinned = read_pointer(path).manifest_sha256 if is_publish_root(path) else None
    try:
        raw = (bundle / MANIFEST).read_bytes()
        data = json.loads(raw)
    except (OSError, ValueError):
        raise BundleError(f"cannot read {bundle / MANIFEST}: not a readable JSON manifest") from None
    digest = hashlib.sha256(raw).hexdigest()
    if pinned is not None and digest != pinned:
        raise BundleError(
            f"{bundle / MANIFEST} does not match the hash {path / POINTER} pins: "
            "the version directory was changed or replaced after publishing"
        )
    if not isinstance(data, dict):
        raise BundleError(f"{bundle / MANIFEST} is not a JSON object")
    if data.get("format_version") != FORMAT_VERSION:
        raise BundleError(
            f"{bundle} has bundle format {data.get('format_version')!r}, this build reads {FORMAT_VERSION}"
        )
    for key in ("version", "files", "embedder", "scorer", "dimension", "reference_count"):
        if key not in data:
            raise BundleError(f"{bundle / MANIFEST} lacks {key!r}")
    if data["version"] != bundle.name:
        raise BundleError(
            f"{bundle} holds manifest version {str(data['version'])[:80]!r}: "
            "a version directory must be named after its manifest version"
        )
    files = data["files"]
    for name in files:
        check_file_name(name)
    unlisted = sorted(p.name for p in bundle.iterdir() if p.name != MANIFEST and p.name not in files)
    if unlisted:
        shown = ", ".join(repr(n[:80]) for n in unlisted[:5])
        raise BundleError(f"bundle {bundle.name} holds files its manifest does not list: {shown}")
    if verify_checksums:
        for name, meta in files.items():
            file = bundle / name
            if not file.is_file() or file.is_symlink():
                raise BundleError(f"bundle {data['version']} is incomplete: {name} is missing")
            if sha256_file(file) != meta["sha256"]:
                raise BundleError(f"bundle {data['version']}: checksum mismatch for {name}")
    return Manifest(bundle, data, digest)
