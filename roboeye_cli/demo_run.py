"""``make run``: the whole system end to end on the demo catalog.

Generate the demo catalog, build and publish its index, train the gate, start
both services on loopback as separate processes, send the test queries through
gRPC for each policy, print what happened, and stop the services.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from indexer.build import build_bundle
from indexer.csv_files import read_queries_csv
from indexer.demo import DemoConfig, generate_demo
from indexer.evaluate import run_queries, summarise
from indexer.gate_train import train_and_publish
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
from roboeye.gate import GateTrainingConfig
from roboeye.identification import RerankPolicy
from services.embed_gate.client import IdentifierClient
from services.testing import ServiceProcess


def print_table(rows: list[dict]) -> None:
    header = (
        f"{'policy':<8} {'R@1':>6} {'R@2':>6} {'R@3':>6} {'MRR':>6} {'fire':>6} {'mean ms':>8} {'p95 ms':>8}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['policy']:<8} {r['recall@1']:>6.3f} {r['recall@2']:>6.3f} {r['recall@3']:>6.3f} "
            f"{r['mrr']:>6.3f} "
            f"{r['fire_rate']:>6.2f} {r['seconds_per_query'] * 1000:>8.1f} {r['p95_seconds'] * 1000:>8.1f}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--workdir", type=Path, default=Path("demo"), help="where data and bundles are written"
    )
    parser.add_argument("--items", type=int, default=40, help="demo catalog size")
    parser.add_argument("--seed", type=int, default=0, help="demo generator seed")
    args = parser.parse_args(argv)

    data, root = args.workdir / "data", args.workdir / "catalog"
    shutil.rmtree(data, ignore_errors=True)
    print(f"== 1. generating the demo catalog in {data}")
    print("  ", generate_demo(data, DemoConfig(items=args.items, seed=args.seed)))
    print(f"== 2. building and publishing its index under {root}")
    build_bundle(
        data / "catalog.csv",
        root,
        RootSiftVladEmbedder(),
        SiftRansacScorer(),
        progress=lambda m: print("  ", m),
    )
    print("== 3. training the gate on the demo training queries")
    train_queries = read_queries_csv(data / "queries_train.csv")
    train_and_publish(
        root,
        train_queries,
        GateTrainingConfig(),
        progress=lambda m: print("  ", m),
    )

    print("== 4. starting both services on loopback")
    reranker = ServiceProcess("rerank", ["rerank", "--bundle", str(root)])
    services = [reranker]
    try:
        reranker.wait_serving()
        embed_gate = ServiceProcess(
            "embed-gate", ["embed-gate", "--bundle", str(root), "--reranker", reranker.target]
        )
        services.append(embed_gate)
        embed_gate.wait_serving()
        print(f"   rerank at {reranker.target}, embed-gate at {embed_gate.target}")
        client = IdentifierClient(embed_gate.target)
        info = client.catalog_info()
        print(
            f"   catalog {info.catalog_version}: {info.item_count} items, {info.reference_count} references, "
            f"gate loaded: {info.gate_loaded}"
        )

        test_queries = read_queries_csv(data / "queries_test.csv")
        print(f"== 5. identifying {len(test_queries)} test queries through gRPC, once per policy")
        rows = []
        for policy in (RerankPolicy.NEVER, RerankPolicy.ALWAYS, RerankPolicy.AUTO):
            outcomes = run_queries(client.identify, test_queries, policy, top_k=5)
            rows.append({"policy": policy.value, **summarise(outcomes)})
        example = outcomes[0]
        print(
            f"   e.g. {example.query.query_id} (true {example.query.item_id}) -> "
            + ", ".join(f"{m.item_id} {m.score:.2f}" for m in example.answer.matches[:3])
        )
        print()
        print_table(rows)
        print()
        client.close()
    finally:
        print("== 6. stopping both services")
        codes = {s.name: s.stop() for s in reversed(services)}
        print("  ", ", ".join(f"{name} exited {code}" for name, code in codes.items()))
    return 0 if all(code == 0 for code in codes.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
