import json

import pytest

from roboeye.bundle import (
    MANIFEST,
    POINTER,
    publish,
    read_manifest,
    resolve_bundle,
    staged_version,
    write_atomic,
    write_manifest,
)
from roboeye.errors import BundleError

CONTENT = {"embedder": {}, "scorer": {}, "dimension": 4, "reference_count": 1}


def _make_version(root, version, payload=b"data"):
    with staged_version(root, version) as (staging, name):
        (staging / "index.faiss").write_bytes(payload)
        write_manifest(staging, name, CONTENT)
    return root / version


def test_publish_and_resolve(tmp_path):
    _make_version(tmp_path, "v1")
    publish(tmp_path, "v1")
    assert resolve_bundle(tmp_path) == tmp_path / "v1"
    assert resolve_bundle(tmp_path / "v1") == tmp_path / "v1"
    manifest = read_manifest(tmp_path)
    assert manifest.version == "v1"
    assert manifest.data["files"]["index.faiss"]["bytes"] == 4


def test_failed_build_leaves_nothing_behind(tmp_path):
    _make_version(tmp_path, "v1")
    publish(tmp_path, "v1")
    with pytest.raises(RuntimeError):
        with staged_version(tmp_path, "v2") as (staging, _):
            (staging / "index.faiss").write_bytes(b"partial")
            raise RuntimeError("killed")
    assert sorted(p.name for p in tmp_path.iterdir()) == [POINTER, "v1"]
    assert resolve_bundle(tmp_path) == tmp_path / "v1"


def test_a_published_version_is_never_rewritten(tmp_path):
    _make_version(tmp_path, "v1")
    with pytest.raises(BundleError, match="never rewritten"):
        _make_version(tmp_path, "v1", b"other")


def test_checksum_mismatch_is_detected(tmp_path):
    bundle = _make_version(tmp_path, "v1")
    (bundle / "index.faiss").write_bytes(b"tampered")
    with pytest.raises(BundleError, match="checksum mismatch for index.faiss"):
        read_manifest(bundle)


def test_missing_file_is_detected(tmp_path):
    bundle = _make_version(tmp_path, "v1")
    (bundle / "index.faiss").unlink()
    with pytest.raises(BundleError, match="incomplete: index.faiss is missing"):
        read_manifest(bundle)


def test_pointer_to_missing_version_and_garbage_paths(tmp_path):
    write_atomic(tmp_path / POINTER, b"nope\n")
    with pytest.raises(BundleError, match="names nope"):
        resolve_bundle(tmp_path)
    write_atomic(tmp_path / POINTER, b"../etc\n")
    with pytest.raises(BundleError, match="invalid version"):
        resolve_bundle(tmp_path)
    with pytest.raises(BundleError, match="neither an index bundle"):
        resolve_bundle(tmp_path / "v1")


def test_publish_refuses_an_incomplete_version(tmp_path):
    (tmp_path / "v9").mkdir()
    with pytest.raises(BundleError, match="does not exist"):
        publish(tmp_path, "v9")


def test_manifest_with_wrong_format_version_is_refused(tmp_path):
    bundle = _make_version(tmp_path, "v1")
    data = json.loads((bundle / MANIFEST).read_text())
    data["format_version"] = 99
    (bundle / MANIFEST).write_text(json.dumps(data))
    with pytest.raises(BundleError, match="format 99"):
        read_manifest(bundle)
