import hashlib
import json
import os
import stat

import numpy as np
import pytest
from bundle_helpers import GATE, tiny_content

from roboeye.bundle import (
    MANIFEST,
    POINTER,
    STAGED,
    Pointer,
    clean,
    promote,
    prune,
    publish,
    read_manifest,
    read_pointer,
    resolve_bundle,
    stage,
    staged_version,
    versions,
    write_atomic,
    write_manifest,
)
from roboeye.bundle.manifest import FileEntry
from roboeye.errors import BundleError

CONTENT = tiny_content()


def _make_version(root, version, payload=b"data", content=CONTENT):
    with staged_version(root, version) as (staging, name):
        (staging / "index.faiss").write_bytes(payload)
        write_manifest(staging, name, content)
    return root / version


def test_publish_and_resolve(tmp_path):
    _make_version(tmp_path, "v1")
    publish(tmp_path, "v1")
    assert resolve_bundle(tmp_path) == tmp_path / "v1"
    assert resolve_bundle(tmp_path / "v1") == tmp_path / "v1"
    manifest = read_manifest(tmp_path)
    assert manifest.version == "v1" and read_manifest(str(tmp_path)).version == "v1"
    assert manifest.files["index.faiss"] == FileEntry(hashlib.sha256(b"data").hexdigest(), 4)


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


def test_a_version_is_never_written_inside_a_version(tmp_path, coil_protocol):
    from indexer.build import build_bundle
    from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer

    bundle = _make_version(tmp_path, "v1")
    publish(tmp_path, "v1")
    with pytest.raises(BundleError, match=r"v1 is a bundle version \(it holds manifest.json\)"):
        _make_version(bundle, "v2")
    said, embedder = [], RootSiftVladEmbedder()
    with pytest.raises(BundleError, match=f"write to its publish root {tmp_path} instead"):
        build_bundle(coil_protocol[0], bundle, embedder, SiftRansacScorer(), progress=said.append)
    assert said == []  # refused before any image was read
    assert sorted(p.name for p in bundle.iterdir()) == ["index.faiss", MANIFEST]
    assert read_manifest(tmp_path).version == "v1"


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


# -- the typed manifest and format 1 ---------------------------------------------------------------


def _rewrite(bundle, change):
    data = json.loads((bundle / MANIFEST).read_text())
    change(data)
    (bundle / MANIFEST).write_text(json.dumps(data))


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.pop("dimension"), "lacks 'dimension'"),
        (lambda d: d.update(dimension="4"), "dimension is str, expected int"),
        (lambda d: d.update(colour=1), r"unknown keys \['colour'\]; known: \["),
        (lambda d: d["rerank"].update(pool_size=True), "rerank: pool_size is bool"),
        (lambda d: d["rerank"].update(pool_margin="0.1"), "rerank: pool_margin is str"),
        (lambda d: d["rerank"].update(pool_margin=-0.1), "pool_margin must be >= 0, got -0.1"),
        (lambda d: d.update(gate={"kind": "coin", "parent": "", "stats": {}, "training": {}}), "kind 'coin'"),
        (lambda d: d["embedder"].update(fitted_on_queries=[1]), "not a list of str"),
        (lambda d: d["files"].update({"x.bin": {"sha256": "0" * 64}}), "files.x.bin lacks 'bytes'"),
    ],
)
def test_a_manifest_that_breaks_the_schema_names_the_key(tmp_path, change, message):
    bundle = _make_version(tmp_path, "v1")
    _rewrite(bundle, change)
    with pytest.raises(BundleError, match=message):
        read_manifest(bundle, verify_checksums=False)


def test_an_early_format_1_manifest_reads_with_what_its_readers_assumed(tmp_path):
    """Format 1 before index kinds, fusion kinds, fits and training queries: the migration fills them."""
    bundle = _make_version(tmp_path, "v1")

    def to_early_format_1(data):
        for key in ("index", "fit", "changes_since_fit", "built_with", "confidence", "update"):
            data.pop(key)
        data["embedder"].pop("fitted_on_queries")
        data.update(format_version=1, rerank={"pool_size": 8, "fusion_weight": 0.25})
        data["gate"] = {"threshold": 0.4, "stats": {"epochs_run": 3}, "training": {"queries": 9}}

    _rewrite(bundle, to_early_format_1)
    content = read_manifest(bundle).content
    assert content.index == {"kind": "exact"} and content.fit.reference_count == 1
    assert content.changes_since_fit.added_references == 0 and content.embedder.fitted_on_queries == ()
    assert content.rerank.fusion == {"kind": "linear", "weight": 0.25} and content.rerank.pool_size == 8
    assert (content.gate.kind, content.gate.threshold, content.gate.training) == (
        "learned",
        0.4,
        {"queries": 9},
    )
    assert content.gate.parent == "" and content.confidence is None


def _as_format_1(data):
    """The layout main wrote before the typed manifest (git show a4968d5:indexer/gate_train.py): no gate
    kind, a margin rule as its own block, no confidence key without a calibrator, no update key."""
    gate = data["gate"]
    kind, max_margin = gate.pop("kind"), gate.pop("max_margin")
    if kind == "margin_rule":
        gate.pop("threshold")
        gate["margin_rule"] = {"max_margin": max_margin}
    for key in ("confidence", "update"):
        if data[key] is None:
            data.pop(key)
    data["format_version"] = 1


def test_a_calibrated_bundle_written_in_format_1_loads_as_it_was_built(coil_root, tmp_path):
    import shutil

    from roboeye.identify import IdentifyCatalog

    copy = tmp_path / "root"
    shutil.copytree(coil_root, copy)
    bundle = resolve_bundle(copy)
    _rewrite(bundle, _as_format_1)
    assert json.loads((bundle / MANIFEST).read_text())["gate"]["threshold"] is not None  # a learned gate
    publish(copy, bundle.name)  # re-pin the rewritten manifest
    old, new = IdentifyCatalog.load(copy), IdentifyCatalog.load(coil_root)
    assert old.manifest.content == new.manifest.content
    assert (old.fusion, old.pool_size, old.gate.threshold) == (new.fusion, new.pool_size, new.gate.threshold)
    vector = new.index.vectors(np.arange(1))[0]
    assert old.stage_one(vector, 8).ref_ids.tolist() == new.stage_one(vector, 8).ref_ids.tolist()


def test_a_margin_rule_survives_the_round_trip_through_format_1(tmp_path):
    bundle = _make_version(tmp_path, "v1", content=tiny_content(gate=GATE))
    _rewrite(bundle, _as_format_1)
    assert json.loads((bundle / MANIFEST).read_text())["gate"]["margin_rule"] == {"max_margin": 0.01}
    assert read_manifest(bundle).content.gate == GATE


# -- staging, promote, prune, clean ----------------------------------------------------------------


def _stage(root, version, gate=None):
    stage(read_manifest(_make_version(root, version, content=tiny_content(gate=gate))))


def test_a_staged_version_is_not_served_until_promoted(tmp_path):
    _make_version(tmp_path, "v1", content=tiny_content(gate=GATE))
    publish(tmp_path, "v1")
    _stage(tmp_path, "v2")  # the build: no gate yet
    assert resolve_bundle(tmp_path).name == "v1" and resolve_bundle(tmp_path / STAGED).name == "v2"
    with pytest.raises(BundleError, match="v2 has no gate: run `roboeye gate train"):
        promote(tmp_path)
    _stage(tmp_path, "v3", GATE)  # the gate training: the never-served build version goes
    assert not (tmp_path / "v2").exists() and resolve_bundle(tmp_path).name == "v1"
    assert promote(tmp_path).version == "v3"
    assert read_manifest(tmp_path).version == "v3" and not (tmp_path / STAGED).exists()
    with pytest.raises(BundleError, match="nothing is staged"):
        promote(tmp_path)


def test_promote_refuses_a_bad_keep_before_anything_changes(tmp_path):
    _make_version(tmp_path, "v1", content=tiny_content(gate=GATE))
    publish(tmp_path, "v1")
    _stage(tmp_path, "v2", GATE)
    with pytest.raises(BundleError, match="keep at least 2"):
        promote(tmp_path, keep=1)
    assert resolve_bundle(tmp_path).name == "v1" and resolve_bundle(tmp_path / STAGED).name == "v2"
    assert promote(tmp_path, keep=2).version == "v2"


def test_promote_refuses_a_staged_version_changed_after_staging(tmp_path):
    _stage(tmp_path, "v1", GATE)
    (tmp_path / "v1" / "index.faiss").write_bytes(b"late")
    with pytest.raises(BundleError, match="checksum mismatch"):
        promote(tmp_path)
    assert not (tmp_path / POINTER).exists()


def test_prune_keeps_the_newest_and_never_the_served_or_staged_ones(tmp_path):
    for version in ("v1", "v2", "v3", "v4"):
        _make_version(tmp_path, version)
    publish(tmp_path, "v1")  # rolled back to the oldest
    _stage(tmp_path, "v5")
    assert prune(tmp_path, keep=2) == ["v2", "v3"]
    assert versions(tmp_path) == ["v1", "v4", "v5"]
    with pytest.raises(BundleError, match="keep at least 2"):
        prune(tmp_path, keep=1)
    with pytest.raises(BundleError, match="no such directory"):
        prune(tmp_path / "absent", keep=2)


def test_versions_made_within_one_second_are_pruned_oldest_first(tmp_path):
    made = []
    for _ in range(12):  # well within a second: the names' time alone orders them
        with staged_version(tmp_path) as (staging, name):
            (staging / "index.faiss").write_bytes(b"data")
            write_manifest(staging, name, CONTENT)
        made.append(name)
    assert versions(tmp_path) == made
    publish(tmp_path, made[-1])
    prune(tmp_path, keep=2)
    assert versions(tmp_path) == made[-2:]  # the published one and its rollback


def test_clean_drops_what_an_unfinished_reindex_left(tmp_path):
    _make_version(tmp_path, "v1", content=tiny_content(gate=GATE))
    publish(tmp_path, "v1")
    _stage(tmp_path, "v2")
    (tmp_path / ".staging-v3-abc").mkdir()  # a write killed before its rename
    assert clean(tmp_path) == [".staging-v3-abc", "v2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [POINTER, "v1"]
    assert clean(tmp_path) == [] and clean(tmp_path / "absent") == []
