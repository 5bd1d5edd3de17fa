"""Hostile catalogs: the watcher on broken pointers, misnamed versions, unlisted or rewritten files,
staged versions."""

from __future__ import annotations

import json
import logging
import shutil
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import grpc
import numpy as np
import pytest
from bundle_helpers import GATE, tiny_content
from hostile_helpers import reload_counts, serving

from indexer.gate_train import publish_with_gate
from roboeye.bundle import (
    MANIFEST,
    POINTER,
    promote,
    publish,
    read_manifest,
    resolve_bundle,
    stage,
    staged_version,
    write_atomic,
    write_manifest,
)
from roboeye.errors import BundleError
from roboeye.gate import TrainedGate
from roboeye.identify import IdentifyCatalog, IdentifyEngine
from roboeye.rerank import RerankEngine
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.bundle_holder import BundleHolder
from services.embed_gate import server as embed_gate
from services.embed_gate.server import EmbedGateConfig
from services.embed_gate.server import create_server as create_embed_gate
from services.geometric_rerank import server as geometric_rerank

# -- 4. the catalog watcher -----------------------------------------------------------------------


def _wait_for(condition, seconds: float = 10.0) -> bool:
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        if condition():
            return True
        time.sleep(0.05)
    return False


def _new_version(root: Path) -> str:
    bundle = read_manifest(root)
    gate = TrainedGate.load(bundle.file("gate.pt"), bundle.content.dimension)
    return publish_with_gate(bundle, gate, {"note": "hostile"}).version


def test_the_watcher_survives_garbage_and_missing_versions_then_follows(root, tmp_path, caplog):
    root = shutil.copytree(root, tmp_path / "catalog")
    embed_gate = create_embed_gate(
        EmbedGateConfig(root, "127.0.0.1:1", watch_seconds=0.05, default_deadline_seconds=5)
    )
    try:
        published = resolve_bundle(root).name
        pointer = (root / POINTER).read_bytes()
        before = reload_counts("embed_gate")
        with caplog.at_level(logging.WARNING, logger="services.common.bundle_holder"):
            write_atomic(root / POINTER, b"\xff\xfe")
            assert _wait_for(lambda: reload_counts("embed_gate")["refused"] >= before["refused"] + 1)
            write_atomic(root / POINTER, b"missing-version\n")
            assert _wait_for(lambda: reload_counts("embed_gate")["refused"] >= before["refused"] + 2)
            time.sleep(0.3)  # several polls on the same broken pointer: counted once, not every poll
            assert reload_counts("embed_gate")["refused"] == before["refused"] + 2
        assert sum("refused" in r.getMessage() for r in caplog.records) >= 2
        assert serving(embed_gate.port)
        write_atomic(root / POINTER, pointer)
        new = _new_version(root)
        with grpc.insecure_channel(f"127.0.0.1:{embed_gate.port}") as channel:
            stub = pb_grpc.IdentifierStub(channel)
            assert _wait_for(
                lambda: stub.CatalogInfo(pb.CatalogInfoRequest(), timeout=5).catalog_version == new
            ), f"still serving {published}: the watcher died"
    finally:
        embed_gate.stop(0)


@dataclass
class _Served:
    manifest: object
    closed: bool = False

    def close(self) -> None:
        self.closed = True


def _tiny_root(tmp_path: Path, versions: list[str]) -> Path:
    for version in versions:
        with staged_version(tmp_path, version) as (staging, name):
            (staging / "index.faiss").write_bytes(version.encode())
            write_manifest(staging, name, tiny_content())
    publish(tmp_path, versions[0])
    return tmp_path


def test_a_misnamed_version_is_refused_once_not_reloaded_every_poll(tmp_path):
    root = _tiny_root(tmp_path, ["v1", "v2"])
    loads: list[_Served] = []

    def load(path: Path) -> _Served:
        loads.append(_Served(read_manifest(path)))
        return loads[-1]

    holder = BundleHolder("hostile", root, load)
    (root / "v2").rename(root / "v3")  # its manifest still says v2
    write_atomic(root / POINTER, b"v3\n")
    for _ in range(20):
        holder.poll()
    assert len(loads) == 1 and holder.version == "v1"


def test_a_replaced_catalog_of_the_same_version_is_closed(tmp_path):
    root = _tiny_root(tmp_path, ["v1"])
    loads: list[_Served] = []
    holder = BundleHolder("hostile", root, lambda p: loads.append(_Served(read_manifest(p))) or loads[-1])
    holder._install(_Served(read_manifest(root)))  # what a same-name reload used to leave behind
    assert loads[0].closed
    holder.close()


# -- 5. only checksummed files are loaded ---------------------------------------------------------


def test_a_codebook_removed_from_the_manifest_is_not_loaded(root, tmp_path):
    copy = tmp_path / "catalog"
    shutil.copytree(root, copy)
    bundle = resolve_bundle(copy)
    codebook = bundle / "vlad_codebook.npy"
    np.save(codebook, np.load(codebook)[::-1])  # reversed: changes answers
    data = json.loads((bundle / MANIFEST).read_text())
    del data["files"]["vlad_codebook.npy"]
    (bundle / MANIFEST).write_text(json.dumps(data))
    publish(copy, bundle.name)  # even re-pinned by someone who can write CURRENT
    with pytest.raises(BundleError, match="does not list: 'vlad_codebook.npy'"):
        IdentifyCatalog.load(copy)


def test_a_directory_rewritten_after_publishing_does_not_pass_the_pin(root, tmp_path):
    copy = tmp_path / "catalog"
    shutil.copytree(root, copy)
    bundle = resolve_bundle(copy)
    data = json.loads((bundle / MANIFEST).read_text())
    data["note"] = "rewritten"
    (bundle / MANIFEST).write_text(json.dumps(data))
    with pytest.raises(BundleError, match="does not match the hash"):
        IdentifyCatalog.load(copy)


# -- 7. staged versions ---------------------------------------------------------------------------


def test_the_watcher_serves_a_staged_version_only_once_promoted(tmp_path):
    root = _tiny_root(tmp_path, ["v1"])
    loads: list[_Served] = []
    holder = BundleHolder("hostile", root, lambda p: loads.append(_Served(read_manifest(p))) or loads[-1])
    with staged_version(root, "v2") as (staging, name):
        (staging / "index.faiss").write_bytes(b"v2")
        written = write_manifest(staging, name, tiny_content(gate=GATE))
    stage(replace(written, directory=root / "v2"))
    holder.poll()
    assert holder.version == "v1" and len(loads) == 1
    promote(root)
    holder.poll()
    assert holder.version == "v2" and [s.manifest.version for s in loads] == ["v1", "v2"]
    holder.close()


def test_a_catalog_refused_at_warm_up_leaves_no_batcher_thread_behind(root, monkeypatch):
    def out_of_memory(*args, **kwargs):
        raise MemoryError("warm-up")

    def batchers() -> int:
        return sum(t.name.endswith("-batcher") for t in threading.enumerate())

    before = batchers()
    monkeypatch.setattr(RerankEngine, "rerank", out_of_memory)
    monkeypatch.setattr(IdentifyEngine, "identify", out_of_memory)
    bundle = resolve_bundle(root)
    with pytest.raises(MemoryError):
        geometric_rerank._load(bundle, geometric_rerank.RerankConfig(root))
    with pytest.raises(MemoryError):
        embed_gate._load(bundle, EmbedGateConfig(root, reranker="127.0.0.1:1"), reranker=None)
    assert batchers() == before  # the watcher retries a refused version every minute
