"""The rapidocr text reader on a real grocery photo: what it reads, that it stays offline, its manifest."""

from __future__ import annotations

import socket
import sys

import numpy as np
import pytest
from PIL import Image
from shared_data import DATASETS, require

from roboeye.backends import reader_class
from roboeye.backends import text_reader as tr
from roboeye.errors import BundleError, CheckpointError, InvalidInputError, OptionError
from roboeye.text import words_of

pytest.importorskip("rapidocr", reason="the rapidocr reader needs: " + tr.INSTALL)

BRAVO_APPLE = "Packages/Juice/Bravo-Apple-Juice/Bravo-Apple-Juice_Iconic.jpg"


@pytest.fixture(scope="module")
def reader() -> tr.RapidOcrReader:
    return tr.RapidOcrReader()


@pytest.fixture(scope="module")
def bravo() -> np.ndarray:
    path = require(DATASETS / "grocery_store" / "dataset" / "iconic-images-and-descriptions" / BRAVO_APPLE)
    return np.asarray(Image.open(path).convert("RGB"))


def test_it_reads_brand_and_flavour_on_a_real_pack(reader: tr.RapidOcrReader, bravo: np.ndarray) -> None:
    lines = reader.read(bravo)
    keys = [w.key for w in words_of(lines)]
    assert {"bravo", "apple", "juice"} <= set(keys), lines
    assert keys.index("bravo") < keys.index("juice")  # reading order: the brand is printed above


def test_it_opens_no_network_connection(monkeypatch: pytest.MonkeyPatch, bravo: np.ndarray) -> None:
    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"network connection attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    tr._engine.cache_clear()  # build the sessions again, under the guard
    assert tr.RapidOcrReader().read(bravo)


def test_a_blank_image_reads_nothing_and_a_bad_one_is_refused(reader: tr.RapidOcrReader) -> None:
    assert reader.read(np.full((120, 200, 3), 255, np.uint8)) == []
    with pytest.raises(InvalidInputError, match="RGB uint8"):
        reader.read(np.zeros((120, 200), np.uint8))


def test_a_region_is_read_alone(reader: tr.RapidOcrReader, bravo: np.ndarray) -> None:
    h, w = bravo.shape[:2]  # 198 x 198: every line read lies in the top half (centres at y 49-88)
    top = tr.Region(np.float32([[0, 0], [w, 0], [w, h / 2], [0, h / 2]]), margin_px=10)
    keys = {word.key for word in words_of(line.text for line in reader.read_lines(bravo, top))}
    # the brand and the flavour as in the whole image's read; its reading of the script word beside
    # them ("Crpulet") changes with the boxes' sub-pixel edges
    assert {"bravo", "apple", "juice"} <= keys and len(keys) == len(words_of(reader.read(bravo)))
    bottom = tr.Region(np.float32([[0, 0.7 * h], [w, 0.7 * h], [w, h], [0, h]]), margin_px=10)
    assert reader.read_lines(bravo, bottom) == []
    assert reader.read_lines(bravo, tr.Region(np.float32([[500, 500], [600, 600], [500, 600]]), 10)) == []


def test_max_lines_bounds_the_lines_read(bravo: np.ndarray) -> None:
    assert len(tr.RapidOcrReader(tr.RapidOcrConfig(max_lines=1)).read(bravo)) <= 1


def test_config_round_trips_and_records_the_models(reader: tr.RapidOcrReader) -> None:
    config = reader.config()
    assert config["det_model"] == tr.DET_MODEL and len(config["det_model_sha256"]) == 64
    assert tr.RapidOcrReader.from_config(config).config() == config
    assert reader_class("rapidocr") is tr.RapidOcrReader


def test_a_config_recorded_with_other_models_is_refused(reader: tr.RapidOcrReader) -> None:
    config = {**reader.config(), "rec_model_sha256": "0" * 64}
    with pytest.raises(BundleError, match=f"rec model .*{tr.REC_MODEL}"):
        tr.RapidOcrReader.from_config(config)


def test_options_are_checked_and_converted() -> None:
    reader = tr.RapidOcrReader.from_options({"det_side": "480", "min_score": "0.6"})
    assert (reader.cfg.det_side, reader.cfg.min_score) == (480, 0.6)
    with pytest.raises(OptionError, match="no option lang"):
        tr.RapidOcrReader.from_options({"lang": "sv"})
    with pytest.raises(OptionError, match="det_side"):
        tr.RapidOcrConfig(det_side=8)
    for value in (None, [480]):  # JSON null or a list: refused, not a TypeError
        with pytest.raises(OptionError, match="rapidocr options"):
            tr.RapidOcrConfig.from_dict({"det_side": value})


def test_a_missing_rapidocr_names_the_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rapidocr", None)  # import rapidocr now raises ImportError
    with pytest.raises(CheckpointError, match="pip install --no-deps rapidocr"):
        tr.RapidOcrReader()
