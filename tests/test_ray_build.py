"""The Ray Data build writes the same bundle as the single-process build (a local Ray on this machine)."""

import importlib.util

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed: pip install 'roboeye[ray]' to run it")

from indexer.build import build_bundle  # noqa: E402
from indexer.ray_build import RaySettings, ray_embed_step  # noqa: E402
from roboeye.backends import RootSiftVladEmbedder, SiftRansacScorer, reader_class  # noqa: E402
from roboeye.catalog import CATALOG_TEXT_FILE, load_index, load_reference_store  # noqa: E402


def test_ray_build_equals_the_single_process_build(coil_protocol, tmp_path):
    catalog = coil_protocol[0]
    quiet = {"progress": lambda _: None}
    if importlib.util.find_spec("rapidocr") is not None:  # the words are read in the same step
        quiet["reader"] = reader_class("rapidocr").from_options({})
    local = build_bundle(catalog, tmp_path / "local", RootSiftVladEmbedder(), SiftRansacScorer(), **quiet)
    on_ray = build_bundle(
        catalog,
        tmp_path / "ray",
        RootSiftVladEmbedder(),
        SiftRansacScorer(),
        embed_step=ray_embed_step(RaySettings(actors=2, batch_size=5)),
        engine="ray (local)",
        **quiet,
    )
    assert on_ray.content.built_with == "ray (local)" and local.content.built_with == "local"
    stores = [load_reference_store(m, with_features=True) for m in (local, on_ray)]
    assert stores[0].item_ids == stores[1].item_ids and stores[0].names == stores[1].names
    vectors = [load_index(m, s.item_ids).vectors() for m, s in zip((local, on_ray), stores, strict=True)]
    assert vectors[0].shape == (32, local.content.dimension)
    # actors embed on one thread each, the driver on all: unit rows within 9e-8 (README: "vectors equal
    # within float tolerance"; tests/test_rebuild_reproducible.py bounds other CPU paths at 2e-5)
    np.testing.assert_allclose(vectors[1], vectors[0], atol=1e-5)
    for ref in range(32):
        a, b = stores[0].reference(ref).arrays, stores[1].reference(ref).arrays
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), ref
    for name in ("reference_images.bin", "reference_features.npz", "references.json"):
        assert local.files[name].sha256 == on_ray.files[name].sha256, name
    if "reader" in quiet:  # coil100's packs carry words: the actors read the same ones
        texts = [m.content.text for m in (local, on_ray)]
        assert texts[0] is not None and texts[0].items_with_words == texts[1].items_with_words > 0
        assert local.files[CATALOG_TEXT_FILE].sha256 == on_ray.files[CATALOG_TEXT_FILE].sha256


def test_bad_ray_settings_are_named():
    with pytest.raises(ValueError, match="--ray-actors and --ray-batch-size must be >= 1, got 0, 16"):
        RaySettings(actors=0)
