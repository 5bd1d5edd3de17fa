"""``make run``: the whole system end to end on the demo catalog.

Generate the demo catalog (with a few items left out of it, as new SKUs not yet
indexed), build and publish its index, train the gate and the answers' calibrator,
start both services on loopback as separate processes, send the test queries
through gRPC for each policy, print what happened (Recall@k over the catalog's
items; verdicts over all, the unknown items' included), and stop the services.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from indexer.build import build_bundle
from indexer.csv_files import read_catalog_csv, read_queries_csv
from indexer.demo import DemoConfig, generate_demo
from indexer.evaluate import QueryOutcome, run_queries, summarise
from indexer.gate_train import train_and_publish
from roboeye.answers import RerankPolicy
from roboeye.bundle import STAGED, promote
from roboeye.gate import GateTrainingConfig
from roboeye_cli.identify import describe_verdict
from roboeye_cli.options import default_backends
from services.embed_gate.client import IdentifierClient
from services.testing import start_both

UNKNOWN_ITEMS = 4  # demo items left out of the catalog: half in the training queries, half in the test


def print_table(rows: list[dict]) -> None:
    header = (
        f"{'policy':<8} {'R@1':>6} {'R@2':>6} {'R@3':>6} {'MRR':>6} {'fire':>6} {'mean ms':>8} {'p95 ms':>8}"
        f" {'ident P':>8} {'cover':>6} {'unk->NIC':>8}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        o = r.get("open_set") or {}
        precision, unknown = o.get("identified_precision"), o.get("unknown_not_in_catalog_rate")
        print(
            f"{r['policy']:<8} {r['recall@1']:>6.3f} {r['recall@2']:>6.3f} {r['recall@3']:>6.3f} "
            f"{r['mrr']:>6.3f} "
            f"{r['fire_rate']:>6.2f} {r['seconds_per_query'] * 1000:>8.1f} {r['p95_seconds'] * 1000:>8.1f}"
            f" {'-' if precision is None else f'{precision:.3f}':>8} {o.get('identified_coverage', 0):>6.2f}"
            f" {'-' if unknown is None else f'{unknown:.2f}':>8}"
        )


def print_example(label: str, outcome: QueryOutcome) -> None:
    top = ", ".join(f"{m.item_id} {m.score:.2f}" for m in outcome.answer.matches[:3])
    print(f"   {label}: {outcome.query.query_id} (true {outcome.query.item_id}) -> {top}")
    print(f"      {describe_verdict(outcome.answer)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--workdir", type=Path, default=Path("demo"), help="where data and bundles are written"
    )
    parser.add_argument("--items", type=int, default=DemoConfig.items, help="demo catalog size")
    parser.add_argument("--seed", type=int, default=DemoConfig.seed, help="demo generator seed")
    args = parser.parse_args(argv)

    data, root = args.workdir / "data", args.workdir / "catalog"
    shutil.rmtree(data, ignore_errors=True)
    print(f"== 1. generating the demo catalog in {data}")
    print(
        "  ", generate_demo(data, DemoConfig(items=args.items, seed=args.seed, unknown_items=UNKNOWN_ITEMS))
    )
    catalog_items = {row.item_id for row in read_catalog_csv(data / "catalog.csv")}
    print(f"== 2. building its index under {root} (staged: published once calibrated)")
    build_bundle(
        data / "catalog.csv",
        root,
        *default_backends(),
        progress=lambda m: print("  ", m),
        staged=True,
    )
    print("== 3. training the gate and the answers' calibrator on the demo training queries, publishing")
    train_queries = read_queries_csv(data / "queries_train.csv")
    train_and_publish(
        root / STAGED,
        train_queries,
        GateTrainingConfig(),
        progress=lambda m: print("  ", m),
        staged=True,
    )
    print("  ", f"published {promote(root).version}")

    print("== 4. starting both services on loopback")
    reranker, embed_gate = start_both(root)
    try:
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
            rows.append({"policy": policy.value, **summarise(outcomes, catalog_items)})
        print_example("e.g.", outcomes[0])
        unknown = [o for o in outcomes if o.query.item_id not in catalog_items]
        if unknown:
            print_example("an item the catalog does not hold", unknown[0])
        print()
        print_table(rows)
        print("   (R@k over the catalog's items; ident P / cover: precision and share of IDENTIFIED answers;")
        print("    unk->NIC: share of the unknown items' queries answered NOT_IN_CATALOG)")
        print()
        client.close()
    finally:
        print("== 6. stopping both services")
        codes = {s.name: s.stop() for s in (embed_gate, reranker)}
        print("  ", ", ".join(f"{name} exited {code}" for name, code in codes.items()))
    return 0 if all(code == 0 for code in codes.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
