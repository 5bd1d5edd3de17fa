"""Versioned index bundles: the typed manifest (``manifest``), versions on disk with their checksums
(``store``) and the pointers that publish them (``publish``)."""

from roboeye.bundle.manifest import (
    FORMAT_VERSION,
    MANIFEST,
    Backend,
    Changes,
    Content,
    Embedder,
    FileEntry,
    Fit,
    GateRecord,
    Manifest,
    Rerank,
    Text,
    check_file_name,
    migrate_v1,
    parse_manifest,
)
from roboeye.bundle.publish import clean, promote, prune, publish, release, stage, staged_version_of, versions
from roboeye.bundle.store import (
    POINTER,
    STAGED,
    Pointer,
    check_version_name,
    is_publish_root,
    new_version_name,
    publish_root_of,
    read_manifest,
    read_pointer,
    resolve_bundle,
    share_file,
    staged_version,
    write_manifest,
    write_version,
)
from roboeye.files import sha256_file, write_atomic

__all__ = [
    "FORMAT_VERSION", "MANIFEST", "POINTER", "STAGED", "Backend", "Changes", "Content", "Embedder",
    "FileEntry", "Fit", "GateRecord", "Manifest", "Pointer", "Rerank", "Text", "check_file_name",
    "check_version_name", "clean", "is_publish_root", "migrate_v1", "new_version_name", "parse_manifest",
    "promote", "prune", "publish", "publish_root_of", "read_manifest", "read_pointer", "release",
    "resolve_bundle", "sha256_file", "share_file", "stage", "staged_version", "staged_version_of", "versions",
    "write_atomic", "write_manifest", "write_version",
]  # fmt: skip
