"""``make bench``: run every benchmark and write bench/results/latest.md and latest.json.

``--quick`` runs a short variant, ``--tiny`` the smoke run of ``make test`` (``bench.common.Scale``:
synthetic photos, figures that measure nothing). Each benchmark runs its variants in this one
process, interleaved, with warm-up and repeats, threads pinned (see common.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from bench import catalogs, offline, search, services
from bench.common import Scale, Skipped, machine
from roboeye.bundle import write_atomic

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="short variant (about 3 minutes)")
    size.add_argument(
        "--tiny", action="store_true", help="smoke run on synthetic photos (tests/test_bench_smoke.py)"
    )
    every = [
        *(name for name in services.BENCHMARKS if name != "pipeline_eth80"),
        *("search", "stage_one", "rerank", "text_read", "catalogs"),
    ]
    parser.add_argument(
        "--only",
        nargs="*",
        choices=[*every, "pipeline_eth80"],
        help="run only these benchmarks; pipeline_eth80 (about 7 minutes on 2 cores) runs only when named",
    )
    parser.add_argument("--results", type=Path, default=RESULTS, help="where latest.md and latest.json go")
    args = parser.parse_args(argv)
    scale = Scale("tiny" if args.tiny else "quick" if args.quick else "full")
    wanted = set(args.only or every)
    info = machine()
    sections: dict[str, tuple[dict, list[str]]] = {}
    seconds: dict[str, float] = {}  # wall time of each group below
    started = time.perf_counter()
    offline_runs = {
        "stage_one": offline.stage_one_cost,
        "rerank": offline.rerank_cost,
        "text_read": offline.text_read_cost,  # the words read on a fired query, beside stage one
        "catalogs": catalogs.run,  # index kinds, incremental add, Ray build vs single process
        "search": search.run,
    }
    with tempfile.TemporaryDirectory(prefix="roboeye-bench-") as tmp:
        workdir = Path(tmp)
        try:
            sections.update(services.run(scale, workdir, wanted))
        except Skipped as why:
            sections.update({name: _skipped(why) for name in services.BENCHMARKS if name in wanted})
        if sections:
            seconds["services"] = time.perf_counter() - started
        for name, run in offline_runs.items():
            if name in wanted:
                start = time.perf_counter()
                try:
                    sections[name] = run(scale, workdir)
                except Skipped as why:
                    sections[name] = _skipped(why)
                seconds[name] = time.perf_counter() - start
    report = {name: figures for name, (figures, _) in sections.items()}
    total = time.perf_counter() - started
    report["machine"] = {**info, "scale": scale.name, "seconds": total, "group_seconds": seconds}
    lines = [
        f"# Benchmarks ({scale.name})",
        "",
        f"Machine: `{json.dumps(report['machine'])}`",
        "",
    ]
    for name, (_, table) in sections.items():
        lines += [f"## {name}", "", *table, ""]
    args.results.mkdir(parents=True, exist_ok=True)
    write_atomic(args.results / "latest.json", json.dumps(report, indent=2, default=float).encode())
    write_atomic(args.results / "latest.md", "\n".join(lines).encode())
    print("\n".join(lines))
    return 0


def _skipped(why: Skipped) -> tuple[dict, list[str]]:
    """The section of a benchmark that could not run: why."""
    return {"skipped": str(why)}, [f"skipped: {why}"]


if __name__ == "__main__":
    sys.exit(main())
