import hashlib
import json
import os
import stat

import pytest

from roboeye.bundle import (
    MANIFEST,
    POINTER,
    Pointer,
    publish,
    read_manifest,
    read_pointer,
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
    with pytest.raises(BundleError, match="does not hold a version name"):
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


def test_the_pointer_pins_the_manifest_hash(tmp_path):
    bundle = _make_version(tmp_path, "v1")
    publish(tmp_path, "v1")
    pointer = read_pointer(tmp_path)
    assert pointer == Pointer("v1", hashlib.sha256((bundle / MANIFEST).read_bytes()).hexdigest())
    assert read_manifest(tmp_path).sha256 == pointer.manifest_sha256


def test_a_rewritten_published_directory_is_refused_through_the_pointer(tmp_path):
    bundle = _make_version(tmp_path, "v1")
    publish(tmp_path, "v1")
    # Rebuilt in place with the same version name and correct checksums: only the pin tells.
    (bundle / "index.faiss").write_bytes(b"forged")
    write_manifest(bundle, "v1", CONTENT)
    with pytest.raises(BundleError, match="does not match the hash"):
        read_manifest(tmp_path)


def test_an_old_one_line_pointer_is_still_read(tmp_path):
    _make_version(tmp_path, "v1")
    write_atomic(tmp_path / POINTER, b"v1\n")
    assert read_pointer(tmp_path) == Pointer("v1", None)
    assert read_manifest(tmp_path).version == "v1"


@pytest.mark.parametrize(
    "content", [b"\xff\xfe", b"db-password=hunter2", b"v1 nothex", b"v1 " + b"a" * 64 + b" extra", b"x" * 600]
)
def test_a_garbage_pointer_is_refused_without_echoing_it(tmp_path, content):
    _make_version(tmp_path, "v1")
    write_atomic(tmp_path / POINTER, content)
    with pytest.raises(BundleError) as error:
        resolve_bundle(tmp_path)
    assert "hunter2" not in str(error.value) and "nothex" not in str(error.value)


def test_a_directory_named_unlike_its_manifest_version_is_refused(tmp_path):
    bundle = _make_version(tmp_path, "v1")
    os.rename(bundle, tmp_path / "v2")
    with pytest.raises(BundleError, match="named after its manifest version"):
        read_manifest(tmp_path / "v2")


@pytest.mark.parametrize("name", ["../outside.bin", "/etc/passwd", "sub/index.faiss", "a\\b", ".hidden"])
def test_manifest_file_names_must_be_plain(tmp_path, name):
    bundle = _make_version(tmp_path, "v1")
    data = json.loads((bundle / MANIFEST).read_text())
    data["files"][name] = {"sha256": "0" * 64, "bytes": 1}
    (bundle / MANIFEST).write_text(json.dumps(data))
    with pytest.raises(BundleError, match="invalid file name"):
        read_manifest(bundle, verify_checksums=False)


def test_a_file_the_manifest_does_not_list_is_refused(tmp_path):
    bundle = _make_version(tmp_path, "v1")
    (bundle / "vlad_codebook.npy").write_bytes(b"reversed")
    with pytest.raises(BundleError, match="does not list: 'vlad_codebook.npy'"):
        read_manifest(bundle)


def test_published_files_are_readable_by_other_users(tmp_path):
    bundle = _make_version(tmp_path, "v1")
    publish(tmp_path, "v1")
    assert stat.S_IMODE(bundle.stat().st_mode) == 0o755
    assert stat.S_IMODE((bundle / MANIFEST).stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / POINTER).stat().st_mode) == 0o644
