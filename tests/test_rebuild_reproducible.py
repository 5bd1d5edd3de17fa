"""A catalog rebuilt on another CPU path (torch's other kernels, another thread count) makes the same
choices and gives the same answers; what it learned agrees within float tolerance (as the README says
under the roboeye command's bundle checksums)."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from rebuild_helpers import build
from shared_data import coil_subset

from indexer.csv_files import read_queries_csv
from indexer.evaluate import local_engine, run_queries
from roboeye.answers import RerankPolicy
from roboeye.bundle import Manifest, read_manifest

# Measured between torch's default and AVX2 kernels on 1 and 2 threads (and with OpenBLAS, oneDNN and
# MKL capped to older instruction sets): index vectors (unit rows) 2.5e-6, answer scores 3.6e-7, gate
# probabilities 3e-7, the manifest's fitted figures (gate losses, learned fusion coefficients) 6e-8
# relative; the VLAD codebook (k-means) and every choice were identical. About 10x margin:
VECTOR_ATOL = 2e-5
SCORE_ATOL = 5e-6
FIGURE_RTOL = 1e-5
CODEBOOK_ATOL = 1e-5  # float32 means of a few thousand descriptors; a flipped assignment moves one by ~0.1
# written bit for bit by any rebuild: decoded pixels and SIFT features (integer descriptors),
# and the CNN's ONNX forward (the exporter's bytes depend on the weights alone)
SAME_FILES = ("references.json", "reference_images.bin", "reference_features.npz", "cnn_features_96.onnx")


def _other_path() -> tuple[str, int]:
    """The kernels and thread count this process does not use."""
    kernels = "avx2" if torch.backends.cpu.get_cpu_capability() == "DEFAULT" else "default"
    return kernels, 1 if torch.get_num_threads() > 1 else 2


def _content(manifest: Manifest) -> dict:
    """What the manifest says, but what any rebuild changes (the parent version, the build time)."""
    content = asdict(manifest.content)
    content["index"].pop("build_seconds", None)
    content["gate"].pop("parent")
    return content


def _assert_alike(ours: object, theirs: object, where: str = "manifest") -> None:
    """Equal, but floats within FIGURE_RTOL (a fitted figure: losses, learned fusion coefficients)."""
    if isinstance(ours, dict) and isinstance(theirs, dict):
        assert ours.keys() == theirs.keys(), where
        for key in ours:
            _assert_alike(ours[key], theirs[key], f"{where}.{key}")
    elif isinstance(ours, list | tuple) and isinstance(theirs, list | tuple):
        assert len(ours) == len(theirs), where
        for i, (x, y) in enumerate(zip(ours, theirs, strict=True)):
            _assert_alike(x, y, f"{where}[{i}]")
    elif isinstance(ours, float) and isinstance(theirs, float):
        assert ours == pytest.approx(theirs, rel=FIGURE_RTOL, abs=FIGURE_RTOL), where
    else:
        assert ours == theirs, where


def test_a_rebuild_on_another_cpu_path_answers_alike(tmp_path: Path) -> None:
    # 4 items: 16 catalog images; the embedder learns from the 8 train photos, the gate from 12 others
    catalog, train, test = coil_subset(tmp_path / "coil", objects=4)
    kernels, threads = _other_path()
    env = {**os.environ, "ATEN_CPU_CAPABILITY": kernels, "OMP_NUM_THREADS": str(threads)}
    env["ROBOEYE_TEST_THREADS"] = str(threads)
    helper = Path(__file__).with_name("rebuild_helpers.py")
    args = [str(p) for p in (tmp_path / "b", catalog, train, test)]
    # one after the other: the OpenMP threads of two builds on the same cores mostly wait for each other
    subprocess.run([sys.executable, str(helper), *args], env=env, check=True, timeout=600)
    build(tmp_path / "a", catalog, train, test)
    a, b = read_manifest(tmp_path / "a"), read_manifest(tmp_path / "b")

    assert a.content.gate is not None and a.content.gate.kind == "learned"
    _assert_alike(_content(a), _content(b))  # K, fusion, gate threshold, index figures, configs, ...
    for name in SAME_FILES:
        assert a.files[name] == b.files[name], name
    codebooks = [np.load(m.directory / "vlad_codebook.npy") for m in (a, b)]
    np.testing.assert_allclose(codebooks[0], codebooks[1], rtol=0, atol=CODEBOOK_ATOL)

    engines = [local_engine(m.directory) for m in (a, b)]
    vectors = [e.catalog.index.vectors() for e in engines]
    np.testing.assert_allclose(vectors[0], vectors[1], rtol=0, atol=VECTOR_ATOL)
    queries = read_queries_csv(train)  # photos the gate did not learn from
    for policy in (RerankPolicy.NEVER, RerankPolicy.AUTO):
        ours, theirs = ([o.answer for o in run_queries(e.identify, queries, policy)] for e in engines)
        for x, y in zip(ours, theirs, strict=True):
            assert [m.item_id for m in x.matches] == [m.item_id for m in y.matches]
            assert (x.reranked, x.verdict) == (y.reranked, y.verdict)
            scores = [[m.score for m in answer.matches] for answer in (x, y)]
            np.testing.assert_allclose(scores[0], scores[1], rtol=0, atol=SCORE_ATOL)
            assert x.gate_probability == pytest.approx(y.gate_probability, abs=SCORE_ATOL)
