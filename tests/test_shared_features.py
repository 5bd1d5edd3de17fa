"""Stage one's SIFT features re-used by the SIFT verifier: in process and over the wire."""

from dataclasses import replace

import grpc
import numpy as np
import pytest

from indexer.csv_files import read_queries_csv
from roboeye.backends.sift_features import SiftSettings, extract, sift_layout
from roboeye.errors import InvalidInputError
from roboeye.identify import IdentifyCatalog
from roboeye.images import ImageLimits, decode_image
from roboeye.local_features import FeatureLayout, LocalFeatures
from roboeye.rerank import RerankCatalog, RerankEngine
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc
from services.common.convert import from_proto_view_features, to_proto_view_features
from services.geometric_rerank import server as rerank_server


@pytest.fixture(scope="module")
def views(coil_protocol):
    query = read_queries_csv(coil_protocol[2])[0]
    return [decode_image(p.read_bytes(), ImageLimits(), "view") for p in query.images] * 2


def test_the_embedder_hands_over_what_the_verifier_would_extract(coil_root, views):
    catalog, rerank = IdentifyCatalog.load(coil_root), RerankCatalog.load(coil_root)
    embedding, features = catalog.embedder.embed_queries_and_features([views])[0]
    # the same computation twice (measured equal): the atol only spares the memory layout
    np.testing.assert_allclose(embedding, catalog.embedder.embed_views(views), atol=1e-6)
    again = extract(views[0], rerank.scorer.cfg.sift)
    np.testing.assert_array_equal(features[0].points, again.points)
    np.testing.assert_array_equal(features[0].descriptors, again.descriptors)
    engine = RerankEngine(rerank)
    ids = list(range(8))
    from_pixels = engine.rerank(rerank.version, views, ids).geometric
    assert not engine.needs_pixels(features)
    from_features = engine.rerank(rerank.version, [None] * len(views), ids, features=features).geometric
    np.testing.assert_allclose(from_features, from_pixels, atol=1e-6)
    # a bundle without a reader reads nothing, so asking for the words needs no pixels either
    assert not rerank.can_read and not engine.needs_pixels(features, read_text=True)
    read = engine.rerank(rerank.version, [None] * len(views), ids, features=features, read_text=True)
    np.testing.assert_array_equal(read.geometric, from_features)
    assert read.text is None
    other = [replace(f, layout=sift_layout(SiftSettings(long_side=320))) for f in features]
    assert engine.needs_pixels(other)  # other settings: the pixels are needed
    with pytest.raises(InvalidInputError, match="not decoded"):
        engine.rerank(rerank.version, [None] * len(views), ids, features=other)


def test_features_round_trip_the_wire_and_bad_sizes_are_refused(views):
    features = [extract(views[0], SiftSettings())]
    layout = sift_layout(SiftSettings())
    back = from_proto_view_features(to_proto_view_features(features), 1, layout)
    np.testing.assert_array_equal(back[0].points, features[0].points)
    np.testing.assert_array_equal(back[0].descriptors, features[0].descriptors)
    assert back[0].layout == layout and back[0].descriptors.dtype == np.uint8
    message = to_proto_view_features(features)[0]
    assert from_proto_view_features([pb.ViewFeatures(extractor="orb:{}")], 1, layout) is None  # not ours
    assert from_proto_view_features([message], 1, None) is None  # the scorer takes no features
    with pytest.raises(InvalidInputError, match="features for 1 views, the request has 2"):
        from_proto_view_features([message], 2, layout)
    short = pb.ViewFeatures(extractor=message.extractor, points=message.points, descriptors=b"\0" * 5)
    with pytest.raises(InvalidInputError, match="view 1: local features of .* N x 128 u1, N <= 1000"):
        from_proto_view_features([short], 1, layout)
    nan = pb.ViewFeatures(
        extractor=message.extractor, points=np.full(2, np.nan, "<f4").tobytes(), descriptors=bytes(128)
    )
    with pytest.raises(InvalidInputError, match="not finite"):
        from_proto_view_features([nan], 1, layout)


def test_the_wire_carries_any_layout_it_is_given():
    """The converter knows no backend: a float descriptor of another width travels as its layout says."""
    layout = FeatureLayout("other:{}", descriptor_width=3, descriptor_dtype="f4", max_keypoints=4)
    descriptors = np.arange(6, dtype=np.float32).reshape(2, 3)  # (N, D) = (2, 3)
    features = [LocalFeatures(layout, np.ones((2, 2), np.float32), descriptors)]
    back = from_proto_view_features(to_proto_view_features(features), 1, layout)
    np.testing.assert_array_equal(back[0].descriptors, features[0].descriptors)
    assert back[0].descriptors.dtype == np.float32 and back[0].layout == layout
    five = np.ones((5, 2), np.float32), np.ones((5, 3), np.float32)  # N = 5 > 4
    too_many = [LocalFeatures(layout, *five)]
    with pytest.raises(InvalidInputError, match="N x 3 f4, N <= 4"):
        from_proto_view_features(to_proto_view_features(too_many), 1, layout)


def test_the_reranker_scores_from_features_without_decoding_the_views(coil_root, views):
    running = rerank_server.create_server(rerank_server.RerankConfig(coil_root))
    try:
        catalog = IdentifyCatalog.load(coil_root)
        _, features = catalog.embedder.embed_queries_and_features([views[:1]])[0]
        stub = pb_grpc.RerankerStub(grpc.insecure_channel(f"127.0.0.1:{running.port}"))
        request = pb.RerankRequest(
            catalog_version=catalog.version,
            views=[b"not an image"],  # would be INVALID_ARGUMENT if it were decoded
            reference_ids=[0, 1, 2],
            view_features=to_proto_view_features(features),
        )
        scores = stub.Rerank(request, timeout=10).scores
        expected = RerankEngine(RerankCatalog.load(coil_root)).rerank(catalog.version, views[:1], [0, 1, 2])
        expected = expected.geometric
        np.testing.assert_allclose(scores, expected, atol=1e-6)
        del request.view_features[:]
        with pytest.raises(grpc.RpcError) as refused:
            stub.Rerank(request, timeout=10)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        running.stop(0)


def test_the_reranker_takes_its_catalogs_whole_pool_whatever_its_cap(coil_root):
    catalog = RerankCatalog.load(coil_root)
    content = catalog.manifest.content
    pool = 80  # over the service's default cap of 64 pairs a call
    wide = replace(catalog, manifest=replace(catalog.manifest, content=replace(
        content, rerank=replace(content.rerank, pool_size=pool))))  # fmt: skip
    references = len(catalog.store.item_ids)
    engine = RerankEngine(wide, max_pairs=64)
    engine.validate(catalog.version, 1, [n % references for n in range(pool)])  # its embed-gate's calls
    with pytest.raises(InvalidInputError, match="at most 80 allowed"):
        engine.validate(catalog.version, 1, [0] * (pool + 1))
