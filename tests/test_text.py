"""The text verifier's domain part: words from reads and catalog text, and each pool item's evidence."""

from __future__ import annotations

import json
import random
import string
import time

import pytest

from roboeye.errors import BundleError
from roboeye.text import CatalogText, TextMatch, Word, brand_keys, words_of


def keys(texts: list[str]) -> list[str]:
    return [w.key for w in words_of(texts)]


# -- normalisation ------------------------------------------------------------------------------
def test_accents_are_folded_in_keys_and_kept_in_display() -> None:
    assert words_of(["MJÖLK Gräddfil"]) == [Word("MJÖLK", "mjolk"), Word("Gräddfil", "graddfil")]


def test_decomposed_accents_read_as_one_letter() -> None:
    assert words_of(["A\u0308PPLE"]) == [Word("ÄPPLE", "apple")]


def test_the_dotless_i_folds_as_the_capital_i_does() -> None:
    assert keys(["kırmızı"]) == keys(["KIRMIZI"]) == keys(["Kirmizi"]) == ["kirmizi"]


def test_punctuation_and_spaces_split_words() -> None:
    assert (
        keys(["Mild&Creamy", "Yofu-Soyghurt/vanilla_bean"])
        == "mild creamy yofu soyghurt vanilla bean".split()
    )


def test_lookalike_digits_inside_words_become_letters() -> None:
    assert (
        keys(["0ATLY", "B1UEBERRY", "5OUR", "8RAVO", "V4NILLA"])
        == "oatly blueberry sour bravo v4nilla".split()
    )


def test_prices_dates_and_percentages_are_dropped_amounts_kept() -> None:
    assert keys(["12,90 kr 2019-03-04 1,5% 12%", "750g 1l 3dl 1kg"]) == ["750g", "1l", "3dl", "1kg"]
    assert keys(["1kg"]) == ["1kg"]  # an amount, not a word: its 1 stays a digit


def test_an_amount_printed_with_a_space_or_a_decimal_comma_is_one_key() -> None:
    printed = ["500 g", "1,5 L", "12% FETT-3 DL", "0.33l", "1\u00a0kg"]
    assert keys(printed) == ["500g", "1.5l", "fett", "3dl", "0.33l", "1kg"]
    assert words_of(["1,5 L"]) == [Word("1,5 L", "1.5l")]  # displayed as printed
    assert keys(["1 liter", "2 glas"]) == ["liter", "glas"]  # a unit only where no letter follows


def test_an_amount_matches_only_the_same_amount() -> None:
    catalog = CatalogText({"small": words_of(["Cola Zero 0,5 l"]), "large": words_of(["Cola Zero 1,5 l"])})
    scores = catalog.score(words_of(["COLA ZERO 1.5L"]), ["small", "large"])
    assert scores["large"].score > scores["small"].score and scores["small"].contradicting == ("1,5 l",)
    sizes = CatalogText({"a": words_of(["Yoghurt 750g"]), "b": words_of(["Yoghurt 1kg"])})
    assert sizes.score(words_of(["YOGHURT 75g"]), ["a", "b"])["a"].matched == ("Yoghurt",)  # 75g is not 750g


def test_short_tokens_are_dropped_and_keys_are_distinct_first_display_kept() -> None:
    assert words_of(["ab KO eko Arla ARLA arla"]) == [Word("Arla", "arla")]  # "eko": under four letters


# -- scoring ------------------------------------------------------------------------------------
@pytest.fixture
def alpro() -> CatalogText:
    return CatalogText(
        {
            "vanilla": words_of(["Mild & Creamy Vanilla Soyghurt", "ALPRO , 750g"]),
            "blueberry": words_of(["Blueberry Yofu Soyghurt", "ALPRO , 750g"]),
            "bare": [],
        }
    )


def test_the_flavour_word_tells_siblings_apart(alpro: CatalogText) -> None:
    scores = alpro.score(words_of(["alpro", "VANILLA"]), ["vanilla", "blueberry"])
    assert scores["vanilla"].score > 0 > scores["blueberry"].score
    assert scores["vanilla"].matched == ("Vanilla", "ALPRO")  # the rarer word first
    assert scores["vanilla"].contradicting == ()
    assert scores["blueberry"].matched == ("ALPRO",)
    assert scores["blueberry"].contradicting == ("Vanilla",)


def test_shared_words_alone_do_not_tell_siblings_apart(alpro: CatalogText) -> None:
    scores = alpro.score(words_of(["ALPRO"]), ["vanilla", "blueberry"])
    assert scores["vanilla"].score == pytest.approx(scores["blueberry"].score)
    assert 0 < scores["vanilla"].score < 1


def test_an_item_without_words_has_no_evidence(alpro: CatalogText) -> None:
    scores = alpro.score(words_of(["alpro vanilla"]), ["vanilla", "bare", "unknown"])
    assert scores["bare"] == TextMatch(0.0, (), ())
    assert scores["unknown"] == TextMatch(0.0, (), ())
    assert alpro.words("bare") == () and alpro.words("unknown") == ()


def test_no_query_words_is_no_evidence(alpro: CatalogText) -> None:
    assert all(m == TextMatch(0.0, (), ()) for m in alpro.score([], ["vanilla", "blueberry"]).values())


def test_scores_stay_in_range(alpro: CatalogText) -> None:
    for query in (["vanilla"], ["blueberry yofu"], ["alpro soyghurt 750g vanilla blueberry"]):
        for match in alpro.score(words_of(query), ["vanilla", "blueberry", "bare"]).values():
            assert -1 < match.score < 1


def test_a_truncated_read_matches_fuzzily() -> None:
    catalog = CatalogText({"sommar": words_of(["Arla SOMMARMJÖLK"]), "fil": words_of(["Arla Filmjölk"])})
    scores = catalog.score(words_of(["OMMARMJOLK"]), ["sommar", "fil"])
    assert scores["sommar"].matched == ("SOMMARMJÖLK",)
    assert scores["fil"].contradicting == ("SOMMARMJÖLK",)
    assert scores["sommar"].score > 0 > scores["fil"].score


def test_a_word_inside_a_compound_matches_and_one_letter_off_matches() -> None:
    catalog = CatalogText({"yoggi": words_of(["Vaniljyoghurt Jordgubb"]), "other": words_of(["Naturell"])})
    assert catalog.score(words_of(["vanilj"]), ["yoggi", "other"])["yoggi"].matched == ("Vaniljyoghurt",)
    assert catalog.score(words_of(["JORDGUBE"]), ["yoggi", "other"])["yoggi"].matched == ("Jordgubb",)
    # short words match only (nearly) exactly: "mild" is not "milk"
    assert CatalogText({"a": words_of(["milk"])}).score(words_of(["mild"]), ["a"])["a"].matched == ()


def test_a_key_that_is_a_pool_word_is_not_also_a_piece_of_a_longer_one() -> None:
    bravo = CatalogText(
        {
            "apple": words_of(["Äpple Juice", "BRAVO"]),
            "orange": words_of(["Apelsinjuice Drickfärdig Juice", "BRAVO"]),
        }
    )
    scores = bravo.score(words_of(["ÄPPLE", "JUICE"]), ["apple", "orange"])
    assert scores["apple"].score > 0 > scores["orange"].score
    assert scores["orange"].matched == ("Juice",)  # not its "Apelsinjuice"
    assert scores["apple"].contradicting == ()
    yoggi = CatalogText(
        {
            "vanilla": words_of(["Yoggi Madagaskar Vanilj Yoghurt"]),
            "strawberry": words_of(["Yoggi Vaniljyoghurt Jordgubb"]),
        }
    )
    scores = yoggi.score(words_of(["vanilj"]), ["vanilla", "strawberry"])
    assert scores["vanilla"].score > 0 > scores["strawberry"].score
    assert scores["strawberry"].contradicting == ("Vanilj",)


def test_two_reads_of_one_printed_word_are_one_word() -> None:
    # the references of two milks were read with different OCR slips of one word
    catalog = CatalogText(
        {"eko": words_of(["MELLANMUOLK", "eko"]), "plain": words_of(["MELLAMIOK", "FÄRSK"])}
    )
    scores = catalog.score(words_of(["MELLANMJÖLK"]), ["eko", "plain"])
    assert scores["eko"].score == pytest.approx(scores["plain"].score)
    assert scores["eko"].score > 0
    assert scores["eko"].contradicting == scores["plain"].contradicting == ()
    assert scores["plain"].matched == ("MELLAMIOK",)  # in the item's own spelling


def test_idf_weighs_a_word_many_items_share_less() -> None:
    catalog = CatalogText(
        {
            "a": words_of(["arla mjolk"]),
            "b": words_of(["arla filmjolk"]),
            "c": words_of(["arla gräddfil"]),
        }
    )
    assert catalog.idf("arla") < catalog.idf("mjolk")
    assert catalog.idf("arla") == pytest.approx(0.6931, abs=1e-4)  # log(1 + 3 / 3)
    assert catalog.idf("never") == catalog.idf("mjolk")  # unknown: as rare as a word of one item


def test_siblings_share_a_word(alpro: CatalogText) -> None:
    assert alpro.siblings("vanilla", ["vanilla", "blueberry", "bare", "unknown"]) == ["blueberry"]
    assert alpro.siblings("bare", ["vanilla", "blueberry"]) == []


# -- brands --------------------------------------------------------------------------------------
@pytest.fixture
def grocer() -> CatalogText:
    """Produce whose titles share "Class", two Arla packs under two spellings of the maker."""
    return CatalogText(
        {
            "banana": words_of(["Banana Ecological Class 1"]),
            "leek": words_of(["Leek Class 1"]),
            "milk": words_of(["Skimmed milk Ecological", "ARLA"]),
            "cream": words_of(["Gräddfil 12%", "ARLA KO"]),
            "oatly": words_of(["Havredryck Ecological", "OATLY"]),
        },
        {"milk": "ARLA", "cream": "ARLA KO", "oatly": "OATLY", "nowhere": "ICA"},
    )


def test_brand_keys_fold_case_and_accents_and_keep_short_names() -> None:
    assert brand_keys("ARLA KO") == {"arla", "ko"}
    assert brand_keys(" Ica ") == {"ica"}
    assert brand_keys("Gärd-Å") == {"gard"}  # one letter alone is no name


def test_with_brands_siblings_are_the_brands_items_not_those_sharing_words(grocer: CatalogText) -> None:
    assert grocer.by_brand
    assert grocer.brands() == {"milk": "ARLA", "cream": "ARLA KO", "oatly": "OATLY"}  # of its items only
    assert grocer.siblings("milk", ["banana", "cream", "oatly"]) == ["cream"]  # "Ecological" is no brand
    assert grocer.siblings("banana", ["leek", "milk"]) == []  # "Class": produce has no maker
    without = CatalogText({item: grocer.words(item) for item in grocer.items()})
    assert not without.by_brand and without.siblings("banana", ["leek", "milk"]) == ["leek", "milk"]


@pytest.mark.parametrize("placeholder", ["-", "n/a", " ? "])
def test_a_brand_cell_without_a_name_is_no_brand(grocer: CatalogText, placeholder: str) -> None:
    words = {item: grocer.words(item) for item in grocer.items()}
    catalog = CatalogText(words, {"banana": placeholder})  # one blank-like cell in a catalog of none
    assert not catalog.by_brand and catalog.brands() == {}
    assert catalog.siblings("banana", ["leek", "milk"]) == ["leek", "milk"]  # by shared word, as without


def test_with_brands_another_brands_word_neither_confirms_nor_contradicts(grocer: CatalogText) -> None:
    scores = grocer.score(words_of(["Havredryck", "Ecological"]), ["milk", "oatly", "cream"])
    assert scores["milk"].contradicting == () and scores["oatly"].score == 0.0  # no sibling in the pool
    scores = grocer.score(words_of(["Gräddfil"]), ["milk", "cream"])
    assert scores["cream"].score > 0 > scores["milk"].score


def test_brands_survive_the_bundle_and_old_bundles_read_without(grocer: CatalogText) -> None:
    again = CatalogText.from_json(json.loads(json.dumps(grocer.as_json())))
    assert again.brands() == grocer.brands() and again.words("milk") == grocer.words("milk")
    old = CatalogText.from_json({"milk": [["ARLA", "arla"]], "cream": [["ARLA", "arla"]]})
    assert not old.by_brand and old.siblings("milk", ["cream"]) == ["cream"]
    with pytest.raises(BundleError, match="brands must map item ids to strings"):
        CatalogText.from_json({"words": {}, "brands": {"milk": 3}})


def test_a_large_pool_scores_in_milliseconds() -> None:
    rng = random.Random(0)

    def word() -> str:
        return "".join(rng.choice(string.ascii_lowercase) for _ in range(rng.randint(3, 12)))

    catalog = CatalogText({f"item{i}": [Word(w, w) for w in (word() for _ in range(40))] for i in range(30)})
    pool, query = list(catalog.items()), [Word(w, w) for w in (word() for _ in range(30))]
    catalog.score(query, pool)
    start = time.perf_counter()
    for _ in range(20):
        catalog.score(query, pool)
    assert (time.perf_counter() - start) / 20 < 0.02  # ~2.5 ms on one shared core; loose for CI


# -- serialisation ------------------------------------------------------------------------------
def test_json_round_trip(alpro: CatalogText) -> None:
    again = CatalogText.from_json(alpro.as_json())
    assert again.as_json() == alpro.as_json()
    assert again.words("vanilla") == alpro.words("vanilla")
    assert again.idf("alpro") == alpro.idf("alpro")


@pytest.mark.parametrize(
    "data",
    [[], {"a": "vanilla"}, {"a": [["Vanilla"]]}, {"a": [["Vanilla", ""]]}, {"a": [[1, "x"]]}],
)
def test_malformed_json_is_refused(data: object) -> None:
    with pytest.raises(BundleError, match="catalog text"):
        CatalogText.from_json(data)
