"""``roboeye gate train``: the calibration step."""

from __future__ import annotations

import argparse
from pathlib import Path

from roboeye.confidence import ANSWER_FEATURES, RELATIVE_FEATURES, ConfidenceConfig
from roboeye.gate import GATE_INPUTS, LABEL_RULES, GateTrainingConfig


def _cmd_gate_train(args: argparse.Namespace) -> int:
    from indexer.csv_files import read_queries_csv
    from indexer.gate_train import train_and_publish

    config, confidence = training_config(args), confidence_config(args)  # bad ranges refused first
    queries = read_queries_csv(args.queries)
    train_and_publish(
        args.bundle, queries, config, max_queries=args.max_queries, confidence=confidence, staged=args.stage
    )
    return 0


def training_config(args: argparse.Namespace) -> GateTrainingConfig:
    """How ``gate train``'s arguments have the gate and the re-ranking settings chosen."""
    return GateTrainingConfig(
        seed=args.seed,
        label_rule=args.label_rule,
        max_fire_rate=args.max_fire_rate,
        fallback_fire_rate=args.fallback_fire_rate,
        input_kind=args.gate_input,
        pool_sizes=tuple(args.pool_sizes),
        fusion_weights=tuple(args.fusion_weights),
        pool_margins=tuple(args.pool_margins),
        cross_fit_folds=args.cross_fit_folds,
    )


def confidence_config(args: argparse.Namespace) -> ConfidenceConfig:
    """How ``gate train``'s arguments have the answer's calibrator fitted."""
    return ConfidenceConfig(
        target_precision=args.target_precision,
        absent_precision=args.absent_precision,
        expected_unknown_share=args.expected_unknown_share,
        features=RELATIVE_FEATURES if args.calibrator_features == "relative" else ANSWER_FEATURES,
        relative_features=RELATIVE_FEATURES if args.calibrator_features == "both" else (),
        seed=args.seed,
    )


def add_commands(commands: argparse._SubParsersAction) -> None:
    gate = commands.add_parser("gate", help="the re-ranking gate").add_subparsers(
        dest="action", required=True
    )
    train = gate.add_parser(
        "train",
        help="calibrate stage one, K and the fusion, train the gate (or fall back), publish (or stage) "
        "a new version",
    )
    train.add_argument(
        "--bundle",
        type=Path,
        required=True,
        help="bundle directory, publish root (its CURRENT) or ROOT/STAGED (the staged version)",
    )
    train.add_argument(
        "--stage",
        action="store_true",
        help="stage the calibrated version (ROOT/STAGED) instead of publishing it; `bundle promote` "
        "publishes it",
    )
    train.add_argument(
        "--queries",
        type=Path,
        required=True,
        help="calibration CSV (query_id,item_id,image): photos from another capture session than the "
        "embedder's training photos, e.g. queries_calib.csv of roboeye protocol",
    )
    train.add_argument("--max-queries", type=int, help="use a seeded random sample of this many queries")
    train.add_argument("--seed", type=int, default=0, help="seed for sampling and training")
    train.add_argument(
        "--label-rule",
        choices=list(LABEL_RULES),
        default=GateTrainingConfig.label_rule,
        help="mrr: the paper; topk: published code",
    )
    train.add_argument(
        "--max-fire-rate",
        type=float,
        default=GateTrainingConfig.max_fire_rate,
        help="the threshold keeps the fire rate at most this",
    )
    train.add_argument(
        "--gate-input",
        choices=list(GATE_INPUTS),
        default=GateTrainingConfig.input_kind,
        help="embedding: the paper's gate input; +margin adds the top 2D score and its lead; "
        "+profile the top score and its lead over each of the next 7 items",
    )
    train.add_argument(
        "--fallback-fire-rate",
        type=float,
        default=GateTrainingConfig.fallback_fire_rate,
        help="when the queries cannot teach a gate, the margin rule's fire budget: it re-ranks the least "
        "certain queries, as many as keep this share beyond chance (default: --max-fire-rate)",
    )
    train.add_argument(
        "--pool-sizes",
        type=int,
        nargs="+",
        default=list(GateTrainingConfig.pool_sizes),
        help="candidate K (2D top references re-ranked); the best by ALWAYS Recall@1 is kept",
    )
    train.add_argument(
        "--fusion-weights",
        type=float,
        nargs="+",
        default=list(GateTrainingConfig.fusion_weights),
        help="candidate w of the fused score (1-w)*2D + w*geometric, chosen with K",
    )
    train.add_argument(
        "--pool-margins",
        type=float,
        nargs="*",
        default=list(GateTrainingConfig.pool_margins),
        help="candidate pool margins (2D score): stage two verifies only the pool references within it "
        "of the best; the smallest that turns no calibration query wrong is kept (none given: verify all)",
    )
    train.add_argument(
        "--cross-fit-folds",
        type=int,
        default=GateTrainingConfig.cross_fit_folds,
        help="calibration queries the embedder was fitted on (one labelled set for both) get evidence "
        "from embedders fitted on the other folds; 0 leaves them out",
    )
    train.add_argument(
        "--target-precision",
        type=float,
        default=ConfidenceConfig.target_precision,
        help="the answers' default operating point: the lowest confidence at which IDENTIFIED answers "
        "reach this precision on the calibration queries",
    )
    train.add_argument(
        "--absent-precision",
        type=float,
        default=ConfidenceConfig.absent_precision,
        help="NOT_IN_CATALOG only where calibration's answers of items left out of the catalog reach "
        "this precision (needs such queries: roboeye protocol --unknown-share)",
    )
    train.add_argument(
        "--expected-unknown-share",
        type=float,
        default=ConfidenceConfig.expected_unknown_share,
        help="the share of production's queries whose item the catalog lacks, that NOT_IN_CATALOG's "
        "precision is weighed to, and, where the calibration queries hold no such item, the weight of "
        "the known items' queries answered with their item left out that stand in for them",
    )
    train.add_argument(
        "--calibrator-features",
        choices=("both", "relative", "all"),
        default="both",
        help="both: heads on every feature and heads on the relative ones (no absolute 2D score, which "
        "a new camera moves), the more confident answering and only the relative ones giving evidence "
        "of absence; relative: only those; all: only every feature, so a known item's photo from "
        'another camera may read as unknown (README, "Confidence under a camera shift")',
    )
    train.set_defaults(func=_cmd_gate_train)
