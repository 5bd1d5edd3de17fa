"""``make bench``: run every benchmark and write bench/results/latest.md and latest.json.

``--quick`` runs a short variant. Each benchmark runs its variants in this one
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
from bench.common import machine
from roboeye.bundle import write_atomic

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="short variant (about 3 minutes)")
    every = [
        *("pipeline", "shared_features", "grpc", "grpc_overhead", "batching", "torch_threads"),
        *("search", "stage_one", "rerank", "text_read", "catalogs"),
    ]
    parser.add_argument(
        "--only",
        nargs="*",
        choices=[*every, "pipeline_eth80"],
        help="run only these benchmarks; pipeline_eth80 (about 7 minutes on 2 cores) runs only when named",
    )
    args = parser.parse_args(argv)
    wanted = set(args.only or every)
    info = machine()
    sections: dict[str, tuple[dict, list[str]]] = {}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="roboeye-bench-") as tmp:
        workdir = Path(tmp)
        sections.update(services.run(args.quick, workdir, wanted))
        if "stage_one" in wanted:
            sections["stage_one"] = offline.stage_one_cost(workdir, repeats=2 if args.quick else 5)
        if "rerank" in wanted:
            sections["rerank"] = offline.rerank_cost(workdir, repeats=3 if args.quick else 10)
        if "text_read" in wanted:  # the words read on a fired query, beside stage one
            sections["text_read"] = offline.text_read_cost(workdir, repeats=1 if args.quick else 3)
        if "catalogs" in wanted:  # index kinds, incremental add, Ray build vs single process
            sections["catalogs"] = catalogs.run(args.quick, workdir)
        if "search" in wanted:
            sections["search"] = search.run(args.quick, workdir)
    report = {name: figures for name, (figures, _) in sections.items()}
    report["machine"] = {**info, "quick": args.quick, "seconds": time.perf_counter() - started}
    lines = [
        f"# Benchmarks ({'quick' if args.quick else 'full'})",
        "",
        f"Machine: `{json.dumps(report['machine'])}`",
        "",
    ]
    for name, (_, table) in sections.items():
        lines += [f"## {name}", "", *table, ""]
    RESULTS.mkdir(exist_ok=True)
    write_atomic(RESULTS / "latest.json", json.dumps(report, indent=2, default=float).encode())
    write_atomic(RESULTS / "latest.md", "\n".join(lines).encode())
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
