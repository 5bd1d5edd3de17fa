"""The text verifier in the answer: the words read on the query re-order siblings, gate the verdict
and cross the wire; the catalog's words are built into the bundle (``roboeye.text`` is tested in
``test_text.py``, the reader in ``test_text_reader.py``)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from roboeye.answers import Ambiguity, Identification, Match, StageTimings, StageTwoScores, Verdict
from roboeye.confidence import ANSWER_FEATURES, UNREACHABLE, Calibrator, Head
from roboeye.errors import BundleError
from roboeye.identify import StageOne, siblings_in_contention, top_told_by_words, words_only
from roboeye.ranking import Fusion, RankedItem, rank_items
from roboeye.text import CatalogText, TextMatch, words_of
from services.common.convert import (
    from_proto_identification,
    from_proto_rerank_response,
    to_proto_identification,
    to_proto_rerank_response,
)

# references 0, 1 of the blueberry soyghurt, 2 of the vanilla one, 3 of a milk of another brand
ITEMS = np.array(["alpro-blueberry", "alpro-blueberry", "alpro-vanilla", "arla-milk"], dtype=object)
TEXT_WORDS = {
    "alpro-blueberry": words_of(["alpro", "Blueberry Soyghurt"]),
    "alpro-vanilla": words_of(["alpro", "Vanilla Soyghurt"]),
    "arla-milk": words_of(["Arla", "Mellanmjölk"]),
}
TEXT = CatalogText(TEXT_WORDS)


def _stage() -> tuple[np.ndarray, np.ndarray]:
    return np.array([0.90, 0.85, 0.86, 0.5], np.float32)[[0, 2, 1, 3]], np.array([0, 2, 1, 3])


def test_the_words_put_the_right_flavour_first_where_text_has_a_weight():
    scores, ids = _stage()
    geo = np.array([0.8, 0.8, 0.8, 0.1])  # geometry cannot tell the two packs apart
    text = TEXT.score(words_of(["alpro", "vanilla"]), ["alpro-blueberry", "alpro-vanilla", "arla-milk"])
    assert text["alpro-vanilla"].score > 0 > text["alpro-blueberry"].score
    unread = rank_items(scores, ids, ITEMS, geo, Fusion("linear", weight=0.5), text)
    assert unread[0].item_id == "alpro-blueberry"  # text weight 0: the words do not count
    read = rank_items(scores, ids, ITEMS, geo, Fusion("linear", weight=0.5, text_weight=0.5), text, TEXT)
    assert [i.item_id for i in read][:2] == ["alpro-vanilla", "alpro-blueberry"]
    assert read[0].text.matched[0] == "Vanilla" and "Vanilla" in read[1].text.contradicting
    for kind in ("rrf", "learned"):
        coefficients = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0) if kind == "learned" else ()
        fusion = Fusion(kind, coefficients=coefficients, text_weight=1.0)
        assert rank_items(scores, ids, ITEMS, geo, fusion, text, TEXT)[0].item_id == "alpro-vanilla"
    with pytest.raises(ValueError, match="catalog's text"):
        rank_items(scores, ids, ITEMS, geo, fusion, text)


def test_the_words_re_order_siblings_and_lift_no_item_over_another_brands():
    # a milk of another brand, with no sibling in the pool, first in 2D; the soyghurts' word "alpro"
    # seen, which only one of them shows where the other's record lacks it
    text = CatalogText({**TEXT_WORDS, "alpro-vanilla": words_of(["Vanilla Soyghurt"])})
    scores, ids = np.array([0.90, 0.88, 0.86, 0.5], np.float32), np.array([3, 0, 2, 1])
    evidence = text.score(words_of(["alpro"]), ["arla-milk", "alpro-blueberry", "alpro-vanilla"])
    assert evidence["alpro-blueberry"].score > 0 == evidence["arla-milk"].score
    lead = evidence["alpro-blueberry"].score - evidence["alpro-vanilla"].score
    assert text.ranking_evidence(evidence) == pytest.approx(
        {"arla-milk": 0.0, "alpro-blueberry": 0.0, "alpro-vanilla": -lead}
    )
    ranked = rank_items(scores, ids, ITEMS, np.zeros(4), Fusion("linear", weight=0.0, text_weight=1.0),
                        evidence, text)  # fmt: skip
    assert [i.item_id for i in ranked] == ["arla-milk", "alpro-blueberry", "alpro-vanilla"]


def test_the_text_weight_round_trips_and_older_fusions_read_as_without_text():
    fusion = Fusion("linear", weight=0.25, text_weight=0.5)
    assert Fusion.from_dict(fusion.as_dict()) == fusion and fusion.weighs_text
    assert "text_weight" not in Fusion("linear").as_dict()  # an older reader sees the fusion it knows
    assert not Fusion.from_dict({"kind": "linear", "weight": 0.5}).weighs_text
    assert "text 0.5" in fusion.describe()
    with pytest.raises(ValueError, match="text weight"):
        Fusion("linear", text_weight=-1.0)


def test_siblings_in_contention_are_the_top_items_sharing_words_with_the_first():
    items = [RankedItem(i, 0.9, 0.9, None, n + 1, n) for n, i in enumerate(["alpro-blueberry", "arla-milk",
                                                                              "alpro-vanilla"])]  # fmt: skip
    assert siblings_in_contention(TEXT, items) == ["alpro-vanilla"]
    assert siblings_in_contention(TEXT, items[:2]) == []
    assert siblings_in_contention(None, items) == []


def test_words_read_where_the_gate_held_keep_the_2d_order_and_weigh_the_text():
    scores, ids = _stage()
    geo = np.array([0.1, 0.9, 0.1, 0.1])  # geometry would put the vanilla pack first
    text = TEXT.score(words_of(["alpro", "blueberry"]), ["alpro-blueberry", "alpro-vanilla", "arla-milk"])
    held = rank_items(scores, ids, ITEMS, geo, words_only(Fusion("linear", weight=0.5)), text)
    assert [i.item_id for i in held] == ["alpro-blueberry", "alpro-vanilla", "arla-milk"]  # the 2D order
    assert held[0].text.matched[0] == "Blueberry" and held[1].text.contradicting == ("Blueberry",)
    vanilla = TEXT.score(words_of(["alpro", "vanilla"]), ["alpro-blueberry", "alpro-vanilla", "arla-milk"])
    weighed = rank_items(scores, ids, ITEMS, geo, words_only(Fusion("rrf", text_weight=1.0)), vanilla, TEXT)
    assert weighed[0].item_id == "alpro-vanilla"  # the bundle's text weight still applies


def _confident(listed: int) -> Head:
    f = len(ANSWER_FEATURES)
    return Head(listed, (0.0,) * f, (1.0,) * f, (0.0,) * f + (math.log(0.999 / 0.001),))


def test_identified_needs_the_words_to_favour_the_top_item_over_its_siblings():
    calibrator = Calibrator((_confident(1), _confident(2), _confident(3)), 0.99)
    similarity = np.zeros(4)
    items = [RankedItem(i, 0.9, 0.9, 0.8, n + 1, n) for n, i in enumerate(["alpro-blueberry", "arla-milk",
                                                                             "alpro-vanilla"])]  # fmt: skip
    assert calibrator.assess(items, True, similarity).verdict is Verdict.IDENTIFIED  # no sibling rule
    unread = calibrator.assess(items, True, similarity, siblings=["alpro-vanilla"])
    assert unread.verdict is Verdict.AMBIGUOUS and unread.ambiguity is Ambiguity.LABEL
    assert unread.ambiguous_item_ids == ["alpro-blueberry", "arla-milk", "alpro-vanilla"]
    items[0].text, items[2].text = TextMatch(0.5, ("Blueberry",), ()), TextMatch(-0.5, (), ("Blueberry",))
    read = calibrator.assess(items, True, similarity, siblings=["alpro-vanilla"])
    assert read.verdict is Verdict.IDENTIFIED
    items[0].text = TextMatch(-0.6, (), ("Vanilla",))  # the words speak for the sibling
    assert calibrator.assess(items, True, similarity, siblings=["alpro-vanilla"]).verdict is Verdict.AMBIGUOUS
    # more of its words seen than of the sibling's, but one of the sibling's too: not settled
    items[0].text = TextMatch(0.3, ("Yofu", "alpro"), ("Vanilla",))
    items[2].text = TextMatch(0.2, ("Vanilla", "alpro"), ("Yofu",))
    assert calibrator.assess(items, True, similarity, siblings=["alpro-vanilla"]).verdict is Verdict.AMBIGUOUS


def test_a_third_packs_word_that_both_siblings_lack_does_not_tell_them_apart():
    # no brands: siblings share a word; "drink" makes the juice a sibling of the strawberry drink
    # only, and its "Apelsin" read off the pack beside them is a word neither Yoggi has
    text = CatalogText(
        {
            "yoggi-vanilla": words_of(["Yoggi Vanilla"]),
            "yoggi-drink": words_of(["Yoggi Jordgubb Drink"]),
            "apelsin-drink": words_of(["Apelsin Drink"]),
        },
        printed=["yoggi-vanilla", "yoggi-drink", "apelsin-drink"],
    )
    pool = ["yoggi-vanilla", "yoggi-drink", "apelsin-drink"]
    calibrator = Calibrator((_confident(1), _confident(2), _confident(3)), 0.99)

    def verdict(read: list[str]) -> Verdict:
        evidence = text.score(words_of(read), pool)
        items = [RankedItem(i, 0.9, 0.9, 0.8, n + 1, n, evidence[i]) for n, i in enumerate(pool)]
        siblings = siblings_in_contention(text, items)
        assert siblings == ["yoggi-drink"]
        by_words = top_told_by_words(text, items)
        return calibrator.assess(items, True, np.zeros(3), None, siblings, by_words).verdict

    assert verdict(["YOGGI", "APELSIN"]) is Verdict.AMBIGUOUS  # against the drink, not for Vanilla
    assert verdict(["YOGGI", "VANILLA"]) is Verdict.IDENTIFIED  # a word of its own the drink lacks


def test_a_pack_that_shows_words_is_identified_only_where_some_of_them_were_seen():
    calibrator = Calibrator((_confident(1), _confident(2), _confident(3)), 0.99)
    items = [RankedItem(i, 0.9, 0.9, 0.8, n + 1, n) for n, i in enumerate(["alpro-blueberry", "arla-milk"])]
    unread = calibrator.assess(items, True, np.zeros(4), by_words=True)
    assert unread.verdict is Verdict.AMBIGUOUS and unread.ambiguous_item_ids == ["alpro-blueberry"]
    assert unread.ambiguity is Ambiguity.LABEL
    items[0].text = TextMatch(0.0, (), ())  # read, but none of its words seen
    assert calibrator.assess(items, True, np.zeros(4), by_words=True).verdict is Verdict.AMBIGUOUS
    items[0].text = TextMatch(0.0, ("Blueberry",), ())  # no sibling to tell it from: a score of 0
    assert calibrator.assess(items, True, np.zeros(4), by_words=True).verdict is Verdict.IDENTIFIED
    items[0].text = None  # a catalog title alone (a fruit's): its look is the evidence
    assert calibrator.assess(items, True, np.zeros(4), by_words=False).verdict is Verdict.IDENTIFIED


def test_the_words_are_read_where_the_top_item_is_told_by_its_printed_words():
    text = CatalogText(TEXT_WORDS, printed=["alpro-blueberry", "arla-milk", "fruit"])
    assert text.prints_words("alpro-blueberry") and not text.prints_words("alpro-vanilla")
    assert not text.prints_words("fruit")  # no words of its own: nothing to read for
    assert text.told_by_words("alpro-blueberry")  # the vanilla soyghurt is its sibling
    assert text.prints_words("arla-milk") and not text.told_by_words("arla-milk")  # no sibling
    back = CatalogText.from_json(text.as_json())
    assert back.prints_words("arla-milk") and back.told_by_words("alpro-blueberry")
    older = {"words": text.as_json()["words"], "brands": {}}
    assert not CatalogText.from_json(older).prints_words("alpro-blueberry")
    later = CatalogText.from_json({**text.as_json(), "added_later": {"alpro-blueberry": 1}})  # unread
    assert later.words("alpro-blueberry") == text.words("alpro-blueberry")
    assert "added_later" not in later.items()
    with pytest.raises(BundleError, match="printed"):
        CatalogText.from_json({**older, "printed": "alpro-blueberry"})
    items = [RankedItem(i, 0.9, 0.9, None, n + 1, n) for n, i in enumerate(["alpro-blueberry", "arla-milk"])]
    assert top_told_by_words(text, items) and not top_told_by_words(text, items[1:])
    assert not top_told_by_words(None, items) and not top_told_by_words(text, [])


def test_the_cli_says_when_the_words_held_a_sure_answer_back():
    from roboeye_cli.identify import describe_verdict

    answer = Identification(
        [], False, None, False, "", "v1", StageTimings(), np.zeros(2), [], [], verdict=Verdict.AMBIGUOUS,
        confidence=0.999, confidence_threshold=0.99, ambiguous_item_ids=["alpro-blueberry"],
        ambiguity=Ambiguity.LABEL,
    )  # fmt: skip
    assert describe_verdict(answer).endswith("not settled by the words: alpro-blueberry")
    answer.ambiguity = Ambiguity.CANDIDATES
    assert describe_verdict(answer).endswith("  one of: alpro-blueberry")
    answer.ambiguity = Ambiguity.UNSURE
    assert describe_verdict(answer).endswith("  unsure, most like: alpro-blueberry")


def test_text_evidence_crosses_the_wire_both_ways():
    scores = StageTwoScores(
        np.array([0.5, 0.25], np.float32),
        {"a": TextMatch(0.5, ("Vanilj",), ()), "b": TextMatch(-0.5, (), ("Vanilj",))},
    )
    back = from_proto_rerank_response(to_proto_rerank_response("v1", scores), 2)
    np.testing.assert_array_equal(back.geometric, scores.geometric)
    assert list(back.text) == ["a", "b"]
    assert back.text["b"].contradicting == ("Vanilj",) and back.text["a"].score == pytest.approx(0.5)
    unread = from_proto_rerank_response(to_proto_rerank_response("v1", StageTwoScores(scores.geometric)), 2)
    assert unread.text is None
    with pytest.raises(Exception, match="2 scores for 3 references"):
        from_proto_rerank_response(to_proto_rerank_response("v1", scores), 3)
    answer = Identification(
        [Match("a", 0.9, 0.8, 0.7, 1, "a.jpg", 0.5, ["Vanilj"], []), Match("b", 0.5, 0.9, 0.2, 2, "b.jpg")],
        True, None, False, "", "v1", StageTimings(), np.zeros(0), ["b", "a"], [0.9, 0.8],
    )  # fmt: skip
    again = from_proto_identification(to_proto_identification(answer))
    assert again.matches[0].text_score == pytest.approx(0.5) and again.matches[0].matched_words == ["Vanilj"]
    assert again.matches[1].text_score is None and again.matches[1].matched_words == []
    # and onto the answers file, for each of the top items
    from indexer.csv_files import LabelledQuery
    from indexer.evaluate import ANSWER_COLUMNS, QueryOutcome, answer_rows

    answer.matches[1].contradicting_words = ["Vanilj"]
    [row] = answer_rows([QueryOutcome(LabelledQuery("q", "a", []), answer, 0.1)])
    words = {c: row[ANSWER_COLUMNS.index(c)] for c in ("words_1", "words_2", "words_3", "words_read")}
    assert words == {"words_1": "+Vanilj", "words_2": "-Vanilj", "words_3": "", "words_read": 1}
    for match in answer.matches:
        match.text_score = None
    [unread] = answer_rows([QueryOutcome(LabelledQuery("q", "a", []), answer, 0.1)])
    assert unread[ANSWER_COLUMNS.index("words_read")] == 0 and unread[ANSWER_COLUMNS.index("ambiguity")] == ""
    answer.verdict, answer.ambiguity = Verdict.AMBIGUOUS, Ambiguity.LABEL
    [held] = answer_rows([QueryOutcome(LabelledQuery("q", "a", []), answer, 0.1)])
    assert held[ANSWER_COLUMNS.index("ambiguity")] == "label"


def test_the_ablation_counts_same_brand_errors_and_rows_with_and_without_the_words():
    from indexer.ablation import ablation_table, brand_of, markdown_table, same_brand
    from indexer.csv_files import LabelledQuery
    from indexer.evidence import QueryEvidence

    scores, ids = _stage()
    stage = StageOne(np.zeros(2, np.float32), scores, ids, rank_items(scores, ids, ITEMS))
    geo = np.array([0.8, 0.8, 0.8, 0.1], np.float32)
    evidence = QueryEvidence(
        LabelledQuery("q", "alpro-vanilla", []), stage, geo, None, None, 0.1, 0.01, 0.001, 0.05, 0.02,
        words_of(["alpro", "vanilla"]), TEXT, 0.5,
    )  # fmt: skip
    assert brand_of("Alpro-Vanilla-Soyghurt") == brand_of("alpro_blueberry") == "alpro"
    branded = CatalogText({"red-beet": [], "red-pepper": [], "a": [], "b": []}, {"a": "ARLA", "b": "Arla Ko"})
    assert same_brand("a", "b", branded) and not same_brand("red-beet", "red-pepper", branded)
    assert same_brand("red-beet", "red-pepper", None)  # without brands, the first word of the ids
    table = ablation_table([evidence], ITEMS, Fusion("linear", weight=0.5), bundle_pool=4, pool_sizes=(4,))
    rows = {r.name: r for r in table.rows}
    assert rows["2D only"].same_brand_errors == 1  # the blueberry pack answered for the vanilla one
    without = rows["always re-rank top 4, fused w=0.5"]
    with_text = rows["always re-rank top 4, fused w=0.5 + text 0.5"]
    assert (without.recall[0], without.same_brand_errors) == (0.0, 1)
    assert (with_text.recall[0], with_text.same_brand_errors) == (1.0, 0)
    # 0.1 + 0.01 stage one, 0.05 + 4 x 0.02 geometry, 0.5 the read: paid for the verdict whatever the weight
    assert with_text.seconds_per_query == without.seconds_per_query == pytest.approx(0.74)
    assert "| same-brand errors |" in markdown_table(table)


def test_a_neighbouring_brands_words_count_neither_for_it_nor_against_the_siblings():
    pool = ["alpro-blueberry", "alpro-vanilla", "arla-milk"]
    shelf = TEXT.score(words_of(["alpro", "vanilla", "Arla"]), pool)  # an Arla pack beside it
    alone = TEXT.score(words_of(["alpro", "vanilla"]), pool)
    assert shelf["arla-milk"].score == 0 and shelf["arla-milk"].matched == ("Arla",)  # no sibling here
    assert shelf["alpro-vanilla"] == alone["alpro-vanilla"]
    assert "Arla" not in shelf["alpro-blueberry"].contradicting


def test_a_region_holds_the_lines_on_the_matched_item_and_bounds_the_read():
    from roboeye.backends.text_reader import Region

    def box(x: float, y: float) -> np.ndarray:  # a 20 x 10 px box centred on (x, y)
        return np.array([[x - 10, y - 5], [x + 10, y - 5], [x + 10, y + 5], [x - 10, y + 5]])

    outline = np.array([[100, 100], [200, 100], [200, 300], [100, 300]], np.float32)
    boxes = {"Vanilla": box(150, 200), "edge": box(205, 200), "apple": box(260, 200)}
    assert [t for t, b in boxes.items() if Region(outline, margin_px=10).holds(b)] == ["Vanilla", "edge"]
    assert [t for t, b in boxes.items() if Region(outline, margin_px=0).holds(b)] == ["Vanilla"]
    assert Region(outline, 10).bounds((400, 600)) == (90, 90, 210, 310)
    assert Region(outline, 10).bounds((250, 150)) == (90, 90, 150, 250)  # within the image
    assert Region(outline + 1000, 10).bounds((250, 150)) == (150, 250, 150, 250)  # off it: empty


def _read_query(truth: str, words: list[str]):
    from indexer.csv_files import LabelledQuery
    from indexer.evidence import QueryEvidence

    scores, ids = _stage()  # 2D: the blueberry pack first, the vanilla one a close second
    stage = StageOne(np.zeros(2, np.float32), scores, ids, rank_items(scores, ids, ITEMS))
    geo = np.array([0.8, 0.8, 0.8, 0.1], np.float32)  # geometry cannot tell the two packs apart
    return QueryEvidence(
        LabelledQuery("q", truth, []), stage, geo, None, None, 0.1, 0.01, 0.001, 0.05, 0.02,
        words_of(words), TEXT, 0.5,
    )  # fmt: skip


def test_calibration_weighs_the_words_where_they_tell_siblings_apart_beyond_chance():
    from indexer.calibration import choose_rerank_settings, sibling_order
    from indexer.gate_train import text_weight_line

    default = (4, Fusion("linear", weight=0.5))
    vanilla = [_read_query("alpro-vanilla", ["alpro", "vanilla"])] * 3  # 2D wrong, the words right
    search = choose_rerank_settings(vanilla, ITEMS, (4,), (0.5,), default)
    assert search.default_held and search.sibling_order == (3, 0)  # 3 to 0: beyond chance
    assert search.choice.fusion == Fusion("linear", weight=0.5, text_weight=0.25)  # the least that fixes all
    assert search.choice.recall_at_1 == 1.0
    assert [c.fusion.text_weight for c in search.grid if c.fusion.weighs_text] == [0.25, 0.5, 1.0]
    assert text_weight_line((3, 0), 0.25) == (
        "text weight 0.25: the words told the item from its siblings on 3 calibration queries and not "
        "on 0 (beyond chance)"
    )
    # 2 to 0 is within chance: no text, and no text weight scored
    few = choose_rerank_settings(vanilla[:2], ITEMS, (4,), (0.5,), default)
    assert (few.choice.fusion, few.sibling_order) == (default[1], (2, 0))
    assert not any(c.fusion.weighs_text for c in few.grid)
    assert text_weight_line((2, 0), 0.0).endswith("(within chance)")
    # beyond chance (6 to 1), but the one wrong read would break an answer 2D got right: no text
    blueberry = [_read_query("alpro-blueberry", ["alpro", "blueberry"])] * 6
    misread = [_read_query("alpro-blueberry", ["alpro", "vanilla"])]
    assert sibling_order(blueberry + misread, ITEMS, 4) == (6, 1)
    kept = choose_rerank_settings(blueberry + misread, ITEMS, (4,), (0.5,), default)
    assert kept.choice.fusion == default[1] and kept.choice.recall_at_1 == 1.0
    assert min(c.recall_at_1 for c in kept.grid if c.fusion.weighs_text) == pytest.approx(6 / 7)
    assert text_weight_line((6, 1), 0.0).endswith("but every weight lost top answers")
    # a pool of 1 holds only the blueberry pack, not the item: nothing to judge the words by
    assert sibling_order(vanilla, ITEMS, 1) == (0, 0)



def test_calibration_counts_as_identified_only_the_answers_the_words_settle():
    from indexer.confidence_training import answer_rows, operating_point
    from roboeye.catalog import CatalogIndex, build_flat_index

    index = CatalogIndex(build_flat_index(np.eye(len(ITEMS), dtype=np.float32)), ITEMS.tolist())
    fusion = Fusion("linear", weight=0.5, text_weight=0.5)
    unread = _read_query("alpro-blueberry", [])
    unread.words = None
    queries = [_read_query("alpro-vanilla", ["alpro", "vanilla"]), _read_query("alpro-blueberry", ["alpro"]),
               unread]  # fmt: skip
    rows = answer_rows(queries, index, 4, fusion, [True] * 3, TEXT)
    auto = rows.auto
    # vanilla: its word seen and the blueberry pack's lacking it; "alpro" alone tells neither; unread
    assert rows.settled[auto].tolist() == [True, False, False]
    assert answer_rows(queries, index, 4, fusion, [True] * 3).settled.all()  # no words: nothing to settle
    # no sibling in contention (the vanilla pack has no words here), but one in the catalog
    alone = {item: TEXT_WORDS[item] for item in ("alpro-blueberry", "arla-milk")}
    alone["alpro-mango"] = words_of(["alpro", "Mango Soyghurt"])
    for printed, settled in (([], [True, True]), (["alpro-blueberry"], [True, False])):
        text = CatalogText(alone, printed=printed)
        lone = [replace(_read_query("alpro-blueberry", ["blueberry"]), text=text), replace(unread, text=text)]
        assert answer_rows(lone, index, 4, fusion, [True] * 2, text).settled[[1, 3]].tolist() == settled
    # a sure answer the words leave unsettled is never IDENTIFIED, so it neither counts as one nor
    # holds the threshold up when it is wrong
    p, correct = np.array([0.999, 0.998, 0.995]), np.array([False, True, True])
    assert operating_point(p, correct, 0.99)[0] == UNREACHABLE
    threshold, point = operating_point(p, correct, 0.99, eligible=np.array([False, True, True]))
    assert (threshold, point["identified"], point["precision"]) == (0.995, 2, 1.0)
    assert point["coverage"] == pytest.approx(2 / 3)  # the held-back answer still counts among all
    right = np.array([True, True, False])
    p = np.array([0.999, 0.995, 0.993])
    assert operating_point(p, right, 0.99)[1]["identified"] == 2
    assert operating_point(p, right, 0.99, eligible=np.array([False, True, True]))[1]["identified"] == 1


def test_where_the_gate_held_the_ablation_and_the_open_set_figures_take_the_answer_serving_gives():
    from indexer.ablation import ablation_table
    from indexer.confidence_training import evidence_open_set_figures
    from roboeye.catalog import CatalogIndex, build_flat_index

    held = replace(_read_query("alpro-vanilla", ["alpro", "vanilla"]), gate_fired=False)
    fusion = Fusion("linear", weight=0.5, text_weight=0.5)
    table = ablation_table([held], ITEMS, fusion, bundle_pool=4, pool_sizes=(4,))
    gated = next(r for r in table.rows if r.name.startswith("gated"))
    # the words put the vanilla pack first without geometry; their read is paid, with the pool's pairs
    assert (gated.recall[0], gated.fire_rate) == (1.0, 0.0)
    assert gated.seconds_per_query == pytest.approx(0.1 + 0.01 + 0.001 + 0.05 + 4 * 0.02 + 0.5)
    unread = replace(held, words=None)
    assert next(r for r in ablation_table([unread], ITEMS, fusion, 4, (4,)).rows if r.name.startswith(
        "gated")).recall[0] == 0.0  # fmt: skip

    class Catalog:  # what evidence_open_set_figures reads of an IdentifyCatalog
        index = CatalogIndex(build_flat_index(np.eye(len(ITEMS), dtype=np.float32)), ITEMS.tolist())
        calibrator, pool_size = Calibrator((_confident(1), _confident(2), _confident(3)), 0.99), 4

        def assess(self, items, reranked):
            siblings = siblings_in_contention(TEXT, items)
            return self.calibrator.assess(items, reranked, np.zeros(4), None, siblings)

    Catalog.fusion = fusion
    figures = evidence_open_set_figures(Catalog(), [held], [False])
    assert figures["verdicts"]["identified"] == 1  # the words read tell it from the blueberry pack
    assert evidence_open_set_figures(Catalog(), [unread], [False])["verdicts"]["identified"] == 0


def test_the_gate_learns_what_re_ranking_adds_to_the_answer_where_it_holds():
    from indexer.calibration import RerankChoice
    from indexer.gate_train import label_evidence

    choice = RerankChoice(4, Fusion("linear", weight=0.5, text_weight=0.5), 1.0, 1.0)
    read = _read_query("alpro-vanilla", ["alpro", "vanilla"])  # 2D: the blueberry pack first
    unread = _read_query("alpro-vanilla", [])
    unread.words = None
    _, labels, (held, reranked) = label_evidence([read, unread], ITEMS, choice)
    # the words read put the vanilla pack first where the gate holds: re-ranking adds nothing there;
    # unread, the held answer is the 2D one, and geometry cannot tell the packs apart either
    assert held.tolist() == [1, 0] and reranked.tolist() == [1, 0] and labels.tolist() == [0, 0]
