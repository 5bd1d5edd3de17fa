"""Text evidence: the words printed on a pack, matched against each candidate item's own words.

Two items of one brand often differ only in their words (Alpro Vanilla against Alpro Blueberry
Soyghurt), so a word counts by its rarity over the catalog (idf), and a word the query shows that a
sibling in the pool has and the candidate lacks counts against the candidate.

The words come from two sources: what a ``TextReader`` read on the item's reference images, and the
catalog's own text (title, maker, volume). Both go through ``words_of``. Nothing here runs OCR.

Which items are siblings (what only the words tell apart) is the catalog's brand where it records
one: produce titled "Class 1" or "Ecological" shares words across brands and kinds, and two fruits are
told apart by their look. A catalog without brands takes the items that share a word.
"""

from __future__ import annotations

import math
import re
import unicodedata
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from rapidfuzz import fuzz, process

from roboeye.errors import BundleError

__all__ = ["CatalogText", "TextMatch", "Word", "brand_keys", "tells_apart", "words_of"]

# Shorter reads are mostly pieces of a stylised logo ("GOR", "GUN" of God Morgon) or of a price tag:
# unique to the one reference they were read on, they would weigh as much as a flavour. The words
# that tell variants apart (vanilj, jordgubb, mellanmjölk) are longer; amounts are kept whatever their length.
MIN_KEY_LENGTH = 4
RATIO_MIN = 80.0  # fuzz.ratio: one wrong letter in five
PARTIAL_MIN = 90.0  # fuzz.partial_ratio: a word inside a compound or a truncated read
PARTIAL_MIN_LENGTH = 5  # shorter words would be found inside too many unrelated ones

_TOKEN = re.compile(r"[^\W_]+")  # runs of letters and digits; everything else separates
# Amounts are kept as keys: items of one flavour differ by size (500g against 1kg), and the unit
# keeps them apart from the prices and dates that are digits only. A key "1.5l"; a pack prints
# "1,5 L" or "3 DL" as well as "3dl", and its number and unit make one token.
_AMOUNT = re.compile(r"\d+(?:\.\d+)?(?:g|kg|ml|cl|dl|l)")
_AMOUNT_OR_TOKEN = re.compile(
    r"(?<![^\W_])\d+(?:[.,]\d+)?[ \u00a0]?(?:kg|g|ml|cl|dl|l)(?![^\W_])|[^\W_]+", re.IGNORECASE
)
# Digits OCR reads in place of look-alike letters.
_LOOKALIKE = str.maketrans({"0": "o", "1": "l", "5": "s", "8": "b"})


def _makes_siblings(key: str) -> bool:
    """Whether two items sharing ``key`` may be siblings: a word, not an amount. An amount tells
    sizes apart where it is read, but most of a catalog shares a few sizes (21 of the 31 packaged
    groceries are 1l), and a shared size is no sign of a look-alike pack."""
    return _AMOUNT.fullmatch(key) is None


@dataclass(frozen=True)
class Word:
    display: str  # as read or written (case and accents kept, for the answer)
    key: str  # normalised for matching


def _folded(token: str) -> str:
    """Case and accents folded (the accents decomposed and dropped); the dotless i as i, since
    casefold takes "I" to "i" but leaves "ı" (Turkish "kırmızı" on a label read "KIRMIZI")."""
    folded = unicodedata.normalize("NFKD", token.casefold().replace("ı", "i"))
    return "".join(c for c in folded if not unicodedata.combining(c))


def _key(token: str) -> str | None:
    """The matching key of one token, or None for noise (too short, under two letters)."""
    key = _folded(token)
    amount = key.replace(",", ".").replace(" ", "")  # "1,5 l" (the no-break space folds to one)
    if _AMOUNT.fullmatch(amount):
        return amount
    letters = sum(c.isalpha() for c in key)
    if letters < 2:  # prices, dates, fat percentages ("100s", "2.1%")
        return None
    # A word: >= 2 letters and at most 1 digit ("V4NILLA", "M1LD"); its look-alike digits are letters.
    if letters >= 2 and len(key) - letters <= 1:
        key = key.translate(_LOOKALIKE)
    return key if len(key) >= MIN_KEY_LENGTH else None


def brand_keys(brand: str) -> frozenset[str]:
    """A brand's tokens of two or more characters, folded: items whose brands share one are
    siblings ("ARLA" and "ARLA KO"). Catalog data, not a read, so short names count ("ICA")."""
    return frozenset(
        key
        for token in _TOKEN.findall(unicodedata.normalize("NFC", brand))
        if len(key := _folded(token)) >= 2
    )


def words_of(texts: Iterable[str]) -> list[Word]:
    """Tokenise + normalise; drop noise; one Word per distinct key (first display form kept), in order."""
    out: dict[str, Word] = {}
    for text in texts:
        for token in _AMOUNT_OR_TOKEN.findall(unicodedata.normalize("NFC", text)):
            key = _key(token)
            if key is not None and key not in out:
                out[key] = Word(token, key)
    return list(out.values())


@dataclass(frozen=True)
class TextMatch:
    score: float  # in [-1, 1]; 0 = no evidence either way
    matched: tuple[str, ...]  # display forms of the item's own words the query showed (best first)
    contradicting: tuple[str, ...]  # display forms of other pool items' words, not this item's, shown


NO_EVIDENCE = TextMatch(0.0, (), ())


def tells_apart(match: TextMatch, sibling: TextMatch) -> bool:
    """Whether the words read show one of ``match``'s item's own words that ``sibling``'s item
    lacks: one of ``sibling.contradicting`` (seen words of its siblings that it lacks) is among
    ``match.matched``. A word of a third item's pack beside them, which both lack, tells neither
    from the other. Compared by key, so a word another item spells otherwise is missed: that only
    holds an answer back."""
    own = {key for word in match.matched if (key := _key(word)) is not None}
    return any(_key(word) in own for word in sibling.contradicting)


def _ratios(a: Sequence[str], b: Sequence[str]) -> np.ndarray:
    """(A, B) float32 ``fuzz.ratio`` of each pair of keys, where an amount meets another key 100
    for the same amount, else 0: a number read is that number, not a spelling of a near one (750g
    and 75g, 1.25l and 1.5l)."""
    ratio = process.cdist(a, b, scorer=fuzz.ratio, dtype=np.float32)
    amount_a = np.array([_AMOUNT.fullmatch(k) is not None for k in a], bool)
    amount_b = np.array([_AMOUNT.fullmatch(k) is not None for k in b], bool)
    rows, cols = np.nonzero(amount_a[:, None] | amount_b[None, :])
    ratio[rows, cols] = [100.0 if a[i] == b[j] else 0.0 for i, j in zip(rows, cols, strict=True)]
    return ratio


def _similarity(query: Sequence[str], catalog: Sequence[str]) -> np.ndarray:
    """(Q, W) float32: 0..100 where query key q matches catalog key w, else 0.

    A match is ``fuzz.ratio >= RATIO_MIN`` (a spelling of w) or, for a q that is no spelling of any
    of ``catalog`` and both keys >= PARTIAL_MIN_LENGTH long, ``fuzz.partial_ratio >= PARTIAL_MIN``
    (a compound holding w, or a truncated read of it): "JUICE" is the pool's "juice", not also a
    piece of a sibling's "apelsinjuice".
    """
    ratio = _ratios(query, catalog)  # (Q, W)
    out = np.where(ratio >= RATIO_MIN, ratio, 0).astype(np.float32)
    q_len = np.array([len(q) for q in query])[:, None]
    w_len = np.array([len(w) for w in catalog])[None, :]
    short = np.minimum(q_len, w_len)  # (Q, W)
    # partial_ratio (the cost: ~20x ratio) only where it can pass. ratio = 200 * LCS / (|q| + |w|),
    # and a window of the longer key matching the shorter at >= 90 needs LCS >= 0.818 * shorter.
    candidates = (short >= PARTIAL_MIN_LENGTH) & (ratio * (q_len + w_len) >= 160 * short - 1e-3)
    candidates &= ~(out > 0).any(axis=1, keepdims=True)
    for i in np.flatnonzero(candidates.any(axis=1)):
        cols = np.flatnonzero(candidates[i])
        partial = process.cdist(
            [query[i]], [catalog[j] for j in cols], scorer=fuzz.partial_ratio, score_cutoff=PARTIAL_MIN
        )[0]
        out[i, cols] = np.maximum(out[i, cols], partial)
    return out


class CatalogText:
    """Every item's words (from the references' reads and the catalog's own text), their rarity,
    and the items' brands where the catalog records them."""

    def __init__(
        self,
        item_words: Mapping[str, Sequence[Word]],
        brands: Mapping[str, str] | None = None,
        printed: Iterable[str] = (),
    ) -> None:
        self._words: dict[str, tuple[Word, ...]] = {}
        for item_id, words in item_words.items():
            distinct: dict[str, Word] = {}
            for word in words:
                if _key(word.key) is not None:  # a bundle's words kept under an older rule follow this one
                    distinct.setdefault(word.key, word)
            self._words[item_id] = tuple(distinct.values())
        # item id -> key -> display form
        self._keys = {item_id: {w.key: w.display for w in words} for item_id, words in self._words.items()}
        # item id -> its keys that are words, not amounts (``_makes_siblings``)
        self._word_keys = {
            item_id: {k for k in keys if _makes_siblings(k)} for item_id, keys in self._keys.items()
        }
        # of the items it has words of; a brand without a key ("-", "n/a") is a blank cell, not a
        # brand: one would make siblings by brand of the whole catalog, and of no item
        brands = brands or {}
        self._brand_keys = {
            item_id: keys
            for item_id, brand in brands.items()
            if item_id in self._words and (keys := brand_keys(brand))
        }
        self._brands = {item_id: brands[item_id].strip() for item_id in self._brand_keys}
        # item id -> what makes its siblings: its brand's keys where the catalog has brands, else its words
        self._sibling_keys = (
            {item_id: self._brand_keys.get(item_id, frozenset()) for item_id in self._words}
            if self._brands
            else self._word_keys
        )
        self._printed = frozenset(item_id for item_id in printed if self._words.get(item_id))
        kin = Counter(key for keys in self._sibling_keys.values() for key in keys)
        self._told_by_words = frozenset(
            item_id for item_id in self._printed if any(kin[k] > 1 for k in self._sibling_keys[item_id])
        )
        df: dict[str, int] = {}
        for keys in self._keys.values():
            for key in keys:
                df[key] = df.get(key, 0) + 1
        n = len(self._words)
        self._idf = {key: math.log(1 + n / count) for key, count in df.items()}
        self._unseen_idf = math.log(1 + max(n, 1))  # as rare as a word of one item

    def items(self) -> tuple[str, ...]:
        return tuple(self._words)

    @property
    def by_brand(self) -> bool:
        """Whether siblings are the items of one brand (the catalog records brands), not of shared words."""
        return bool(self._brands)

    def brands(self) -> dict[str, str]:
        """item id -> brand, for the items the catalog gives one."""
        return dict(self._brands)

    def prints_words(self, item_id: str) -> bool:
        """Whether words were read off the item's reference views (its pack shows them), not only
        written in the catalog's text (a fruit's title)."""
        return item_id in self._printed

    def told_by_words(self, item_id: str) -> bool:
        """Whether the item's words are what tell it from the catalog: its pack shows them
        (``prints_words``) and the catalog holds siblings of it (``siblings``). An item without one
        is told by its look (a box seen from the side that bears no print)."""
        return item_id in self._told_by_words

    def words(self, item_id: str) -> tuple[Word, ...]:
        """The item's distinct words; () for an item with none or one the catalog does not know."""
        return self._words.get(item_id, ())

    def idf(self, key: str) -> float:
        """log(1 + N_items / df(key)), df counted over items; a key no item has counts as df = 1."""
        return self._idf.get(key, self._unseen_idf)

    def siblings(self, item_id: str, others: Sequence[str]) -> list[str]:
        """Those of ``others`` of ``item_id``'s brand (``brand_keys``) where the catalog records
        brands (an item without one has none); else those sharing at least one word with it (same
        brand, same kind; an amount alone makes no sibling: ``_makes_siblings``)."""
        keys = self._sibling_keys.get(item_id, set())
        return [o for o in others if o != item_id and not keys.isdisjoint(self._sibling_keys.get(o, ()))]

    def score(self, query: Sequence[Word], pool: Sequence[str]) -> dict[str, TextMatch]:
        """Each pool item's text evidence from the query's words (pool = the distinct items re-ranked).

        A pool word is seen when a query key matches it (``_similarity``) and weighs
        ``idf * similarity / 100``. An item has a seen word when it has that key or another
        spelling of it (``fuzz.ratio >= RATIO_MIN``: two reads of one printed word). The words
        only tell an item from its siblings (``_sibling_matrix``): for item i, score = (seen weight
        i has - seen weight its siblings have and i lacks) / (both + 1), the +1 shrinking weak
        evidence towards 0; 0 for an item with no sibling in the pool. A word of another brand's
        pack beside it on the shelf, read in the same photo, therefore counts neither for that
        brand nor against this one.
        """
        pool = list(dict.fromkeys(pool))
        display: dict[str, str] = {}
        for item_id in pool:
            for word in self.words(item_id):
                display.setdefault(word.key, word.display)
        query_keys = list(dict.fromkeys(w.key for w in query))
        if not display or not query_keys:
            return {item_id: NO_EVIDENCE for item_id in pool}
        pool_keys = list(display)
        best = _similarity(query_keys, pool_keys).max(axis=0)  # (W,) best query key per pool word
        weight = {
            key: self.idf(key) * float(sim) / 100.0
            for key, sim in zip(pool_keys, best, strict=True)
            if sim > 0
        }
        seen = sorted(weight, key=lambda k: -weight[k])  # heaviest first
        if not seen:
            return {item_id: NO_EVIDENCE for item_id in pool}
        column = {key: j for j, key in enumerate(pool_keys)}
        # (S, W): the pool keys spelling each seen key (a key spells itself)
        alike = _ratios(seen, pool_keys) >= RATIO_MIN
        spellings = [[pool_keys[j] for j in np.flatnonzero(row)] for row in alike]
        members = np.zeros((len(pool), len(pool_keys)), np.float32)  # (I, W) 1 where item i has key w
        for i, item_id in enumerate(pool):
            members[i, [column[k] for k in self._keys.get(item_id, ())]] = 1
        has = (
            alike.astype(np.float32) @ members.T
        ).T > 0  # (I, S) item i has seen word s or a spelling of it
        weights = np.array([weight[k] for k in seen])  # (S,)
        siblings = self._sibling_matrix(pool, members, pool_keys, has, seen)
        out = {}
        for i, item_id in enumerate(pool):
            own = self._keys.get(item_id, {})
            if not own:
                out[item_id] = NO_EVIDENCE
                continue
            group = has[siblings[i]].any(axis=0)  # (S,) seen words of the item or its siblings
            against = group & ~has[i]
            m, c = float(weights[has[i]].sum()), float(weights[against].sum())
            lone = siblings[i].sum() == 1  # nothing in the pool for its words to tell it from
            matched = (  # in the item's own spelling
                own[seen[s]] if seen[s] in own else next(own[k] for k in spellings[s] if k in own)
                for s in np.flatnonzero(has[i])
            )
            out[item_id] = TextMatch(
                0.0 if lone else (m - c) / (m + c + 1.0),
                tuple(dict.fromkeys(matched)),
                tuple(display[seen[s]] for s in np.flatnonzero(against)),
            )
        return out

    def ranking_evidence(self, evidence: Mapping[str, TextMatch]) -> dict[str, float]:
        """What the words add to each of ``evidence``'s items in the ranking (``roboeye.ranking``):
        its evidence less the best of its siblings' among those items, so 0 for the best supported
        of its siblings and for an item without one, less for the others. The words then re-order
        siblings and never lift an item over another brand's for words both carry ("mjölk" on two
        milks, only one of which has a sibling in the pool to score against)."""
        items = list(evidence)
        return {
            item: evidence[item].score
            - max([evidence[item].score] + [evidence[kin].score for kin in self.siblings(item, items)])
            for item in items
        }

    def _sibling_matrix(
        self, pool: Sequence[str], members: np.ndarray, pool_keys: Sequence[str], has: np.ndarray,
        seen: Sequence[str],
    ) -> np.ndarray:  # fmt: skip
        """(I, I) bool, each item with itself: the pool items of one brand where the catalog records
        brands; else those sharing a word, or a spelling of a seen one, amounts aside."""
        alone = np.eye(len(pool), dtype=bool)
        if self.by_brand:
            keys = [self._brand_keys.get(item_id, frozenset()) for item_id in pool]
            return alone | np.array([[not a.isdisjoint(b) for b in keys] for a in keys], dtype=bool)
        shared = members[:, [_makes_siblings(k) for k in pool_keys]]
        seen_by = has[:, [_makes_siblings(k) for k in seen]].astype(np.float32)
        return alone | ((shared @ shared.T) > 0) | ((seen_by @ seen_by.T) > 0)

    # -- bundle -------------------------------------------------------------------------------
    def as_json(self) -> dict[str, Any]:
        """{"words": item id -> list of [display, key], "brands": item id -> brand, "printed": the
        items whose references showed words}, for the bundle."""
        words = {item_id: [[w.display, w.key] for w in words] for item_id, words in self._words.items()}
        return {"words": words, "brands": dict(self._brands), "printed": sorted(self._printed)}

    @classmethod
    def from_json(cls, data: Any) -> CatalogText:
        """Inverse of ``as_json``, or the item id -> word lists of bundles from before brands (and
        bundles from before "printed": no item's print known); keys a later version adds are left
        unread. BundleError naming the first malformed entry."""
        if not isinstance(data, dict):
            raise BundleError(f"catalog text must be a JSON object, got {type(data).__name__}")
        brands: Any = {}
        printed: Any = []
        if isinstance(data.get("words"), dict):  # an item's words are a list: this is no item
            data, brands, printed = data["words"], data.get("brands", {}), data.get("printed", [])
        if not isinstance(brands, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in brands.items()
        ):
            raise BundleError("catalog text: brands must map item ids to strings")
        if not isinstance(printed, list) or not all(isinstance(item_id, str) for item_id in printed):
            raise BundleError("catalog text: printed must be a list of item ids")
        item_words: dict[str, list[Word]] = {}
        for item_id, words in data.items():
            if not isinstance(item_id, str) or not isinstance(words, list):
                raise BundleError(f"catalog text of item {item_id!r}: expected a list of [display, key]")
            item_words[item_id] = []
            for entry in words:
                if (
                    not isinstance(entry, list | tuple)
                    or len(entry) != 2
                    or not all(isinstance(part, str) and part for part in entry)
                ):
                    raise BundleError(
                        f"catalog text of item {item_id!r}: word {entry!r} is not [display, key] "
                        "(two non-empty strings)"
                    )
                item_words[item_id].append(Word(entry[0], entry[1]))
        return cls(item_words, brands, printed)
