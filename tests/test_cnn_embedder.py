"""The ``cnn`` (EfficientNet-Lite0 + GeM) and ``cnn_vlad`` 2D backends: contract, weights, options, CLI."""

import json
import re
import shutil

import numpy as np
import pytest
import torch

import roboeye.backends.cnn_embedder as cnn_embedder
import roboeye_cli.main as cli
from indexer.demo import DemoConfig, generate_demo
from roboeye.backends import embedder_class
from roboeye.backends.cnn_embedder import (
    LEARNED_WHITENING_FILE,
    ONNX_FILE,
    CnnConfig,
    CnnEmbedder,
    centre_window,
    foreground_weights,
    gem,
)
from roboeye.backends.cnn_vlad import CnnVladEmbedder
from roboeye.backends.rootsift_vlad import RootSiftVladEmbedder, VladConfig
from roboeye.backends.sift_features import SiftSettings
from roboeye.bundle import read_manifest, sha256_file
from roboeye.errors import BundleError, CheckpointError, InvalidInputError, OptionError
from roboeye.local_features import LocalFeatures
from roboeye.models.efficientnet_lite import (
    SamePadConv2d,
    efficientnet_lite0,
    load_efficientnet_lite,
    package_weights,
)
from roboeye.models.efficientnet_lite.preprocess import preprocess


def _images(n, seed=0, size=(96, 128)):
    """Blocky random RGB images: structure at several scales, unlike pure noise."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        small = rng.integers(0, 256, (size[0] // 16, size[1] // 16, 3), dtype=np.uint8)
        big = np.kron(small, np.ones((16, 16, 1), np.uint8))
        out.append(np.clip(big.astype(int) + rng.integers(-20, 20, big.shape), 0, 255).astype(np.uint8))
    return out


@pytest.fixture(scope="module")
def cnn():
    return CnnEmbedder(CnnConfig(img_size=96, batch_size=3))


@pytest.mark.numerics
def test_cnn_embeddings_are_unit_rows_deterministic_and_fuse_views(cnn):
    images = _images(5)
    vectors = cnn.embed(images)
    assert vectors.shape == (5, 1280) and vectors.dtype == np.float32
    # 1280-d float32 unit rows: norms within 1.2e-7 of 1; other batches of 3 and 2 gave the same rows
    # bit for bit on torch's default and AVX2 kernels with 1 and 2 threads (oneDNN convolutions)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(cnn.embed(images[::-1])[::-1], vectors, atol=1e-5)  # batching-independent
    assert float(vectors[0] @ vectors[1]) < 0.999  # distinct images, distinct vectors
    assert cnn.embed([]).shape == (0, 1280)
    fused = cnn.embed_views(images[:3])
    mean = vectors[:3].mean(axis=0)
    np.testing.assert_allclose(fused, mean / np.linalg.norm(mean), atol=1e-5)
    [one, two] = cnn.embed_queries([images[:3], images[3:]])
    np.testing.assert_allclose(one, fused, atol=1e-5)
    np.testing.assert_allclose(two, cnn.embed_views(images[3:]), atol=1e-5)
    with pytest.raises(InvalidInputError, match="image 0: expected an RGB uint8"):
        cnn.embed([np.zeros((8, 8), np.uint8)])


def test_gem_lies_between_the_mean_and_the_max():
    x = torch.rand(2, 4, 3, 5)
    pooled = gem(x, 3.0)
    assert pooled.shape == (2, 4)
    assert torch.all(pooled >= x.mean(dim=(2, 3)) - 1e-6) and torch.all(pooled <= x.amax(dim=(2, 3)) + 1e-6)
    torch.testing.assert_close(gem(x, 1.0), x.clamp(min=1e-6).mean(dim=(2, 3)))
    weights = torch.zeros(2, 1, 3, 5)
    weights[0, 0, 1, 2] = 0.5  # image 0: one position only; image 1: none, so all alike
    torch.testing.assert_close(gem(x, 3.0, weights)[0], x[0, :, 1, 2])
    torch.testing.assert_close(gem(x, 3.0, weights)[1], pooled[1])
    torch.testing.assert_close(gem(x, 2.0, torch.full((2, 1, 3, 5), 7.0)), gem(x, 2.0))


def test_white_background_is_left_out_of_the_pooling():
    img = np.full((64, 64, 3), 255, np.uint8)
    img[:32, :32] = (40, 250, 250)  # one channel below the threshold: foreground
    img[32:, 32:] = 240  # light grey: below 250, not below 235
    weights = foreground_weights(preprocess([img], 64), 235, (2, 2))
    torch.testing.assert_close(weights[0, 0], torch.tensor([[1.0, 0.0], [0.0, 0.0]]))
    weights = foreground_weights(preprocess([img], 64), 250, (2, 4))
    torch.testing.assert_close(weights[0, 0], torch.tensor([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]]))

    object_on_white = np.full((128, 128, 3), 255, np.uint8)
    object_on_white[32:96, 40:88] = _images(1, seed=4, size=(64, 48))[0]
    masked = CnnEmbedder(CnnConfig(img_size=96, centre_weight=0))  # the centre holds the object alone
    plain = CnnEmbedder(CnnConfig(img_size=96, centre_weight=0, background_threshold=None))
    no_white = _images(2, seed=5)  # blocky noise: hardly a pixel at 235 or more in every channel
    # not a float bound: the few cells of blocky noise at 235+ in every channel (7.2e-4 on every path)
    np.testing.assert_allclose(masked.embed(no_white), plain.embed(no_white), atol=2e-3)
    assert float(masked.embed([object_on_white])[0] @ plain.embed([object_on_white])[0]) < 0.99


def test_the_centre_window_is_pooled_again_and_added():
    assert centre_window((7, 7), 0.45) == (slice(2, 5), slice(2, 5))
    assert centre_window((10, 9), 0.45) == (slice(3, 7), slice(2, 6))
    assert centre_window((2, 3), 0.1) == (slice(0, 1), slice(1, 2))
    images = _images(3, seed=7)
    embedder = CnnEmbedder(CnnConfig(img_size=160, background_threshold=None, centre_weight=0.5, gem_p=2))
    with torch.inference_mode():
        features = embedder.model.forward_features(preprocess(images, 160))  # (3, C, 5, 5)
    whole, centre = gem(features, 2.0), gem(features[:, :, 1:3, 1:3], 2.0)  # round(0.45 * 5) = 2 cells
    expected = torch.nn.functional.normalize(whole, dim=1) + 0.5 * torch.nn.functional.normalize(
        centre, dim=1
    )
    np.testing.assert_allclose(  # the same ops in another order: unit rows within 1.5e-8
        embedder.embed(images), torch.nn.functional.normalize(expected, dim=1), atol=1e-5
    )
    with pytest.raises(OptionError, match=r"centre_side in \(0, 1\] \(got 1.5\)"):
        CnnEmbedder.from_options({"centre_side": 1.5})


def test_extra_sizes_sum_the_unit_vectors_of_each_size():
    images = _images(3, seed=6)
    both = CnnEmbedder(CnnConfig(img_size=64, extra_sizes=(96,))).embed(images)
    alone = [CnnEmbedder(CnnConfig(img_size=size)).embed(images) for size in (64, 96)]
    expected = alone[0] + alone[1]
    np.testing.assert_allclose(both, expected / np.linalg.norm(expected, axis=1, keepdims=True), atol=1e-5)
    assert json.loads(json.dumps(CnnEmbedder(CnnConfig(extra_sizes=(96,))).config()))["extra_sizes"] == [96]
    assert CnnEmbedder.from_options({"extra_sizes": [96, 128]}).cfg.sizes == (224, 96, 128)
    with pytest.raises(OptionError, match=r"at least 32, got \(224, 16\)"):
        CnnEmbedder.from_options({"extra_sizes": [16]})


def test_a_bundle_recorded_before_the_pooling_options_keeps_pooling_the_whole_map_alike():
    recorded = CnnEmbedder(CnnConfig(img_size=64)).config()
    assert recorded["background_threshold"] == 235 and recorded["gem_p"] == 1.0
    assert CnnEmbedder.from_config(recorded).cfg.background_threshold == 235
    del recorded["background_threshold"], recorded["extra_sizes"], recorded["centre_weight"]  # built before
    assert CnnEmbedder.from_config(recorded).cfg.background_threshold is None
    assert CnnEmbedder.from_config(recorded).cfg.centre_weight == 0.0
    assert CnnEmbedder.from_config(recorded).cfg.extra_sizes == ()
    with pytest.raises(OptionError, match="background_threshold must be in 1..255 or None, got 300"):
        CnnEmbedder.from_options({"background_threshold": 300})


@pytest.mark.numerics
def test_onnxruntime_runs_the_forward_on_the_cpu_as_torch_does():
    config = {"img_size": 96, "extra_sizes": (64,), "batch_size": 3}
    onnx, plain = CnnEmbedder(CnnConfig(**config)), CnnEmbedder(CnnConfig(**config, runtime="torch"))
    assert (onnx.runtime, plain.runtime) == ("onnxruntime", "torch") and sorted(onnx.onnx_models) == [64, 96]
    catalog = _images(8)
    queries = _images(4, seed=1)
    # 1280-d unit rows: 2.5e-7 apart here, 4e-7 on 348 px photos at 224 px; the scores in a row lie
    # 1e-3 or more apart, so the same order means the runtimes agree, not that ties broke alike
    np.testing.assert_allclose(onnx.embed(catalog), plain.embed(catalog), atol=1e-4)
    orders = [np.argsort(-(e.embed(queries) @ e.embed(catalog).T), axis=1) for e in (onnx, plain)]
    np.testing.assert_array_equal(orders[0], orders[1])  # each query ranks the catalog alike


def test_the_onnx_forward_is_stored_in_the_bundle_and_run_from_there(tmp_path, monkeypatch):
    built = CnnEmbedder(CnnConfig(img_size=64))
    assert built.save(tmp_path) == [ONNX_FILE.format(size=64)]
    stored = tmp_path / ONNX_FILE.format(size=64)
    config = json.loads(json.dumps(built.config()))  # what the manifest keeps
    assert config["runtime"] == "auto" and config["onnx_sha256"] == {"64": sha256_file(stored)}

    def no_export(*args):
        raise AssertionError("exported again")

    monkeypatch.setattr(cnn_embedder, "_exported_feature_map", no_export)
    loaded = CnnEmbedder.load(tmp_path, config)
    np.testing.assert_array_equal(loaded.embed(_images(2)), built.embed(_images(2)))
    stored.write_bytes(stored.read_bytes()[:-1] + b"x")
    with pytest.raises(BundleError, match="does not have the sha256 the bundle recorded"):
        CnnEmbedder.load(tmp_path, config)
    stored.unlink()
    with pytest.raises(BundleError, match="cannot read the CNN's ONNX forward"):
        CnnEmbedder.load(tmp_path, config)
    del config["runtime"], config["onnx_sha256"]  # recorded before the runtime option: torch, as built
    assert CnnEmbedder.load(tmp_path, config).runtime == "torch"


def test_runtime_options_are_checked():
    with pytest.raises(OptionError, match="runtime must be one of auto, onnxruntime, torch, got 'tensorrt'"):
        CnnEmbedder.from_options({"runtime": "tensorrt"})
    with pytest.raises(OptionError, match="onnxruntime runs on the CPU only, not on device cuda"):
        CnnEmbedder.from_options({"runtime": "onnxruntime", "device": "cuda"})
    assert CnnEmbedder.from_options({"runtime": "torch", "img_size": 64}).onnx_models == {}


def test_same_padding_gives_ceil_of_input_over_stride_with_the_extra_pad_after():
    conv = SamePadConv2d(1, 1, 3, 2, bias=False)
    torch.nn.init.ones_(conv.weight)
    for h, w in [(7, 10), (8, 9), (224, 224)]:
        assert conv(torch.zeros(1, 1, h, w)).shape[-2:] == (-(-h // 2), -(-w // 2))
    # even input, stride 2, kernel 3: TensorFlow pads 0 before and 1 after, so the first output
    # window starts at row/column 0 and sums the top-left 3x3 ones of the input
    assert conv(torch.ones(1, 1, 4, 4))[0, 0, 0, 0].item() == 9.0


def test_preprocessing_follows_the_official_lite_normalisation():
    x = preprocess([np.full((10, 20, 3), 255, np.uint8), np.zeros((300, 200, 3), np.uint8)], 32)
    assert x.shape == (2, 3, 32, 32)
    torch.testing.assert_close(x[0], torch.full((3, 32, 32), 128 / 128))
    torch.testing.assert_close(x[1], torch.full((3, 32, 32), -127 / 128))


def test_the_shipped_weights_load_strictly_and_a_changed_state_dict_is_refused(tmp_path):
    model = load_efficientnet_lite(package_weights(), efficientnet_lite0())
    assert model.forward_features(torch.zeros(1, 3, 64, 96)).shape == (1, 1280, 2, 3)
    state = torch.load(package_weights(), map_location="cpu", weights_only=True)
    del state["_blocks.3._bn1.running_var"]
    state["_conv_head.weight"] = torch.zeros(1280, 321, 1, 1)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError) as refused:
        load_efficientnet_lite(tmp_path / "bad.pth", efficientnet_lite0())
    assert "missing keys: _blocks.3._bn1.running_var" in str(refused.value)
    assert "_conv_head.weight (checkpoint (1280, 321, 1, 1), model (1280, 320, 1, 1))" in str(refused.value)


def test_a_bundle_refuses_a_weight_file_whose_sha256_changed(tmp_path):
    weights = tmp_path / "lite0.pth"
    shutil.copy(package_weights(), weights)
    built = CnnEmbedder(CnnConfig(weights=str(weights), img_size=64))
    built.save(tmp_path)
    recorded = built.config()
    assert recorded["weights_sha256"] == CnnEmbedder.from_config(recorded).weights_sha256
    state = torch.load(weights, map_location="cpu", weights_only=True)
    state["_bn1.bias"] = state["_bn1.bias"] + 1e-3  # same keys and shapes, other values
    torch.save(state, weights)
    with pytest.raises(CheckpointError, match=f"the bundle was built with {recorded['weights_sha256']}"):
        CnnEmbedder.load(tmp_path, recorded)
    weights.unlink()
    with pytest.raises(CheckpointError, match="weight file not found"):
        CnnEmbedder.from_config(recorded)


def test_unknown_options_are_refused_with_the_known_ones_listed():
    with pytest.raises(OptionError) as refused:
        embedder_class("cnn").from_options({"gem": 3})
    assert "the cnn backend has no option gem" in str(refused.value)
    assert all(name in str(refused.value) for name in CnnEmbedder.option_names())
    with pytest.raises(OptionError, match="the cnn_vlad backend has no option colour_weight; known: cnn, "):
        embedder_class("cnn_vlad").from_options({"colour_weight": 0.2})
    with pytest.raises(OptionError, match="the cnn backend has no option codebook_size"):
        embedder_class("cnn_vlad").from_options({"cnn": {"codebook_size": 16}})
    with pytest.raises(OptionError, match="gem_p must be at least 1"):
        embedder_class("cnn").from_options({"gem_p": 0.5})
    for options, message in [
        ({"centre_weight": "abc"}, "cnn option centre_weight must be float, got 'abc'"),
        ({"img_size": 64.0}, "cnn option img_size must be int, got 64.0"),
        ({"background_threshold": True}, "background_threshold must be int | None, got True"),
        ({"extra_sizes": 96}, "extra_sizes must be a list of int, got 96"),
    ]:
        with pytest.raises(OptionError, match=re.escape(message)):
            embedder_class("cnn").from_options(options)
    with pytest.raises(OptionError, match=r"numbers in \[0, 1\], got 'x'"):
        embedder_class("cnn_vlad").from_options({"cnn_weight": "x"})
    with pytest.raises(OptionError, match="cnn_weight_candidates must be a list of numbers, got 0.5"):
        embedder_class("cnn_vlad").from_options({"cnn_weight_candidates": 0.5})
    combined = embedder_class("cnn_vlad").from_options(
        {"cnn_weight": 0.25, "cnn": {"gem_p": 2}, "vlad": {"codebook_size": 16}}
    )
    config = combined.config()
    assert (
        config["cnn_weight"] == 0.25 and config["cnn"]["gem_p"] == 2 and config["vlad"]["codebook_size"] == 16
    )


def test_learned_whitening_round_trips_and_needs_enough_photos(cnn, tmp_path):
    catalog = _images(6, seed=1)
    items = [f"item{i}" for i in range(6)]
    photos = [(img, items[i % 6]) for i, img in enumerate(_images(12, seed=2))]
    fitted = CnnEmbedder(CnnConfig(img_size=96, whitening_dim=8, min_training_photos=12))
    fitted.fit(catalog, items, photos)
    assert fitted.dim == 8
    vectors = fitted.embed(catalog)
    assert vectors.shape == (6, 8)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    assert fitted.save(tmp_path) == [ONNX_FILE.format(size=96), LEARNED_WHITENING_FILE]
    config = json.loads(json.dumps(fitted.config()))  # what the manifest keeps
    np.testing.assert_allclose(CnnEmbedder.load(tmp_path, config).embed(catalog), vectors, atol=1e-5)
    with pytest.raises(ValueError, match="needs at least 50 training photos, got 12"):
        cnn.fit(catalog, items, photos)
    with pytest.raises(ValueError, match="training photos of items not in the catalog"):
        fitted.fit(catalog, items, [(img, "elsewhere") for img, _ in photos])


def test_cnn_vlad_concatenates_weighted_parts_keeps_sift_features_and_reweights(tmp_path):
    catalog = _images(6, seed=3, size=(128, 160))
    items = [f"item{i}" for i in range(6)]
    cnn_part = CnnEmbedder(CnnConfig(img_size=96))
    combined = CnnVladEmbedder(
        cnn_part,
        RootSiftVladEmbedder(VladConfig(SiftSettings(long_side=160), codebook_size=8)),
        cnn_weight=0.75,
    )
    combined.fit(catalog, items)
    vectors, features = combined.embed_with_features(catalog)
    assert vectors.shape == (6, combined.dim) and combined.dim == 1280 + combined.vlad.dim
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(vectors[:, :1280], np.sqrt(0.75) * cnn_part.embed(catalog), atol=1e-5)
    assert len(features) == 6 and all(isinstance(f, LocalFeatures) for f in features)
    [(query, query_features)] = combined.embed_queries_and_features([catalog[:2]])
    assert query.shape == (combined.dim,) and len(query_features) == 2

    colour = VladConfig().colour_weight_candidates
    assert combined.part_weights() == {
        "cnn_weight": (0.75, (0.0, 0.25, 0.5, 0.75, 0.9, 1.0)),
        "colour_weight": (0.5, colour),  # the VLAD part's own (catalog-only whitening)
    }
    other, convert = combined.reweighted({"cnn_weight": 0.25})
    reweighted = other.embed(catalog)
    np.testing.assert_allclose(convert(vectors), reweighted, atol=1e-5)  # rescaled vs re-embedded: 3e-8
    np.testing.assert_allclose(convert(query), other.embed_views(catalog[:2])[None], atol=1e-5)
    with pytest.raises(ValueError, match="cannot re-weight"):
        combined.reweighted({"codebook_size": 8})
    assert CnnVladEmbedder(cnn_part, combined.vlad, cnn_weight=1.0).part_weights() == {}

    written = combined.save(tmp_path)
    # catalog-only: no CNN whitening, its ONNX forward only
    assert set(written) == {"vlad_codebook.npy", "vlad_pca.faiss", ONNX_FILE.format(size=96)}
    loaded = CnnVladEmbedder.load(tmp_path, json.loads(json.dumps(other.config())))
    np.testing.assert_allclose(loaded.embed(catalog), reweighted, atol=1e-5)


@pytest.fixture(scope="module")
def fitted_cnn_vlad():
    """A catalog-only ``cnn_vlad`` at cnn_weight 0.75 fitted on 6 blocky images, and the images."""
    catalog = _images(6, seed=3, size=(128, 160))
    combined = CnnVladEmbedder(
        CnnEmbedder(CnnConfig(img_size=96)),
        RootSiftVladEmbedder(VladConfig(SiftSettings(long_side=160), codebook_size=8)),
        cnn_weight=0.75,
    )
    combined.fit(catalog, [f"item{i}" for i in range(6)])
    return combined, catalog


def test_cnn_vlad_reweights_the_cnn_and_colour_weights_at_once(fitted_cnn_vlad):
    combined, catalog = fitted_cnn_vlad
    other, convert = combined.reweighted({"cnn_weight": 0.25, "colour_weight": 0.1})
    assert other.cnn_weight == 0.25 and other.vlad.cfg.colour_weight == 0.1
    assert combined.vlad.cfg.colour_weight == 0.5  # the original's parts are untouched
    direct = CnnVladEmbedder(combined.cnn, RootSiftVladEmbedder(VladConfig(
        SiftSettings(long_side=160), codebook_size=8, colour_weight=0.1)), cnn_weight=0.25)  # fmt: skip
    direct.vlad.centroids, direct.vlad.pca = combined.vlad.centroids, combined.vlad.pca
    # three blocks rescaled against a re-embedding: float32 rounding of unit rows
    np.testing.assert_allclose(convert(combined.embed(catalog)), direct.embed(catalog), atol=1e-5)
    assert other.part_weights()["colour_weight"][0] == 0.1
    with pytest.raises(OptionError, match=r"numbers in \[0, 1\], got 1.5"):
        combined.reweighted({"cnn_weight": 1.5})


@pytest.mark.parametrize("end", [0.0, 1.0])
def test_cnn_vlad_end_points_are_reached_by_scaling_skip_the_lost_part_and_round_trip(
    fitted_cnn_vlad, tmp_path, monkeypatch, end
):
    combined, catalog = fitted_cnn_vlad
    vectors, features = combined.embed_with_features(catalog)
    fused = combined.embed_views(catalog[:2])
    alone, convert = combined.reweighted({"cnn_weight": end, "colour_weight": 0.25})
    assert alone.part_weights() == {}  # a part is lost: final
    with pytest.raises(ValueError, match="cannot re-weight"):
        alone.reweighted({"cnn_weight": 0.5})
    combined.save(tmp_path)
    loaded = CnnVladEmbedder.load(tmp_path, json.loads(json.dumps(alone.config())))  # the manifest's
    assert loaded.cnn_weight == end and loaded.vlad.cfg.colour_weight == 0.25 and loaded.dim == combined.dim

    def not_run(*_):
        raise AssertionError("the part at weight 0 was computed")

    if end == 0.0:
        monkeypatch.setattr(loaded.cnn, "embed", not_run)
    else:  # no VLAD aggregation, but the SIFT features the verifier reuses
        monkeypatch.setattr(loaded.vlad, "embed_with_features", not_run)
        monkeypatch.setattr("roboeye.backends.rootsift_vlad.vlad", not_run)
    direct, direct_features = loaded.embed_with_features(catalog)
    # scaled from 0.75 against embedded at the end point: float32 rounding of unit rows (measured 6e-8)
    np.testing.assert_allclose(convert(vectors), direct, atol=1e-5)
    lost = slice(0, 1280) if end == 0.0 else slice(1280, None)
    assert not direct[:, lost].any()
    assert [len(f.points) for f in direct_features] == [len(f.points) for f in features]
    np.testing.assert_array_equal(direct_features[0].descriptors, features[0].descriptors)
    [(query, _)] = loaded.embed_queries_and_features([catalog[:2]])
    np.testing.assert_allclose(query, convert(fused)[0], atol=1e-5)


@pytest.mark.parametrize("backend", ["cnn", "cnn_vlad"])
def test_index_build_and_eval_run_the_backend_on_the_demo_catalog(tmp_path, capsys, backend):
    generate_demo(
        tmp_path / "demo",
        DemoConfig(items=4, reference_views=1, train_queries_per_item=1, test_queries_per_item=1, size=192),
    )
    option = {"cnn": "img_size=128", "cnn_vlad": 'cnn={"img_size": 128}'}[backend]
    root = tmp_path / "bundle"
    build = ["index", "build", "--catalog", str(tmp_path / "demo" / "catalog.csv"), "--out", str(root)]
    build += ["--text-reader", "none"]
    assert cli.main([*build, "--embedder", backend, "--embedder-option", option]) == 0
    manifest = read_manifest(root)
    assert manifest.content.embedder.backend == backend
    config = manifest.content.embedder.config
    recorded = config if backend == "cnn" else config["cnn"]
    assert recorded["img_size"] == 128 and recorded["weights_sha256"] == sha256_file(package_weights())
    assert recorded["weights"] is None  # the installed package's file, found again wherever it is installed
    queries = str(tmp_path / "demo" / "queries_test.csv")
    assert cli.main(["eval", "--bundle", str(root), "--queries", queries, "--policy", "never", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["queries"] == 4 and 0.0 <= summary["recall@1"] <= summary["recall@3"] <= 1.0
