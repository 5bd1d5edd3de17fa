"""The paper's ablation on real photos, from one pass of evidence per query (``indexer/evidence.py``).

Every row of the table (2D only; geometric only; re-rank top K by each fusion;
gated; the pool-size sweep) is a re-ordering of the same numbers, so the whole
table costs about one ALWAYS run at the largest K. The orderings are the engine's
own, so each row is what serving would answer with those settings.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from indexer.evaluate import (
    beyond_chance,
    mean_reciprocal_rank,
    precision_recall,
    recall_at_k,
)
from indexer.evidence import (
    GEOMETRIC_ORDER,
    POOL_SIZES,
    QueryEvidence,
    ranking,
    served_answer,
    verified_pairs,
    with_pool_margin,
)
from roboeye.gate import LABEL_RULES, LabelRule
from roboeye.ranking import Fusion
from roboeye.text import CatalogText

DEFAULT_TEXT_WEIGHT = 0.5  # the ablation's text rows where the bundle gives the words no weight


def pool_items(ev: QueryEvidence, item_of_reference: np.ndarray, pool: int) -> set[str]:
    return {item_of_reference[r] for r in ev.ref_ids[:pool].tolist()}


@dataclass
class AblationRow:
    name: str
    pool: int | None
    recall: tuple[float, float, float]  # Recall@1, @2, @3
    mrr: float
    ceiling: float | None  # stage-one ceiling Recall@K: true item among the pool's items
    fire_rate: float
    seconds_per_query: float  # estimated from the measured per-stage costs
    gate_precision: float | None = None
    gate_recall: float | None = None
    vs_2d: tuple[int, int] | None = None  # (queries whose top answer it made right, made wrong) against 2D
    same_brand_errors: int = 0  # wrong top answers of the true item's brand (``same_brand``)

    @property
    def vs_2d_verdict(self) -> str:
        """Whether the row is "better" or "worse" than 2D by more than chance (``beyond_chance``); "" if
        neither (and on 2D's own row)."""
        if self.vs_2d is None:
            return ""
        fixed, broken = self.vs_2d
        return "better" if beyond_chance(fixed, broken) else "worse" if beyond_chance(broken, fixed) else ""

    def as_dict(self) -> dict[str, float | int | str | None]:
        return {
            "row": self.name,
            "K": self.pool,
            "recall@1": self.recall[0],
            "recall@2": self.recall[1],
            "recall@3": self.recall[2],
            "mrr": self.mrr,
            "ceiling_recall@K": self.ceiling,
            "fire_rate": self.fire_rate,
            "gate_precision": self.gate_precision,
            "gate_recall": self.gate_recall,
            "fixed_vs_2d": None if self.vs_2d is None else self.vs_2d[0],
            "broken_vs_2d": None if self.vs_2d is None else self.vs_2d[1],
            "same_brand_errors": self.same_brand_errors,
            "seconds_per_query": self.seconds_per_query,
        }


@dataclass
class Ablation:
    rows: list[AblationRow]
    queries: int
    gallery: str
    fusion: Fusion
    bundle_pool: int
    label_rule: LabelRule
    rankings: dict[str, list[list[str]]]  # row name -> per-query item rankings (for reports)
    fired: list[bool]  # the gate's decision per query (all False without a gate)
    pool_margin: float | None = None  # the bundle's: re-ranking verifies the references within it

    @property
    def always_name(self) -> str:
        return f"always re-rank top {self.bundle_pool}, {self.fusion.describe()}"


def brand_of(item_id: str) -> str:
    """An item's brand where the catalog gives none: the first word of its id (``Alpro-Vanilla-Soyghurt``)."""
    return re.split(r"[-_ ]", item_id, maxsplit=1)[0].casefold()


def same_brand(a: str, b: str, text: CatalogText | None) -> bool:
    """Whether two items share a brand as the ablation counts it: the catalog's brands where it gives
    them (``CatalogText.siblings``; an item without one shares none), else ``brand_of``."""
    if text is not None and text.by_brand:
        return bool(text.siblings(a, [b]))
    return brand_of(a) == brand_of(b)


def _label(before: list[str], after: list[str], truth: str, rule: LabelRule) -> int:
    return LABEL_RULES[rule](before, after, truth)


def gate_decisions(evidence: Sequence[QueryEvidence]) -> np.ndarray:
    """The gate's decision per query: all False unless every query met the gate."""
    if all(e.gate_fired is not None for e in evidence):
        return np.array([e.gate_fired for e in evidence], bool)
    return np.zeros(len(evidence), bool)


def ablation_table(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    fusion: Fusion,
    bundle_pool: int,
    pool_sizes: Sequence[int] = POOL_SIZES,
    label_rule: LabelRule = "mrr",
    gallery: str = "global",
    fusion_weights: Sequence[float] = (),
    other_fusions: Mapping[str, Fusion] | None = None,
    two_d_variants: Mapping[str, list[list[str]]] | None = None,
    pool_margin: float | None = None,
) -> Ablation:
    """All rows from the evidence; gate precision/recall are against its own labels (``label_rule``).

    Re-ranking rows verify the pool references within the bundle's ``pool_margin`` of the best 2D
    score, as serving does (unless the words are read); one more row at the bundle's K verifies them
    all, and "geometric only" scores every reference it names.

    Per K: the geometric order and the bundle's fusion; at the bundle's K also linear fusions
    with each of ``fusion_weights``, reciprocal-rank fusion and ``other_fusions`` (name -> fusion).
    ``two_d_variants``: name -> per-query 2D rankings of stage one with other settings (rows
    "2D only, NAME", at the 2D cost).
    """
    if not evidence:
        raise ValueError("no queries to tabulate")
    whole_pool, evidence = with_pool_margin(evidence, None), with_pool_margin(evidence, pool_margin)
    truths = [e.truth for e in evidence]
    text = evidence[0].text
    base = np.array([e.embed_seconds + e.search_seconds for e in evidence])
    prep = np.array([e.prepare_seconds for e in evidence])
    pair = np.array([e.pair_seconds for e in evidence])
    gate_cost = np.array([e.gate_seconds for e in evidence])
    read = np.array([e.read_seconds for e in evidence])
    rows: list[AblationRow] = []
    rankings: dict[str, list[list[str]]] = {}

    def add(name: str, ranked: list[list[str]], pool: int | None, fired: np.ndarray, seconds: np.ndarray,
            precision: float | None = None, recall: float | None = None) -> None:  # fmt: skip
        if name in rankings:
            return
        rankings[name] = ranked
        ceiling = None
        if pool is not None:
            ceiling = float(np.mean([e.truth in pool_items(e, item_of_reference, pool) for e in evidence]))
        hits = np.array([r[:1] == [t] for r, t in zip(ranked, truths, strict=True)])
        same_brand_errors = sum(
            1 for r, t in zip(ranked, truths, strict=True) if r[:1] != [t] and same_brand(r[0], t, text)
        )
        vs_2d = None
        if rows:  # the first row is 2D's
            vs_2d = (int((hits & ~two_d_hits).sum()), int((~hits & two_d_hits).sum()))
        rows.append(
            AblationRow(
                name, pool, tuple(recall_at_k(ranked, truths, k) for k in (1, 2, 3)),
                mean_reciprocal_rank(ranked, truths), ceiling, float(np.mean(fired)),
                float(np.mean(seconds)), precision, recall, vs_2d, same_brand_errors,
            )
        )  # fmt: skip

    def cost(k: int, among: Sequence[QueryEvidence] = evidence) -> np.ndarray:
        return base + prep + pair * np.array([verified_pairs(e, k) for e in among]) + read

    def always(k: int, f: Fusion, name: str | None = None) -> list[list[str]]:
        ranked = [ranking(e, item_of_reference, k, f) for e in evidence]
        add(name or f"always re-rank top {k}, {f.describe()}", ranked, k, every, cost(k))
        return ranked

    none, every = np.zeros(len(evidence), bool), np.ones(len(evidence), bool)
    two_d = [ranking(e, item_of_reference) for e in evidence]
    two_d_hits = np.array([r[:1] == [t] for r, t in zip(two_d, truths, strict=True)])
    add("2D only", two_d, None, none, base)
    for label, ranked in (two_d_variants or {}).items():
        add(f"2D only, {label}", ranked, None, none, base)

    all_geo = all(len(e.geo) == len(e.ref_ids) for e in evidence)
    geo_depth = min(len(e.geo) for e in evidence)
    geo_pool = max(len(e.ref_ids) for e in evidence) if all_geo else geo_depth
    name = "geometric only, whole gallery" if all_geo else f"geometric only, 2D top {geo_pool}"
    add(name, [ranking(e, item_of_reference, geo_pool) for e in whole_pool], geo_pool, every,
        cost(geo_pool, whole_pool))  # fmt: skip

    sizes = [k for k in pool_sizes if k <= geo_depth or all_geo]
    fusions = [GEOMETRIC_ORDER, fusion]
    if any(e.words is not None for e in evidence):  # each with and without the words, per K
        weight = fusion.text_weight if fusion.weighs_text else DEFAULT_TEXT_WEIGHT
        fusions = [replace(f, text_weight=t) for f in fusions for t in (0.0, weight)]
    for f in dict.fromkeys(fusions):
        for k in sizes:
            always(k, f)
    k = bundle_pool
    for w in fusion_weights:
        always(k, Fusion("linear", weight=w))
    always(k, Fusion("rrf"))
    for label, f in (other_fusions or {}).items():
        always(k, f, f"always re-rank top {k}, {label}")
    after = always(k, fusion)
    if pool_margin is not None:
        whole = [ranking(e, item_of_reference, k, fusion) for e in whole_pool]
        add(f"always re-rank top {k}, {fusion.describe()}, every reference verified", whole, k, every,
            cost(k, whole_pool))  # fmt: skip
    labels = np.array(
        [_label(b, a, t, label_rule) for b, a, t in zip(two_d, after, truths, strict=True)], bool
    )
    oracle = [a if lab else b for a, b, lab in zip(after, two_d, labels, strict=True)]
    fired = gate_decisions(evidence)
    if all(e.gate_fired is not None for e in evidence):
        # where the gate held, serving still runs stage two for the words it reads (AUTO's answer)
        gated = [
            a if f else [i.item_id for i in served_answer(e, item_of_reference, k, fusion, False)]
            for a, e, f in zip(after, evidence, fired, strict=True)
        ]
        staged = fired | np.array([e.words is not None for e in evidence])
        precision, recall = precision_recall(fired, labels)
        add(f"gated, top {k} {fusion.describe()}", gated, k, fired,
            base + gate_cost + np.where(staged, cost(k) - base, 0.0), precision, recall)  # fmt: skip
    add(f"oracle gate ({label_rule} labels), top {k} {fusion.describe()}", oracle, k, labels,
        base + np.where(labels, cost(k) - base, 0.0))  # fmt: skip
    return Ablation(
        rows, len(evidence), gallery, fusion, bundle_pool, label_rule, rankings, fired.tolist(), pool_margin
    )


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown_table(ablation: Ablation, title: str = "") -> str:
    """The table ``roboeye eval --ablation`` prints."""
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines += [
        f"{ablation.queries} queries, {ablation.gallery} gallery, bundle K={ablation.bundle_pool}, "
        f"fusion {ablation.fusion.describe()}, pool margin {ablation.pool_margin}, gate labels: "
        f"{ablation.label_rule}; seconds are "
        "per query on this machine, estimated from the measured per-stage costs.",
        "",
        "| configuration | K | R@1 | vs 2D (R@1) | same-brand errors | R@2 | R@3 | MRR | ceiling R@K "
        "| fire rate | gate P | gate R | s/query |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in ablation.rows:
        vs_2d = "-" if r.vs_2d is None else f"+{r.vs_2d[0]} -{r.vs_2d[1]}"
        if r.vs_2d_verdict:
            vs_2d += f", {r.vs_2d_verdict}"
        lines.append(
            f"| {r.name} | {r.pool if r.pool is not None else '-'} "
            f"| {_fmt(r.recall[0])} | {vs_2d} | {r.same_brand_errors} | {_fmt(r.recall[1])} "
            f"| {_fmt(r.recall[2])} | {_fmt(r.mrr)} | {_fmt(r.ceiling)} | {_fmt(r.fire_rate, 2)} "
            f"| {_fmt(r.gate_precision, 2)} | {_fmt(r.gate_recall, 2)} | {_fmt(r.seconds_per_query, 3)} |"
        )
    return "\n".join(lines) + "\n"
