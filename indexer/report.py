"""``roboeye eval --report DIR``: an HTML page with the ablation table, a Recall@k plot, the open-set
figures with a risk-coverage plot (when the bundle has a calibrator) and sample queries.

Everything is drawn with OpenCV into PNGs beside ``index.html`` (no plotting
library needed). Sample queries are drawn with a fixed seed, failures of the
answered ranking first; each shows the query, its top 5 before and after
re-ranking (true item framed green, others red) with scores, and the inlier
correspondences of the query with the top item after re-ranking.
"""

from __future__ import annotations

import html
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from indexer.ablation import Ablation
from indexer.evaluate import format_figure, recall_at_k
from indexer.evidence import QueryEvidence, verified_geo_mask
from roboeye.answers import describe_words
from roboeye.identify import IdentifyCatalog
from roboeye.images import ImageLimits, decode_image, resize_long_side
from roboeye.rerank import RerankCatalog

THUMB = 120  # thumbnail side, pixels
PLOT_K = 10  # Recall@1..PLOT_K on the plot
GREEN, RED, GREY = (40, 170, 40), (200, 40, 40), (90, 90, 90)  # RGB
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (23, 190, 207)]


def _save(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")


def _thumb(rgb: np.ndarray, caption: list[str], frame: tuple[int, int, int] | None) -> np.ndarray:
    """A THUMB x THUMB letterboxed image with a coloured frame and caption lines below."""
    h, w = rgb.shape[:2]
    scale = THUMB / max(h, w)
    small = cv2.resize(
        rgb, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA
    )
    tile = np.full((THUMB + 16 * len(caption) + 4, THUMB, 3), 255, np.uint8)
    y0, x0 = (THUMB - small.shape[0]) // 2, (THUMB - small.shape[1]) // 2
    tile[y0 : y0 + small.shape[0], x0 : x0 + small.shape[1]] = small
    if frame is not None:
        cv2.rectangle(tile, (1, 1), (THUMB - 2, THUMB - 2), frame, 4)
    for i, line in enumerate(caption):
        cv2.putText(
            tile, line[:20], (2, THUMB + 14 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.38, GREY, 1, cv2.LINE_AA
        )
    return tile


def _row(tiles: Sequence[np.ndarray], gap: int = 6) -> np.ndarray:
    height = max(t.shape[0] for t in tiles)
    parts = []
    for t in tiles:
        parts.append(np.pad(t, ((0, height - t.shape[0]), (0, gap), (0, 0)), constant_values=255))
    return np.hstack(parts)


def recall_plot(ablation: Ablation, truths: Sequence[str], names: Sequence[str], path: Path) -> None:
    """Recall@k (k = 1..PLOT_K) per configuration, one coloured polyline each, with a legend."""
    width, height, left, top, bottom = 900, 420, 60, 20, 50
    plot_w, plot_h = 460, height - top - bottom
    canvas = np.full((height, width, 3), 255, np.uint8)
    cv2.rectangle(canvas, (left, top), (left + plot_w, top + plot_h), GREY, 1)
    for i in range(6):
        y = top + plot_h - round(plot_h * i / 5)
        cv2.line(canvas, (left - 4, y), (left + plot_w, y), (225, 225, 225), 1)
        cv2.putText(canvas, f"{i / 5:.1f}", (left - 36, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, GREY, 1)
    xs = [left + round(plot_w * (k - 1) / (PLOT_K - 1)) for k in range(1, PLOT_K + 1)]
    for k, x in zip(range(1, PLOT_K + 1), xs, strict=True):
        cv2.putText(canvas, str(k), (x - 4, top + plot_h + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, GREY, 1)
    cv2.putText(canvas, "k", (left + plot_w // 2, height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, GREY, 1)
    cv2.putText(canvas, "Recall@k", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, GREY, 1)
    for n, name in enumerate(names):
        colour = PALETTE[n % len(PALETTE)]
        values = [recall_at_k(ablation.rankings[name], truths, k) for k in range(1, PLOT_K + 1)]
        points = np.array([[x, top + plot_h - round(plot_h * v)] for x, v in zip(xs, values, strict=True)])
        cv2.polylines(canvas, [points.astype(np.int32)], False, colour, 2, cv2.LINE_AA)
        for p in points:
            cv2.circle(canvas, (int(p[0]), int(p[1])), 3, colour, -1)
        y = top + 12 + 22 * n
        cv2.line(canvas, (left + plot_w + 14, y - 4), (left + plot_w + 34, y - 4), colour, 3)
        label = f"{name[:44]} ({values[0]:.2f})"
        cv2.putText(canvas, label, (left + plot_w + 38, y), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1)
    _save(path, canvas)


def risk_coverage_plot(open_set: dict[str, Any], path: Path) -> None:
    """Risk (share of wrong top items) against coverage (share of answers kept, most confident first),
    with the operating point's IDENTIFIED answers as a dot."""
    width, height, left, top, bottom = 560, 380, 60, 20, 50
    plot_w, plot_h = width - left - 20, height - top - bottom
    canvas = np.full((height, width, 3), 255, np.uint8)
    cv2.rectangle(canvas, (left, top), (left + plot_w, top + plot_h), GREY, 1)
    curve = open_set["risk_coverage"]
    max_risk = max(0.05, max(r for _, r in curve))  # the y axis reaches the curve's worst risk

    def point(coverage: float, risk: float) -> tuple[int, int]:
        return left + round(plot_w * coverage), top + plot_h - round(plot_h * risk / max_risk)

    for i in range(6):
        x, y = point(i / 5, 0)[0], point(0, max_risk * i / 5)[1]
        cv2.line(canvas, (left, y), (left + plot_w, y), (225, 225, 225), 1)
        cv2.putText(
            canvas, f"{max_risk * i / 5:.2f}", (left - 44, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, GREY, 1
        )
        cv2.putText(
            canvas, f"{i / 5:.1f}", (x - 10, top + plot_h + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, GREY, 1
        )
    cv2.putText(
        canvas, "coverage", (left + plot_w // 2 - 30, height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, GREY, 1
    )
    cv2.putText(canvas, "risk (wrong top item)", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, GREY, 1)
    points = np.array([point(c, r) for c, r in curve], np.int32)
    cv2.polylines(canvas, [points], False, PALETTE[0], 2, cv2.LINE_AA)
    if open_set["identified_precision"] is not None:
        operating = point(open_set["identified_coverage"], 1 - open_set["identified_precision"])
        cv2.circle(canvas, operating, 6, PALETTE[3], -1)
        cv2.putText(
            canvas,
            "IDENTIFIED",
            (operating[0] + 8, operating[1] - 8),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            PALETTE[3],
            1,
        )
    _save(path, canvas)


def _open_set_html(open_set: dict[str, Any] | None, out: Path) -> str:
    if open_set is None:
        return "<h2>Open set</h2><p>The bundle has no calibrator: answers carry no confidence or verdict.</p>"
    risk_coverage_plot(open_set, out / "risk_coverage.png")
    rows = "".join(
        f"<tr><td>{html.escape(k)}</td><td>{_cell(v)}</td></tr>"
        for k, v in open_set.items()
        if k != "risk_coverage"
    )
    return (
        f"<h2>Open set (AUTO answers, the bundle's operating point)</h2><table>{rows}</table>"
        '<img src="risk_coverage.png" alt="risk against coverage">'
    )


def _matches_image(query: np.ndarray, reference: np.ndarray, pairs: np.ndarray, long_side: int) -> np.ndarray:
    """Query | reference side by side, in the scorer's resized frame, with an inlier line per pair."""
    a, b = resize_long_side(query, long_side), resize_long_side(reference, long_side)
    height = max(a.shape[0], b.shape[0])
    a = np.pad(a, ((0, height - a.shape[0]), (0, 8), (0, 0)), constant_values=255)
    b = np.pad(b, ((0, height - b.shape[0]), (0, 0), (0, 0)), constant_values=255)
    canvas = np.ascontiguousarray(np.hstack([a, b]))
    offset = a.shape[1]
    rng = np.random.default_rng(0)
    for qx, qy, rx, ry in pairs[:150]:
        colour = tuple(int(c) for c in rng.integers(40, 230, 3))
        p, q = (round(float(qx)), round(float(qy))), (round(float(rx)) + offset, round(float(ry)))
        cv2.line(canvas, p, q, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 3, colour, 1)
        cv2.circle(canvas, q, 3, colour, 1)
    return canvas


def _sample(
    evidence: Sequence[QueryEvidence], answered: Sequence[list[str]], count: int, seed: int
) -> list[int]:
    """Indices of ``count`` queries, seeded: failures (true item not first) first, then successes."""
    order = list(range(len(evidence)))
    random.Random(seed).shuffle(order)
    failures = [i for i in order if answered[i][:1] != [evidence[i].truth]]
    return (failures + [i for i in order if i not in set(failures)])[:count]


def compared_rankings(ablation: Ablation) -> tuple[str, str, list[str]]:
    """(the ranking before re-ranking, the one after, every ranking the Recall@k plot draws): after is
    the gated policy where the table has one, else ALWAYS."""
    k = ablation.bundle_pool
    before_name = "2D only"
    gated = [r.name for r in ablation.rows if r.name.startswith("gated")]
    after_name = gated[0] if gated else ablation.always_name
    plotted = [before_name, *(r.name for r in ablation.rows if r.name.startswith("geometric only"))]
    plotted += [
        f"always re-rank top {k}, geometric order",
        ablation.always_name,
    ]
    plotted += gated + [r.name for r in ablation.rows if r.name.startswith("oracle")]
    return before_name, after_name, [n for n in dict.fromkeys(plotted) if n in ablation.rankings]


class _SampleDrawer:
    """Draws one sample query's section: its top 5 before and after re-ranking, the inliers with the
    answered item and the words read; the PNGs go beside the page."""

    def __init__(
        self, out: Path, catalog: IdentifyCatalog, rerank: RerankCatalog, ablation: Ablation
    ) -> None:
        self.out, self.rerank, self.ablation = out, rerank, ablation
        self.items = catalog.index.item_of_reference
        self.before_name, self.after_name, _ = compared_rankings(ablation)
        self.limits = ImageLimits()
        sift_side = getattr(getattr(rerank.scorer, "cfg", None), "sift", None)
        self.long_side = getattr(sift_side, "long_side", 480)

    def reference_image(self, ref: int) -> np.ndarray:
        return decode_image(self.rerank.store.image_bytes(ref), self.limits, "reference")

    def section(self, n: int, i: int, ev: QueryEvidence) -> str:
        """The HTML of sample ``n``, the ablation's query ``i``."""
        query_rgb = decode_image(ev.query.images[0].read_bytes(), self.limits, ev.query.query_id)
        best_ref: dict[str, int] = {}
        position = {}
        for pos, ref in enumerate(ev.ref_ids.tolist()):
            best_ref.setdefault(self.items[ref], ref)
            position.setdefault(self.items[ref], pos)
        strips = {
            label: self.ranking_strip(n, i, ev, query_rgb, label, name, best_ref, position)
            for label, name in (("before", self.before_name), ("after", self.after_name))
        }
        top_item = self.ablation.rankings[self.after_name][i][0]
        verdict = "correct" if top_item == ev.truth else "wrong"
        return (
            f"<section><h3>{html.escape(ev.query.query_id)}: true item {html.escape(ev.truth)}, "
            f"answer {html.escape(top_item)} ({verdict}); gate {self.gate_label(i, ev)}</h3>"
            f"<p>Before re-ranking ({html.escape(self.before_name)}):</p>"
            f'<img src="{strips["before"]}" alt="before">'
            f'<p>After ({html.escape(self.after_name)}):</p><img src="{strips["after"]}" alt="after">'
            f"{self.matches_html(n, query_rgb, top_item, best_ref[top_item])}{self.words_html(ev)}</section>"
        )

    def ranking_strip(
        self,
        n: int,
        i: int,
        ev: QueryEvidence,
        query_rgb: np.ndarray,
        label: str,
        name: str,
        best_ref: dict[str, int],
        position: dict[str, int],
    ) -> str:
        """Saves the query and ranking ``name``'s top 5 (true item framed green) as one PNG; its name."""
        checked = verified_geo_mask(ev, min(self.ablation.bundle_pool, len(ev.geo)))  # what stage two scored
        tiles = [_thumb(query_rgb, ["query", ev.truth[:20]], None)]
        for rank, item in enumerate(self.ablation.rankings[name][i][:5], start=1):
            ref, pos = best_ref[item], position[item]
            geo = f"{ev.geo[pos]:.2f}" if pos < len(checked) and checked[pos] and label == "after" else "-"
            frame = GREEN if item == ev.truth else RED
            tiles.append(
                _thumb(
                    self.reference_image(ref),
                    [f"{rank}. {item}", f"2D {ev.ref_scores[pos]:.3f} geo {geo}"],
                    frame,
                )
            )
        strip = f"q{n:02d}_{label}.png"
        _save(self.out / strip, _row(tiles))
        return strip

    def matches_html(self, n: int, query_rgb: np.ndarray, top_item: str, top_ref: int) -> str:
        """The inlier correspondences with the answered item's reference ("" for a scorer without)."""
        scorer = self.rerank.scorer
        if not hasattr(scorer, "inliers"):
            return ""
        count, pairs = scorer.inliers(scorer.prepare_query(query_rgb), self.rerank.store.reference(top_ref))
        match_file = f"q{n:02d}_matches.png"
        image = _matches_image(query_rgb, self.reference_image(top_ref), pairs, self.long_side)
        _save(self.out / match_file, image)
        return (
            f"<p>{count} inliers, query (left) vs top item {html.escape(top_item)} (right):</p>"
            f'<img src="{match_file}" alt="correspondences">'
        )

    def words_html(self, ev: QueryEvidence) -> str:
        """The words read on the query and each pool item's agreement ("" where none were read)."""
        text = ev.text_evidence(self.items, self.ablation.bundle_pool)
        if text is None:
            return ""
        read = ", ".join(w.display for w in ev.words or []) or "none"
        rows = "".join(
            f"<li>{html.escape(item)}: {m.score:+.2f} "
            f"{html.escape(describe_words(m.matched, m.contradicting))}</li>"
            for item, m in text.items()
            if m.matched or m.contradicting
        )
        return f"<p>Words read on the query: {html.escape(read)}</p><ul>{rows}</ul>"

    def gate_label(self, i: int, ev: QueryEvidence) -> str:
        """The gate's probability and whether it fired, "-" where the query met no gate."""
        fired = self.ablation.fired[i] if self.ablation.fired else False
        gate = "-" if ev.gate_fired is None else ("fired" if fired else "held")
        if ev.gate_probability is not None:
            gate = f"{ev.gate_probability:.3f} ({gate})"
        return gate


def _summary_html(ablation: Ablation) -> str:
    """The ablation table, one row per configuration."""
    header = "".join(f"<th>{html.escape(str(h))}</th>" for h in ablation.rows[0].as_dict())
    body = "".join(
        "<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row.as_dict().values()) + "</tr>"
        for row in ablation.rows
    )
    return f"<h2>Summary</h2><table><tr>{header}</tr>{body}</table>"


def write_report(
    out: Path,
    catalog: IdentifyCatalog,
    rerank: RerankCatalog,
    evidence: Sequence[QueryEvidence],
    ablation: Ablation,
    title: str,
    samples: int = 12,
    seed: int = 0,
    open_set: dict[str, Any] | None = None,
) -> Path:
    """Write ``out/index.html`` and its PNGs; returns the page's path. ``open_set``: the figures of
    ``open_set_figures`` for these queries (None: the bundle has no calibrator)."""
    out.mkdir(parents=True, exist_ok=True)
    _, after_name, plotted = compared_rankings(ablation)
    recall_plot(ablation, [e.truth for e in evidence], plotted, out / "recall_at_k.png")
    drawer = _SampleDrawer(out, catalog, rerank, ablation)
    sections = [
        drawer.section(n, i, evidence[i])
        for n, i in enumerate(_sample(evidence, ablation.rankings[after_name], samples, seed))
    ]
    page = out / "index.html"
    page.write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>RoboEye evaluation</title>"
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}td:first-child{text-align:left}"
        "img{max-width:100%}section{margin-bottom:2em}</style></head><body>"
        f"<h1>RoboEye evaluation</h1><p>{html.escape(title)}: {ablation.queries} queries, "
        f"{html.escape(ablation.gallery)} gallery, bundle K={ablation.bundle_pool}, "
        f"fusion {ablation.fusion.describe()}, gate labels {ablation.label_rule}.</p>"
        f"{_summary_html(ablation)}"
        '<h2>Recall@k</h2><img src="recall_at_k.png" alt="Recall at k per configuration">'
        f"{_open_set_html(open_set, out)}"
        f"<h2>Sample queries (seed {seed}, failures first)</h2>{''.join(sections)}</body></html>"
    )
    return page


def _cell(value: object) -> str:
    return html.escape(format_figure(value))
