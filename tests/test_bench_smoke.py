"""Every benchmark in bench/ runs at its tiny scale and reports the figures it promises.

``python -m bench.run --tiny`` runs each benchmark of ``make bench`` on synthetic demo photos
(``bench.common.Scale``), so a refactor that breaks one fails here, not at the next ``make bench``;
the two deep-model speed scripts run their random-weight tiny variants. The figures measure
nothing at this size: only that each is there and a finite number is checked.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# OMP_WAIT_POLICY=PASSIVE changes no figure's meaning: on a busy 2-core machine OpenMP threads that
# spin made torch 50x slower (see the Makefile's test-numerics)
ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "ROBOEYE_BENCH_THREADS": "2"}

# section -> the figures (dotted paths into latest.json) it promises
PROMISED = {
    "pipeline": [
        "auto_over_never",
        "always_over_never",
        "fire_rate",
        "grpc.auto.recall@1",
        "grpc.auto.words_read_rate",
        "bundle.pool_size",
    ],
    "pipeline_eth80": ["auto_over_never", "always_over_never", "fire_rate", "in_process.never.recall@1"],
    "shared_features": ["features_over_views", "views_only.median_s", "views_+_features.median_s"],
    "grpc": ["*.overhead_s", "*.difference_of_medians_s", "*.grpc.median_s"],  # keyed by view size
    "grpc_overhead": ["overhead_s", "layers.bare.median_s", "pieces_s.request: parse (server)"],
    "batching": ["embed_gate/on_over_off.c4", "geometric_rerank/on_over_off.c4"],
    "torch_threads": ["threads_1.embed_median_s", "threads_2.embed_median_s"],
    "stage_one": ["rootsift_vlad.s_per_photo"]
    + [f"{b} ({r}).over_base" for b in ("cnn", "cnn_vlad") for r in ("onnxruntime", "torch")],
    "rerank": ["stage_one_s"]
    + [
        f"K{k}.{key}"
        for k in (4, 8, 16, 32)
        for key in (
            "stored_s_per_pair",
            "both_sides_over_stored",
            "fired_over_stage_one",
        )
    ]
    + [f"K32_margin_{m}.{key}" for m in ("0_05", "0_3") for key in ("references", "fired_over_stage_one")],
    "text_read": [
        "read, det_side 736.over_base",
        "read in the item's region, det_side 736.over_base",
        "score words, 8-item pool.s_per_photo",
    ],
    "catalogs": [
        "index_1000.ratios.qps_batch1",
        "index_1000.ivfpq.recall@16",
        "incremental.speedup",
        # without roboeye[ray] the benchmark says it skipped the Ray build
        *(["ray_build.ray_over_single"] if importlib.util.find_spec("ray") else []),
    ],
    "search": [
        "synthetic_2000.ivfpq_rerank.speedup_batch1_over_exact",
        "synthetic_2000.hnsw.recall@16",
        "real_coil100_vlad.exact.qps_batch1",
        "container.container_100.latency_ms",
    ],
}


def _check_figures(value: object, path: str, where: str) -> None:
    """The figure at dotted ``path`` under ``value`` is a finite number (``*``: under every key)."""
    if not path:
        assert isinstance(value, (int, float)) and math.isfinite(value), f"{where} = {value!r}"
        return
    key, _, rest = path.partition(".")
    assert isinstance(value, dict) and value, f"{where}: no figures under it"
    if key == "*":
        for name, child in value.items():
            _check_figures(child, rest, f"{where}.{name}")
    else:
        assert key in value, f"{where}: no {key!r} (has {sorted(value)[:8]})"
        _check_figures(value[key], rest, f"{where}.{key}")


def _run(args: list[str], timeout: float) -> str:
    done = subprocess.run(
        [sys.executable, *args], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, f"{' '.join(args)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-5000:]}"
    return done.stdout


def test_every_benchmark_reports_its_figures(tmp_path: Path) -> None:
    stdout = _run(["-m", "bench.run", "--tiny", "--results", str(tmp_path), "--only", *PROMISED], 600)
    report = json.loads((tmp_path / "latest.json").read_text())
    markdown = (tmp_path / "latest.md").read_text()
    assert report["machine"]["scale"] == "tiny"
    for section, paths in PROMISED.items():
        assert f"## {section}\n" in markdown and f"## {section}\n" in stdout, f"no {section} table"
        for path in paths:
            _check_figures(report[section], path, section)
    # the pipelines' bundle reads words as ``index build`` does by default: where rapidocr is installed
    assert report["pipeline"]["bundle"]["reads_words"] is bool(importlib.util.find_spec("rapidocr"))


def test_ivfpq_sweep_reports_each_setting() -> None:
    figures = json.loads(_run(["-m", "bench.catalogs", "1000"], 120))
    for setting in ("exact", "nprobe=32,k_factor=16", "nprobe=128,k_factor=32"):
        assert math.isfinite(figures[setting]["qps_batch1"]), setting
    assert 0 <= figures["nprobe=64,k_factor=16"]["recall@16"] <= 1


def test_beit3_speed_times_each_batch_size() -> None:
    args = ["bench/beit3_speed.py", "--variant", "beit3_tiny_patch16_32", "--batch-sizes", "1", "2"]
    stdout = _run([*args, "--min-seconds", "0"], 120)
    assert "batch   1:" in stdout and "batch   2:" in stdout and "images/s" in stdout, stdout


def test_vggt_speed_reports_per_pair_cost() -> None:
    stdout = _run(["bench/vggt_speed.py", "--pairs", "2", "--points", "4", "--repeats", "1"], 120)
    report = json.loads(stdout)
    assert report["variant"] == "vggt_tiny" and report["pairs_per_forward"] == 2
    assert report["per_pair_s_median"] > 0 and report["forward_s_median"] > 0


def test_a_benchmark_without_its_optional_package_says_it_skipped(tmp_path: Path) -> None:
    # as without roboeye[text]: the import of rapidocr fails
    hide = "import sys; sys.modules['rapidocr'] = None; import bench.run as b; sys.exit(b.main(sys.argv[1:]))"
    stdout = _run(["-c", hide, "--tiny", "--only", "text_read", "--results", str(tmp_path)], 120)
    report = json.loads((tmp_path / "latest.json").read_text())
    assert "needs the rapidocr package" in report["text_read"]["skipped"]
    assert "## text_read\n\nskipped: the rapidocr reader needs" in stdout


def test_a_benchmark_without_its_dataset_says_it_skipped(tmp_path: Path) -> None:
    empty = tmp_path / "datasets"
    empty.mkdir()
    # the benchmarks' datasets folder pointed at an empty one
    point = "import sys, bench.common as c, bench.run as b; c.DATASETS = c.Path(sys.argv.pop(1))"
    args = [str(empty), "--quick", "--only", "grpc", "stage_one", "--results", str(tmp_path)]
    stdout = _run(["-c", f"{point}; sys.exit(b.main(sys.argv[1:]))", *args], 120)
    report = json.loads((tmp_path / "latest.json").read_text())
    for section in ("grpc", "stage_one"):
        assert report[section]["skipped"].startswith("no coil100, eth80, grocery_store photos"), section
    assert "## stage_one\n\nskipped: no coil100" in stdout
