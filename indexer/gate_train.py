"""``roboeye gate train``: calibrate stage one and re-ranking, train the gate, publish (or stage).

On calibration queries (photos whose 2D errors look like production's, see
``indexer/calibration.py``), one pass of evidence per query (2D ranking and the
geometric score of the 2D top max(K) references, ``indexer/evidence.py``):
1. stage one's part weights (CNN and colour, on their grid) are chosen by 2D Recall@1;
2. the pool size K and the fusion by the ALWAYS policy's Recall@1 (ties: higher
   MRR, then smaller K);
3. each query is labelled by the M3AT MRR rule (or the published top-3 rule) with
   those settings, and the gate trained on the labels, its threshold chosen on
   held-out (or cross-fitted) queries within the fire budget.
When the evidence cannot teach a gate (2D already near perfect, or too few queries
whose answer re-ranking changes), the stated fallback is published instead: the
label-free margin rule, firing on the least certain queries, as many as keep the
``fallback_fire_rate`` budget beyond chance (``calibration.budgeted_share``).
4. the answer's calibrator (``indexer/confidence_training.py``) is fitted on all the
   queries, those of items left out of the catalog included (steps 1-3 see only the
   others), and its operating point chosen for a target precision of IDENTIFIED answers.
Calibration queries the embedder learned from get out-of-fold evidence instead
(``indexer/cross_fit.py``): the one-labelled-set case.
The new version's manifest carries every choice and the figures it was made by.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from indexer.calibration import (
    MarginChoice,
    PartWeightSearch,
    RerankChoice,
    budgeted_share,
    cannot_teach,
    choose_part_weights,
    choose_pool_margin,
    choose_rerank_settings,
    fit_learned_fusion,
    top1_hits,
)
from indexer.confidence_training import fit_calibrator
from indexer.cross_fit import GATE_INPUT as CROSS_FIT_GATE_INPUT
from indexer.cross_fit import cross_fitted_evidence
from indexer.csv_files import LabelledQuery, seeded_sample
from indexer.evaluate import Galleries, answers_to_show, beats, beyond_chance, format_figure
from indexer.evidence import (
    EmbeddedQuery,
    QueryEvidence,
    collect_evidence,
    embed_queries,
    in_catalog_evidence,
    ranking,
    served_answer,
    with_pool_margin,
)
from roboeye.answers import RerankPolicy
from roboeye.bundle import GateRecord, Manifest, Rerank, publish_root_of, release, write_version
from roboeye.confidence import Calibrator, ConfidenceConfig
from roboeye.gate import (
    GATE_FILE,
    LABEL_RULES,
    GateInput,
    GateTrainingConfig,
    LabelRule,
    MarginRule,
    TrainedGate,
    gate_input,
    margin_2d,
    train_gate,
)
from roboeye.identify import IdentifyCatalog, gate_decision
from roboeye.index_spec import INDEX_FILES, write_index
from roboeye.ranking import Fusion
from roboeye.rerank import RerankCatalog


def label_evidence(
    evidence: Sequence[QueryEvidence],
    item_of_reference: np.ndarray,
    choice: RerankChoice,
    rule: LabelRule = "mrr",
    input_kind: GateInput = "embedding",
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Gate features, labels and hits for queries re-ranked with ``choice``.

    Returns features (B, D') = the gate's ``input_kind`` input per query; labels (B,) = 1 where
    re-ranking helps by ``rule`` ("mrr" or "topk"); and (hit@1 held, hit@1 re-ranked), each (B,)
    0/1, for choosing the threshold. Held is AUTO's answer where the gate holds (``served_answer``):
    the 2D order, re-ordered by the words where they are read.
    """
    features, labels, hit_held, hit_reranked = [], [], [], []
    k, fusion = choice.pool_size, choice.fusion
    for ev in evidence:
        before = [item.item_id for item in served_answer(ev, item_of_reference, k, fusion, False)]
        after = ranking(ev, item_of_reference, k, fusion)
        features.append(gate_input(input_kind, ev.stage.embedding, ev.stage.scores_2d))
        labels.append(LABEL_RULES[rule](before, after, ev.truth))
        hit_held.append(before[:1] == [ev.truth])
        hit_reranked.append(after[:1] == [ev.truth])
    hits = (np.array(hit_held, np.int64), np.array(hit_reranked, np.int64))
    return np.stack(features), np.array(labels, np.int64), hits


def margin_rule(evidence: Sequence[QueryEvidence], fire_rate: float, reason: str) -> MarginRule:
    """Fire on the ``fire_rate`` share of the queries whose 2D top item leads by the least."""
    margins = np.array([margin_2d(ev.stage.scores_2d) for ev in evidence])
    max_margin = float(np.quantile(margins, fire_rate)) if fire_rate > 0 else -1.0
    fired = margins <= max_margin
    stats = {"reason": reason, "fire_rate": float(fired.mean()), "queries": len(evidence)}
    return MarginRule(max_margin, stats)


def unseen_queries(bundle: Manifest, queries: Sequence[LabelledQuery]) -> list[LabelledQuery]:
    """The queries the bundle's embedder was not fitted on: labels from fitted ones would flatter 2D."""
    fitted = set(bundle.content.embedder.fitted_on_queries)
    unseen = [q for q in queries if q.query_id not in fitted]
    if not unseen:
        raise ValueError(
            f"all {len(queries)} queries were used to fit the embedder; calibrate on others, "
            "ideally photos from another capture session (roboeye protocol writes queries_calib.csv), "
            "or cross-fit them (--cross-fit-folds 4)"
        )
    return unseen


def publish_with_gate(
    bundle: Manifest,
    gate: TrainedGate | MarginRule,
    training: dict,
    rerank: RerankChoice | None = None,
    catalog: IdentifyCatalog | None = None,
    calibrator: Calibrator | None = None,
    staged: bool = False,
) -> Manifest:
    """A new version = the old bundle's files plus the gate (and the chosen K and fusion, and, given
    ``catalog``, its embedder settings and index, and the answer's ``calibrator``: without one, the
    new version has none), published or, with ``staged``, staged; the old version stays as it was."""
    content = bundle.content
    learned = isinstance(gate, TrainedGate)
    record = GateRecord(
        kind="learned" if learned else "margin_rule",
        parent=bundle.version,
        stats=gate.stats,
        training=training,
        threshold=gate.threshold if learned else None,
        max_margin=None if learned else gate.max_margin,
    )
    content = replace(content, gate=record, confidence=calibrator.as_dict() if calibrator else None)
    if rerank is not None:
        content = replace(
            content, rerank=Rerank(rerank.pool_size, rerank.fusion.as_dict(), rerank.pool_margin)
        )
    replaced = {GATE_FILE}
    if catalog is not None:
        content = replace(content, embedder=replace(content.embedder, config=catalog.embedder.config()))
        replaced |= INDEX_FILES

    def write_files(staging: Path) -> None:
        if learned:
            (staging / GATE_FILE).write_bytes(gate.to_bytes())
        if catalog is not None:
            write_index(catalog.index.index, staging)

    manifest = write_version(
        publish_root_of(bundle.directory), content, write_files, bundle, frozenset(replaced)
    )
    release(manifest, staged)
    return manifest


@dataclass
class RerankSettings:
    """The K and fusion gate training chose, and the figures the gate-or-fallback decision needs."""

    choice: RerankChoice  # the K and fusion published (the default where the evidence cannot teach)
    grid: list[RerankChoice]  # every candidate, as the manifest records them
    default_held: bool  # config's fallback K and w held: no grid point beat them beyond chance
    learned_fusion: Fusion | None  # the learned fusion at the chosen K, for the ablation's row
    hit_2d: np.ndarray  # (Q,) bool: the 2D top item is right
    hit_choice: np.ndarray  # (Q,) bool: the re-ranked top item is right with ``choice``
    too_easy: bool  # the evidence cannot teach a gate, and the choice fell back to the default
    reason: str  # why no gate can be taught ("": one can)
    sibling_order: tuple[int, int] | None = None  # the words' (wins, losses) among siblings; None: unread


def sample_calibration_queries(
    bundle: Manifest,
    queries: Sequence[LabelledQuery],
    config: GateTrainingConfig,
    max_queries: int | None,
    progress: Callable[[str], None],
) -> tuple[list[LabelledQuery], list[LabelledQuery], list[LabelledQuery]]:
    """(the embedder's training queries among ``queries``, those of them sampled, the sampled others):
    the training queries are left out unless ``config`` cross-fits them; the sample is seeded."""
    fitted_ids = set(bundle.content.embedder.fitted_on_queries)
    own = [q for q in queries if q.query_id in fitted_ids]
    if own and not config.cross_fit_folds:
        queries = unseen_queries(bundle, queries)
        progress(f"left out {len(own)} queries the embedder was fitted on")
    queries = seeded_sample(queries, max_queries, config.seed)
    own_scored = [q for q in queries if q.query_id in fitted_ids]
    fresh = [q for q in queries if q.query_id not in fitted_ids]
    return own, own_scored, fresh


def choose_stage_one(
    catalog: IdentifyCatalog,
    embedded: list[EmbeddedQuery],
    galleries: Galleries | None,
    progress: Callable[[str], None],
) -> tuple[IdentifyCatalog, list[EmbeddedQuery], PartWeightSearch | None]:
    """Stage one's part weights by 2D Recall@1: the (re-weighted) catalog, the queries embedded by it,
    and the search (None: the embedder has no parts), every grid point's figures in it."""
    search = None
    if embedded:
        search, catalog, embedded = choose_part_weights(catalog, embedded, galleries)
    if search is not None:
        table = ", ".join(f"{c.weights} {c.recall_at_1:.3f}" for c in search.grid)
        lead = "the stated weights"
        if search.chosen.weights != search.stated:
            chance = "beyond chance" if search.beyond_chance else "within chance"
            lead = f"ahead of the stated weights {chance}"
        progress(f"stage one: {search.chosen.weights} ({lead}; 2D Recall@1 per grid point: {table})")
    return catalog, embedded, search


def part_weights_record(search: PartWeightSearch) -> dict[str, object]:
    """What the manifest keeps of stage one's search: the chosen weights, the grid, the stated weights
    and whether the choice beats them beyond chance."""
    return {
        "chosen": search.chosen.weights,
        "grid": [asdict(c) for c in search.grid],
        "stated": search.stated,
        "beyond_chance": search.beyond_chance,
    }


def calibration_evidence(
    catalog: IdentifyCatalog,
    rerank: RerankCatalog,
    embedded: list[EmbeddedQuery],
    own: list[LabelledQuery],
    own_scored: list[LabelledQuery],
    config: GateTrainingConfig,
    galleries: Galleries | None,
    progress: Callable[[str], None],
) -> tuple[list[QueryEvidence], GateTrainingConfig]:
    """Every sampled query's evidence, and the config the gate is trained with: where some queries
    were the embedder's training photos, their evidence is cross-fitted and the gate sees the 2D
    score profile only."""
    evidence = collect_evidence(
        catalog, rerank, embedded, max(config.pool_sizes), galleries, geo_all_max=0, progress=progress
    )
    if own_scored:
        progress(
            f"{len(own_scored)} calibration queries were the embedder's training photos: their evidence "
            f"is cross-fitted in {config.cross_fit_folds} folds, and the gate sees the 2D score profile only"
        )
        evidence += cross_fitted_evidence(
            catalog, rerank, own, own_scored, config.cross_fit_folds, max(config.pool_sizes), galleries,
            progress,
        )  # fmt: skip
        config = replace(config, input_kind=CROSS_FIT_GATE_INPUT)
    return evidence, config


def view_prefixes(queries: Sequence[LabelledQuery]) -> list[LabelledQuery]:
    """Each multi-view query's first 1, 2, ... views short of all, under its own query id: the
    requests a robot sends while it asks for another view (``another_view_may_settle``)."""
    return [replace(q, images=q.images[:n]) for q in queries for n in range(1, len(q.images))]


def view_prefix_evidence(
    catalog: IdentifyCatalog,
    rerank: RerankCatalog,
    queries: Sequence[LabelledQuery],
    config: GateTrainingConfig,
    galleries: Galleries | None,
    progress: Callable[[str], None],
) -> list[QueryEvidence]:
    """The evidence of ``view_prefixes(queries)``, for the calibrator alone: it answers a query's
    first view as well as all of them, and one view is less sure than three (K, the fusion and
    the gate keep learning from whole queries). Their folds are their query's (``query_groups``)."""
    prefixes = view_prefixes(queries)
    if not prefixes:
        return []
    progress(f"the calibrator also learns from {len(prefixes)} answers on a multi-view query's first views")
    return collect_evidence(catalog, rerank, prefixes, max(config.pool_sizes), galleries, geo_all_max=0)


def choose_k_and_fusion(
    evidence: list[QueryEvidence],
    item_of_reference: np.ndarray,
    config: GateTrainingConfig,
    progress: Callable[[str], None],
) -> RerankSettings:
    """K and the fusion by the ALWAYS policy's Recall@1, or config's fallback K and w where the
    evidence cannot teach a gate (``cannot_teach``)."""
    default = (config.fallback_pool_size, Fusion("linear", weight=config.fallback_fusion_weight))
    search = choose_rerank_settings(
        evidence, item_of_reference, config.pool_sizes, config.fusion_weights, default, seed=config.seed
    )
    choice, grid, default_held = search.choice, search.grid, search.default_held
    learned = (  # for the ablation's row
        choice.fusion
        if choice.fusion.kind == "learned"
        else fit_learned_fusion(evidence, item_of_reference, choice.pool_size)
    )
    hit_2d = top1_hits(evidence, item_of_reference)
    hit_choice = top1_hits(evidence, item_of_reference, choice.pool_size, choice.fusion)
    too_easy, reason = cannot_teach(
        hit_2d, hit_choice, config.max_teachable_recall, config.min_changed_queries
    )
    if too_easy:
        choice = next(c for c in grid if (c.pool_size, c.fusion) == default)
    progress(
        f"re-ranking settings: K={choice.pool_size}, {choice.fusion.describe()} "
        f"(ALWAYS Recall@1 {choice.recall_at_1:.3f} on {len(evidence)} calibration queries; "
        f"the grid ranged {min(c.recall_at_1 for c in grid):.3f}-{max(c.recall_at_1 for c in grid):.3f})"
        + (" [fallback]" if too_easy else " [the default: none beat it beyond chance]" * default_held)
    )
    if search.sibling_order is not None and not too_easy:
        progress(text_weight_line(search.sibling_order, choice.fusion.text_weight))
    return RerankSettings(
        choice, grid, default_held, learned, hit_2d, hit_choice, too_easy, reason, search.sibling_order
    )


def text_weight_line(order: tuple[int, int], weight: float) -> str:
    """What gate training says of the text weight it chose from the words' (wins, losses) among siblings."""
    wins, losses = order
    said = f"the words told the item from its siblings on {wins} calibration queries and not on {losses}"
    if weight > 0:
        return f"text weight {weight:g}: {said} (beyond chance)"
    if beyond_chance(wins, losses):
        return f"text weight 0: {said}, but every weight lost top answers"
    return f"text weight 0: {said} (within chance)"


def choose_margin(
    evidence: list[QueryEvidence],
    item_of_reference: np.ndarray,
    settings: RerankSettings,
    config: GateTrainingConfig,
    progress: Callable[[str], None],
) -> tuple[RerankSettings, list[MarginChoice]]:
    """The settings with the pool margin chosen at their K and fusion (``choose_pool_margin``), and
    every candidate's figures; none where the photos look like the embedder's own (``too_easy``):
    their 2D errors, by which a margin is judged, are not production's."""
    if not config.pool_margins:
        return settings, []
    if settings.too_easy:
        progress("pool margin: none, every pool reference verified (these queries cannot judge one)")
        return settings, []
    choice = settings.choice
    margin, grid = choose_pool_margin(evidence, item_of_reference, choice, config.pool_margins)
    table = ", ".join(
        f"{'all' if c.margin is None else c.margin} {c.recall_at_1:.3f} ({c.mean_pairs:.1f})" for c in grid
    )
    progress(
        f"pool margin: {'none, every pool reference verified' if margin is None else margin} "
        f"(ALWAYS Recall@1 and references verified per query, by margin: {table})"
    )
    hits = top1_hits(with_pool_margin(evidence, margin), item_of_reference, choice.pool_size, choice.fusion)
    return replace(settings, choice=replace(choice, pool_margin=margin), hit_choice=hits), grid


def train_or_fall_back(
    evidence: list[QueryEvidence],
    item_of_reference: np.ndarray,
    settings: RerankSettings,
    config: GateTrainingConfig,
    progress: Callable[[str], None],
) -> TrainedGate | MarginRule:
    """The gate trained on the evidence's labels, or, where none can be taught or the trained one
    finds no threshold that pays, the margin rule within the fallback budget (never re-rank where
    re-ranking them all loses beyond chance)."""
    reason = settings.reason
    if not reason:
        features, labels, hits = label_evidence(
            evidence, item_of_reference, settings.choice, config.label_rule, config.input_kind
        )
        progress(
            f"labelled {len(labels)} queries ({config.label_rule} rule): "
            f"{int(labels.sum())} gain from re-ranking; "
            f"Recall@1 where the gate holds {hits[0].mean():.3f}, re-ranked {hits[1].mean():.3f}"
        )
        gate = train_gate(features, labels, config, hits)
        selection = gate.stats["threshold_selection"]
        progress(
            f"trained the gate: {gate.stats['epochs_run']} epochs (best {gate.stats['best_epoch']}), "
            f"loss {gate.stats['loss_first']:.3f} -> {gate.stats['loss_last']:.3f}; threshold "
            f"{gate.threshold:.3f} {selection}"
        )
        if selection["fire_rate"] == 0.0 and hits[1].mean() > hits[0].mean():
            reason = "the trained gate found no threshold that pays, though re-ranking every query does"
        else:
            return gate
    # only a loss beyond chance is evidence against re-ranking: otherwise the budget still goes
    # to the least certain answers (too easy: the choice is the default, and it always pays)
    pays = settings.too_easy or not beats(settings.hit_2d, settings.hit_choice)
    if not pays:
        reason += (
            f"; and re-ranking them all lowers Recall@1 beyond chance ({settings.hit_2d.mean():.3f} in 2D, "
            f"{settings.choice.recall_at_1:.3f} with these settings), so AUTO does not re-rank"
        )
    budget = config.max_fire_rate if config.fallback_fire_rate is None else config.fallback_fire_rate
    rule_gate = margin_rule(evidence, budgeted_share(budget, len(evidence)) if pays else 0.0, reason)
    rule = (
        f"re-rank when the 2D top item leads by at most {rule_gate.max_margin:.4f} "
        f"({rule_gate.stats['fire_rate']:.2f} of these queries)"
        if pays
        else "never re-rank"
    )
    progress(f"no learned gate: {reason}. Fallback: {rule}")
    return rule_gate


def fit_answer_calibrator(
    all_evidence: list[QueryEvidence],
    catalog: IdentifyCatalog,
    choice: RerankChoice,
    gate: TrainedGate | MarginRule,
    confidence: ConfidenceConfig | None,
    progress: Callable[[str], None],
) -> Calibrator | None:
    """The answer's calibrator on every query (unknown items' included), re-ranked where ``gate``
    fires; None, said why, where it cannot be fitted."""
    fired = [gate_decision(gate, e.stage, RerankPolicy.AUTO)[0] for e in all_evidence]
    calibrator, why = fit_calibrator(
        all_evidence, catalog.index, choice.pool_size, choice.fusion, fired, confidence,
        catalog.text if catalog.reads_words else None,
    )  # fmt: skip
    if calibrator is None:
        progress(f"no calibrator: {why}; answers will have no confidence (verdict UNSPECIFIED)")
    else:
        report_calibrator(calibrator, progress)
    return calibrator


def report_calibrator(calibrator: Calibrator, progress: Callable[[str], None]) -> None:
    """The calibrator's operating points and whether these answers can show its target precision."""
    point, stats = calibrator.stats["operating_point"], calibrator.stats
    relative = stats.get("relative_heads") and (
        f" and {', '.join(h['method'] for h in stats['relative_heads'])} relative heads "
        f"({len(calibrator.relative_features)} features)"
    )
    progress(
        f"calibrator: {', '.join(h['method'] for h in stats['heads'])} heads ({len(calibrator.features)} "
        f"features){relative or ''}; threshold "
        f"{calibrator.threshold:.4f} for precision {stats['target_precision']} (out of fold: precision "
        f"{format_figure(point['precision'])} on {point['identified']} answers, 95% lower bound "
        f"{format_figure(point['precision_lower_95'])}, coverage {point['coverage']:.3f}), "
        f"AUROC known vs unknown {format_figure(stats['auroc_known_vs_unknown'])} "
        f"(90% interval over items {format_figure(stats['auroc_interval_90'])})"
    )
    absent = stats["absence_point"]
    if stats.get("stand_in_unknown_queries"):
        progress(
            f"no calibration query of an item the catalog lacks: the heads also learned from "
            f"{stats['stand_in_unknown_queries']} known items' queries answered with their item left out, "
            f"standing in for unknown items at a share of {absent['expected_unknown_share']:.2f}"
        )
    if calibrator.absent_threshold is None:
        progress(f"NOT_IN_CATALOG: never ({absent['why']}); answers not vouched for are AMBIGUOUS")
    else:
        progress(
            f"NOT_IN_CATALOG at in-catalog confidence <= {calibrator.absent_threshold:.4f} for precision "
            f"{absent['target_precision']} at an unknown share of {absent['expected_unknown_share']:.2f} "
            f"(out of fold: precision {format_figure(absent['precision'])} on {absent['not_in_catalog']} "
            f"answers, 95% lower bound {format_figure(absent['precision_lower_95'])}; of the unknown and "
            f"left-out items' answers {absent['unknown_answered']:.2f}, of the known items' "
            f"{absent['known_answered']:.2f})"
        )
    target, lower = stats["target_precision"], point["precision_lower_95"]
    if lower is None or lower < target:
        needed = answers_to_show(target)
        progress(
            f"these calibration answers cannot show precision {target} "
            + (f"(that takes {needed} right IDENTIFIED answers): " if needed else "(no sample can): ")
            + "IDENTIFIED rests on the calibrator's probabilities; calibrate on more photos to check it"
        )


def train_and_publish(
    bundle_path: Path,
    queries: Sequence[LabelledQuery],
    config: GateTrainingConfig,
    progress: Callable[[str], None] = print,
    galleries: Galleries | None = None,
    max_queries: int | None = None,
    confidence: ConfidenceConfig | None = None,
    staged: bool = False,
) -> Manifest:
    """Calibrate on the queries (a ``config.seed`` sample of ``max_queries``; those the embedder
    was fitted on get cross-fitted evidence, or are left out), train the gate, fit the answer's
    calibrator, publish (``staged``: stage for ``roboeye bundle promote``)."""
    fitted = IdentifyCatalog.load(bundle_path)
    bundle = fitted.manifest
    rerank = RerankCatalog.load(bundle.directory)
    own, own_scored, fresh = sample_calibration_queries(bundle, queries, config, max_queries, progress)
    catalog, embedded, parts = choose_stage_one(
        fitted, embed_queries(fitted, fresh, progress), galleries, progress
    )
    all_evidence, config = calibration_evidence(
        catalog, rerank, embedded, own, own_scored, config, galleries, progress
    )
    item_of_reference = catalog.index.item_of_reference
    evidence = in_catalog_evidence(all_evidence, item_of_reference)  # step 4 sees all
    if len(evidence) < len(all_evidence):
        progress(f"{len(all_evidence) - len(evidence)} queries of items not in the catalog: calibrator only")
    settings = choose_k_and_fusion(evidence, item_of_reference, config, progress)
    settings, margins = choose_margin(evidence, item_of_reference, settings, config, progress)
    margin = settings.choice.pool_margin
    evidence, all_evidence = with_pool_margin(evidence, margin), with_pool_margin(all_evidence, margin)
    gate = train_or_fall_back(evidence, item_of_reference, settings, config, progress)
    training = {
        "queries": len(evidence),
        "cross_fitted_queries": len(own_scored),
        "config": asdict(config),
        "rerank_grid": [c.as_dict() for c in settings.grid],
        # whether config's fallback K and w held, no grid point beating them beyond chance
        "rerank_default_held": settings.default_held,
        "text_sibling_order": None
        if settings.sibling_order is None
        else dict(zip(("wins", "losses"), settings.sibling_order, strict=True)),
        "learned_fusion": settings.learned_fusion.as_dict() if settings.learned_fusion else None,
        "pool_margins": [asdict(c) for c in margins],
        "part_weights": parts and part_weights_record(parts),
    }
    prefixes = view_prefix_evidence(catalog, rerank, fresh, config, galleries, progress)
    all_evidence += with_pool_margin(prefixes, margin)
    calibrator = fit_answer_calibrator(all_evidence, catalog, settings.choice, gate, confidence, progress)
    reweighted = catalog if catalog is not fitted else None  # the index is rewritten only if it changed
    manifest = publish_with_gate(bundle, gate, training, settings.choice, reweighted, calibrator, staged)
    progress(f"{'staged' if staged else 'published'} {manifest.directory}")
    return manifest
