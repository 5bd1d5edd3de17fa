"""The catalog's words in a bundle: read off the references at build (the real reader, on real
packs), joined with the catalog's text columns, served to stage two, kept by ``index add`` and
``index remove``."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from shared_data import DATASETS, require

from indexer.build import build_bundle
from indexer.csv_files import read_item_text_csv, write_csv
from indexer.incremental import add_items, remove_items
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer
from roboeye.backends.text_reader import Region, TextLine, TextReader
from roboeye.bundle import read_manifest
from roboeye.catalog import CATALOG_TEXT_FILE, load_catalog_text
from roboeye.images import ImageLimits, decode_image
from roboeye.rerank import RerankCatalog, score_stage_two

pytest.importorskip("rapidocr", reason="the rapidocr text reader is an optional install (see README)")

ICONIC = "grocery_store/dataset/iconic-images-and-descriptions/Packages"
PACKS = {
    "Alpro-Blueberry-Soyghurt": "Soyghurt/Alpro-Blueberry-Soyghurt/Alpro-Blueberry-Soyghurt_Iconic.jpg",
    "Alpro-Vanilla-Soyghurt": "Soyghurt/Alpro-Vanilla-Soyghurt/Alpro-Vanilla-Soyghurt_Iconic.jpg",
    "Yoggi-Vanilla-Yoghurt": "Yoghurt/Yoggi-Vanilla-Yoghurt/Yoggi-Vanilla-Yoghurt_Iconic.jpg",
}
ADDED = ("Yoggi-Strawberry-Yoghurt", "Yoghurt/Yoggi-Strawberry-Yoghurt/Yoggi-Strawberry-Yoghurt_Iconic.jpg")


def _image(relative: str) -> Path:
    return require(DATASETS / ICONIC / relative)


@pytest.fixture(scope="module")
def reader():
    from roboeye.backends.text_reader import RapidOcrReader

    return RapidOcrReader()


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory, reader) -> Path:
    out = tmp_path_factory.mktemp("text-bundle")
    rows = [[item, str(_image(path)), "", ""] for item, path in PACKS.items()]
    rows[0][2:] = ["Blueberry Yofu Soyghurt", "ALPRO , 750g"]  # the iconic packs are too small to show
    rows[1][2:] = ["Mild & Creamy Vanilla Soyghurt", ""]  # the flavour legibly: the catalog says it
    write_csv(out / "catalog.csv", ["item_id", "image", "title", "text"], rows)
    embedder = RootSiftVladEmbedder.from_options({"codebook_size": 8})
    build_bundle(out / "catalog.csv", out / "root", embedder, SiftRansacScorer(), pool_size=4,
                 progress=lambda _: None, reader=reader)  # fmt: skip
    return out / "root"


def test_the_build_reads_each_reference_and_joins_the_catalog_text(root: Path) -> None:
    manifest = read_manifest(root)
    text = manifest.content.text
    assert text is not None and text.reader.backend == "rapidocr"
    assert text.sources == ("references", "catalog")
    assert text.reader.config["det_model_sha256"] and text.read_seconds > 0
    words = load_catalog_text(manifest)
    keys = {item: {w.key for w in words.words(item)} for item in PACKS}
    assert "alpro" in keys["Alpro-Vanilla-Soyghurt"]  # read off the pack
    assert words.prints_words("Alpro-Vanilla-Soyghurt")
    assert {"yofu", "750g"} <= keys["Alpro-Blueberry-Soyghurt"]  # from the catalog's own text
    assert words.siblings("Alpro-Vanilla-Soyghurt", list(PACKS)) == ["Alpro-Blueberry-Soyghurt"]
    assert json.loads(manifest.file(CATALOG_TEXT_FILE).read_text())["words"].keys() == set(PACKS)


def test_stage_two_reads_the_query_and_scores_the_pool_items(root: Path) -> None:
    rerank = RerankCatalog.load(root)
    assert rerank.can_read
    photo = require(DATASETS / "grocery_store/dataset/val/Packages/Soyghurt/Alpro-Vanilla-Soyghurt"
                    / "Alpro-Vanilla-Soyghurt_001.jpg")  # fmt: skip
    query = decode_image(photo.read_bytes(), ImageLimits(), "query")  # a store photo: "alpro", "Vanilla"
    ids = [0, 1, 2]
    unread = score_stage_two(rerank, [query], ids)
    assert unread.text is None and unread.words is None
    scores = score_stage_two(rerank, [query], ids, read_text=True)
    np.testing.assert_array_equal(scores.geometric, unread.geometric)
    assert set(scores.text) == set(PACKS) and scores.read_seconds > 0
    vanilla, blueberry = scores.text["Alpro-Vanilla-Soyghurt"], scores.text["Alpro-Blueberry-Soyghurt"]
    assert vanilla.score > blueberry.score
    assert "Vanilla" in vanilla.matched and "Vanilla" in blueberry.contradicting


def test_add_reads_the_new_references_and_remove_drops_the_items_words(root: Path, tmp_path: Path) -> None:
    item, path = ADDED
    write_csv(tmp_path / "add.csv", ["item_id", "image", "title"], [[item, str(_image(path)), "Jordgubb"]])
    root = Path(shutil.copytree(root, tmp_path / "root"))  # the other tests keep the module's catalog
    added = add_items(root, tmp_path / "add.csv", progress=lambda _: None).manifest
    words = load_catalog_text(added)
    assert "jordgubb" in {w.key for w in words.words(item)} and "yoggi" in {w.key for w in words.words(item)}
    assert added.content.text.items_with_words == 4
    assert words.prints_words(item)  # "yoggi" was read off its new reference
    assert words.words("Alpro-Vanilla-Soyghurt") == load_catalog_text(read_manifest(root)).words(
        "Alpro-Vanilla-Soyghurt"
    )
    removed = remove_items(added.directory, ["Alpro-Vanilla-Soyghurt"], progress=lambda _: None).manifest
    assert "Alpro-Vanilla-Soyghurt" not in load_catalog_text(removed).items()
    assert not load_catalog_text(removed).prints_words("Alpro-Vanilla-Soyghurt")
    assert load_catalog_text(removed).prints_words(item)
    assert removed.content.text.items_with_words == 3


def test_add_reads_no_words_off_the_new_references_where_the_build_read_none(reader, tmp_path: Path) -> None:
    rows = [[item, str(_image(path)), ""] for item, path in PACKS.items()]
    rows[0][2] = "Blueberry Yofu Soyghurt"
    write_csv(tmp_path / "catalog.csv", ["item_id", "image", "title"], rows)
    embedder = RootSiftVladEmbedder.from_options({"codebook_size": 8})
    build_bundle(tmp_path / "catalog.csv", tmp_path / "root", embedder, SiftRansacScorer(), pool_size=4,
                 progress=lambda _: None, reader=reader, read_references=False)  # fmt: skip
    item, path = ADDED
    write_csv(tmp_path / "add.csv", ["item_id", "image", "title"], [[item, str(_image(path)), "Jordgubb"]])
    added = add_items(tmp_path / "root", tmp_path / "add.csv", progress=lambda _: None).manifest
    text = added.content.text
    assert text.reader.backend == "rapidocr" and text.sources == ("catalog",) and text.read_seconds == 0
    words = load_catalog_text(added)
    assert {w.key for w in words.words(item)} == {"jordgubb"}  # nothing read off the pack ("yoggi")
    assert not words.prints_words(item)


def test_the_cli_takes_the_items_words_from_the_catalog_alone(tmp_path: Path) -> None:
    from roboeye_cli import main as cli

    rows = [[item, str(_image(path))] for item, path in PACKS.items()]
    write_csv(tmp_path / "catalog.csv", ["item_id", "image"], rows)
    write_csv(tmp_path / "text.csv", ["item_id", "title"], [["Yoggi-Vanilla-Yoghurt", "Yoggi Vanilj"]])
    build = ["index", "build", "--catalog", str(tmp_path / "catalog.csv"), "--embedder", "rootsift_vlad",
             "--embedder-option", "codebook_size=8", "--item-text", str(tmp_path / "text.csv")]  # fmt: skip
    assert cli.main([*build, "--out", str(tmp_path / "a"), "--no-read-references"]) == 0
    text = read_manifest(tmp_path / "a").content.text
    assert text.reader.backend == "rapidocr" and text.sources == ("catalog",) and text.read_seconds == 0
    assert text.items_with_words == 1  # the reader reads the queries only
    assert cli.main([*build, "--out", str(tmp_path / "b"), "--text-reader", "none"]) == 0
    assert read_manifest(tmp_path / "b").content.text.reader is None
    write_csv(tmp_path / "bad.csv", ["item_id", "colour"], [["Yoggi-Vanilla-Yoghurt", "red"]])
    bad = [*build[:-1], str(tmp_path / "bad.csv"), "--out", str(tmp_path / "c")]
    assert cli.main(bad) == 2


def test_the_grocery_protocols_give_the_catalog_its_items_words(tmp_path: Path) -> None:
    from indexer.csv_files import read_catalog_csv
    from indexer.protocols import write_protocol

    write_protocol("grocery_packages", require(DATASETS), tmp_path)
    rows = {row.item_id: row for row in read_catalog_csv(tmp_path / "catalog.csv")}
    assert rows["Alpro-Vanilla-Soyghurt"].text == ["Mild & Creamy Vanilla Soyghurt", "ALPRO , 750g", "ALPRO"]
    assert rows["Alpro-Vanilla-Soyghurt"].brand == "ALPRO"
    assert rows["Arla-Sour-Cream"].brand == "ARLA KO"
    assert rows["Arla-Ecological-Medium-Fat-Milk"].brand == "ARLA"  # the data set's spellings differ


def test_brands_come_from_the_catalog_and_item_text_and_follow_add_and_remove(tmp_path: Path) -> None:
    brands = ["ALPRO", "", ""]
    rows = [[item, str(_image(path)), b] for (item, path), b in zip(PACKS.items(), brands, strict=True)]
    write_csv(tmp_path / "catalog.csv", ["item_id", "image", "brand"], rows)
    write_csv(tmp_path / "text.csv", ["item_id", "brand"], [["Alpro-Vanilla-Soyghurt", "ALPRO"]])
    embedder = RootSiftVladEmbedder.from_options({"codebook_size": 8})
    manifest = build_bundle(
        tmp_path / "catalog.csv", tmp_path / "root", embedder, SiftRansacScorer(), pool_size=4,
        progress=lambda _: None, item_texts=read_item_text_csv(tmp_path / "text.csv"),
    )  # fmt: skip
    assert manifest.content.text.items_with_brand == 2 and manifest.content.text.sources == ("catalog",)
    words = load_catalog_text(manifest)
    assert words.by_brand and words.brands() == {p: "ALPRO" for p in list(PACKS)[:2]}
    assert words.siblings("Alpro-Vanilla-Soyghurt", list(PACKS)) == ["Alpro-Blueberry-Soyghurt"]
    assert words.siblings("Yoggi-Vanilla-Yoghurt", list(PACKS)) == []  # no brand: no siblings
    item, path = ADDED
    write_csv(tmp_path / "add.csv", ["item_id", "image", "brand"], [[item, str(_image(path)), "Yoggi"]])
    added = add_items(tmp_path / "root", tmp_path / "add.csv", progress=lambda _: None).manifest
    assert load_catalog_text(added).brands()[item] == "Yoggi" and added.content.text.items_with_brand == 3
    removed = remove_items(added.directory, ["Alpro-Vanilla-Soyghurt"], progress=lambda _: None).manifest
    assert set(load_catalog_text(removed).brands()) == {"Alpro-Blueberry-Soyghurt", item}
    write_csv(tmp_path / "clash.csv", ["item_id", "brand"], [["Alpro-Blueberry-Soyghurt", "Oatly"]])
    with pytest.raises(ValueError, match="has brand 'Oatly', and 'ALPRO' before"):
        build_bundle(
            tmp_path / "catalog.csv", tmp_path / "other", embedder, SiftRansacScorer(), pool_size=4,
            progress=lambda _: None, item_texts=read_item_text_csv(tmp_path / "clash.csv"),
        )  # fmt: skip


def test_identify_asks_stage_two_for_the_words_where_siblings_are_in_contention(root: Path) -> None:
    from indexer.csv_files import LabelledQuery
    from indexer.evaluate import local_engine, request_for
    from roboeye.answers import RerankPolicy

    photo = DATASETS / "grocery_store/dataset/val/Packages/Soyghurt/Alpro-Vanilla-Soyghurt"
    query = LabelledQuery("q", "Alpro-Vanilla-Soyghurt", [photo / "Alpro-Vanilla-Soyghurt_001.jpg"])
    engine = local_engine(root)
    assert engine.catalog.reads_words
    view = decode_image(query.images[0].read_bytes(), ImageLimits(), "q")
    embedding = engine.catalog.embedder.embed_views([view])
    stage = engine.catalog.stage_one(embedding, 3)
    assert engine.catalog.words_needed(stage)  # the two Alpro soyghurts are among the three
    alone = engine.catalog.stage_one(embedding, 1)  # no sibling in contention
    assert engine.catalog.text.told_by_words(alone.items[0].item_id)
    assert engine.catalog.words_needed(alone)  # its printed words to check
    answer = engine.identify(request_for(query, RerankPolicy.ALWAYS))
    by_item = {m.item_id: m for m in answer.matches}
    assert by_item["Alpro-Vanilla-Soyghurt"].matched_words and "Vanilla" in by_item[
        "Alpro-Blueberry-Soyghurt"
    ].contradicting_words
    never = engine.identify(request_for(query, RerankPolicy.NEVER))
    assert all(m.text_score is None for m in never.matches)  # no stage two, no words
    auto = engine.identify(request_for(query, RerankPolicy.AUTO))  # no gate: AUTO would not re-rank
    assert not auto.reranked and [m.item_id for m in auto.matches] == [m.item_id for m in never.matches]
    assert {m.item_id: m.matched_words for m in auto.matches} == {
        m.item_id: m.matched_words for m in answer.matches
    }


class _TwoLines(TextReader):
    """Reads "Vanilla" on the left half of any view and "Blueberry" on its right half."""

    backend_id = "two-lines"

    def read_lines(self, image: np.ndarray, region: Region | None = None) -> list[TextLine]:
        h, w = image.shape[:2]
        box = np.array([[-20, -8], [20, -8], [20, 8], [-20, 8]], np.float32)
        lines = [TextLine("Vanilla", box + (w / 4, h / 2)), TextLine("Blueberry", box + (3 * w / 4, h / 2))]
        return [line for line in lines if region is None or region.holds(line.box)]

    @classmethod
    def option_names(cls) -> frozenset[str]:
        return frozenset()

    def config(self) -> dict[str, object]:
        return {}

    @classmethod
    def from_config(cls, config: dict[str, object]) -> _TwoLines:
        return cls()


def test_stage_two_counts_the_words_on_the_matched_pack_not_its_neighbours(root: Path) -> None:
    rerank = dataclasses.replace(RerankCatalog.load(root), reader=_TwoLines())
    pack = decode_image(_image(PACKS["Alpro-Vanilla-Soyghurt"]).read_bytes(), ImageLimits(), "pack")
    h, w = pack.shape[:2]
    view = np.full((h, 2 * w, 3), 255, np.uint8)
    view[:, :w] = pack  # the pack on the left; whatever is read on the right is not on it
    vanilla = rerank.store.item_ids.index("Alpro-Vanilla-Soyghurt")
    others = [r for r in range(len(rerank.store.item_ids)) if r != vanilla]
    scores = score_stage_two(rerank, [view], [vanilla, *others], read_text=True)
    assert [word.display for word in scores.words] == ["Vanilla"]
    blank = np.full_like(view, 255)  # nothing matched: no outline, every line counts
    scores = score_stage_two(rerank, [blank], [vanilla], read_text=True)
    assert [word.display for word in scores.words] == ["Vanilla", "Blueberry"]
