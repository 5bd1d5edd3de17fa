"""Versioned index bundles: writing, atomic publishing, loading with validation.

A publish root holds one directory per version and a ``CURRENT`` file naming
the published one::

    ROOT/CURRENT                      "20261213T001500Z-3fa2c1"
    ROOT/20261213T001500Z-3fa2c1/     manifest.json, index.faiss, references.json, ...

A version directory is written under a temporary name, fsynced, renamed into
place, and only then named by ``CURRENT`` (itself replaced by rename). A
published directory is never modified; a new gate or catalog is a new version.
"""

from __future__ import annotations

import hashlib
import json
import os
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

MANIFEST = "manifest.json"
POINTER = "CURRENT"
FORMAT_VERSION = 1


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def new_version_name() -> str:
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + secrets.token_hex(3)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so a reader sees the old file or the whole new one, never a part."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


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
    staging = Path(tempfile.mkdtemp(dir=root, prefix=f".staging-{version}-"))
    try:
        yield staging, version
        for child in staging.iterdir():
            with open(child, "rb") as handle:
                os.fsync(handle.fileno())
        _fsync_dir(staging)
        os.rename(staging, root / version)
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def write_manifest(directory: Path, version: str, content: dict[str, Any]) -> dict[str, Any]:
    """Checksum every file already in ``directory`` and write the manifest last."""
    files = {
        p.name: {"sha256": sha256_file(p), "bytes": p.stat().st_size}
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
    """Point ``root/CURRENT`` at an already complete ``root/version`` (atomic rename)."""
    if not (root / version / MANIFEST).is_file():
        raise BundleError(f"cannot publish {version}: {root / version / MANIFEST} does not exist")
    write_atomic(root / POINTER, (version + "\n").encode())


def resolve_bundle(path: Path) -> Path:
    """Accept a bundle directory or a publish root; return the bundle directory."""
    if (path / POINTER).is_file():
        version = (path / POINTER).read_text().strip()
        if not version or "/" in version or version.startswith("."):
            raise BundleError(f"{path / POINTER} names an invalid version {version!r}")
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

    @property
    def version(self) -> str:
        return self.data["version"]

    def file(self, name: str) -> Path:
        if name not in self.data["files"]:
            raise BundleError(f"bundle {self.version} has no file {name!r}")
        return self.directory / name


def read_manifest(path: Path, verify_checksums: bool = True) -> Manifest:
    """Read and validate a bundle's manifest; with ``verify_checksums`` every file is re-hashed."""
    bundle = resolve_bundle(path)
    try:
        data = json.loads((bundle / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BundleError(f"cannot read {bundle / MANIFEST}: {exc}") from None
    if data.get("format_version") != FORMAT_VERSION:
        raise BundleError(
            f"{bundle} has bundle format {data.get('format_version')!r}, this build reads {FORMAT_VERSION}"
        )
    for key in ("version", "files", "embedder", "scorer", "dimension", "reference_count"):
        if key not in data:
            raise BundleError(f"{bundle / MANIFEST} lacks {key!r}")
    if verify_checksums:
        for name, meta in data["files"].items():
            file = bundle / name
            if not file.is_file():
                raise BundleError(f"bundle {data['version']} is incomplete: {name} is missing")
            if sha256_file(file) != meta["sha256"]:
                raise BundleError(f"bundle {data['version']}: checksum mismatch for {name}")
    return Manifest(bundle, data)
