"""``roboeye identify``: a client of a live Identifier (imports no model code)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from roboeye.answers import Identification


def _cmd_identify(args: argparse.Namespace) -> int:
    from roboeye.answers import IdentifyRequest, RerankPolicy, describe_words
    from services.embed_gate.client import IdentifierClient

    request = IdentifyRequest(
        views=[p.read_bytes() for p in args.images],
        candidate_item_ids=args.candidates or [],
        top_k=args.top_k,
        policy=RerankPolicy(args.policy),
        min_confidence=args.min_confidence,
    )
    answer = IdentifierClient(args.server).identify(request)
    print(describe_verdict(answer))
    gate = "-" if answer.gate_probability is None else f"{answer.gate_probability:.3f}"
    print(
        f"catalog {answer.catalog_version}  reranked={answer.reranked}  gate={gate}  "
        f"degraded={answer.degraded}{' (' + answer.degraded_reason + ')' if answer.degraded else ''}  "
        f"total {answer.timings.total_seconds * 1000:.1f} ms"
    )
    print(f"{'rank':>4}  {'item':<28} {'score':>7} {'2D':>7} {'geo':>7} {'text':>7} {'2D rank':>7}  words")
    for rank, m in enumerate(answer.matches, start=1):
        geo = "-" if m.geometric_score is None else f"{m.geometric_score:.3f}"
        text = "-" if m.text_score is None else f"{m.text_score:.3f}"
        print(
            f"{rank:>4}  {m.item_id:<28} {m.score:>7.3f} {m.score_2d:>7.3f} {geo:>7} {text:>7} "
            f"{m.rank_2d:>7}  {describe_words(m.matched_words, m.contradicting_words)}"
        )
    return 0


def describe_verdict(answer: Identification) -> str:
    """One line: the verdict, the confidence and the operating point it was given at."""
    from roboeye.answers import Ambiguity

    if answer.confidence is None:
        return "verdict UNSPECIFIED (the catalog has no calibrator: rank only)"
    line = f"verdict {answer.verdict.name}  confidence {answer.confidence:.3f}"
    if answer.confidence_threshold is not None:
        line += f" (min {answer.confidence_threshold:.3f})"
    if answer.ambiguous_item_ids:
        why = {Ambiguity.LABEL: "not settled by the words", Ambiguity.UNSURE: "unsure, most like"}
        line += f"  {why.get(answer.ambiguity, 'one of')}: " + ", ".join(answer.ambiguous_item_ids)
    return line


def add_commands(commands: argparse._SubParsersAction) -> None:
    identify = commands.add_parser("identify", help="send images to a live Identifier and print the answer")
    identify.add_argument("--server", required=True, help="HOST:PORT of the Identifier")
    identify.add_argument("images", type=Path, nargs="+", help="1 to 3 views of one item")
    identify.add_argument(
        "--policy", choices=["never", "always", "auto"], default="auto", help="re-rank policy"
    )
    identify.add_argument("--top-k", type=int, default=5, help="how many items to return")
    identify.add_argument("--candidates", nargs="*", help="restrict the search to these item ids")
    identify.add_argument(
        "--min-confidence",
        type=float,
        help="the verdict's operating point in [0, 1] (default: the catalog's)",
    )
    identify.set_defaults(func=_cmd_identify)
