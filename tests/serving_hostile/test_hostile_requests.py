"""Hostile requests: bounded work in the re-ranker and the embed-gate before validation, deadlines,
cancellation, huge candidate lists."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import grpc
import pytest
from hostile_helpers import ALWAYS, MiB, grey_png, identify, measured, rerank, status_of, still_healthy

from roboeye.backends import SiftRansacScorer
from roboeye.bundle import read_manifest, resolve_bundle
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc

# -- 2. re-ranker: bounded work before validation -------------------------------------------------


def test_reranker_refuses_too_many_views_before_decoding(stack, root, query_views):
    version = resolve_bundle(root).name
    big = grey_png(4096, 3072)  # the largest allowed view, tiny on the wire
    with measured("2: 8 max-size views to the re-ranker") as cost:
        request = pb.RerankRequest(catalog_version=version, views=[big] * 8, reference_ids=[0])
        code, details = status_of(lambda: rerank(stack.reranker.port, request))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "at most 3 allowed" in details
    assert cost.seconds < 1 and cost.peak_growth < 50 * MiB
    still_healthy(stack, query_views)


def test_reranker_checks_the_catalog_version_before_decoding(stack, query_views):
    big = grey_png(4096, 3072)
    with measured("2: wrong catalog version, 3 max-size views") as cost:
        wrong = pb.RerankRequest(catalog_version="another-version", views=[big] * 3, reference_ids=[0])
        code, _ = status_of(lambda: rerank(stack.reranker.port, wrong))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    assert cost.seconds < 1 and cost.peak_growth < 50 * MiB
    # the caller's version is quoted in the answer and the warning log, so it cannot forge log lines
    forged = "x\n2026-12-24 04:50:00,000 WARNING services: swapped catalog A -> B"
    request = pb.RerankRequest(catalog_version=forged, views=query_views[:1], reference_ids=[0])
    code, details = status_of(lambda: rerank(stack.reranker.port, request))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "\n" not in details and "'x\\n2026" in details
    empty = pb.RerankRequest(catalog_version="", views=query_views[:1], reference_ids=[0])
    code, details = status_of(lambda: rerank(stack.reranker.port, empty))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "catalog_version is empty" in details


@pytest.fixture()
def slow_pairs(monkeypatch) -> float:
    """Every (view, reference) pair takes 30 ms more: the coil subset is too small to be slow by itself."""
    seconds = 0.03
    score = SiftRansacScorer.score

    def slow(self, query, references):
        time.sleep(seconds * len(references))
        return score(self, query, references)

    monkeypatch.setattr(SiftRansacScorer, "score", slow)
    return seconds


def _heavy_and_light(root: Path, query_views: list[bytes]) -> tuple[pb.RerankRequest, pb.RerankRequest]:
    version = resolve_bundle(root).name
    ids = list(range(min(64, read_manifest(root).content.reference_count)))
    heavy = pb.RerankRequest(catalog_version=version, views=query_views[:1] * 3, reference_ids=ids)
    light = pb.RerankRequest(catalog_version=version, views=query_views[:1], reference_ids=[0])
    return heavy, light


def test_reranker_stops_a_call_whose_deadline_passed(stack, root, query_views, slow_pairs):
    heavy, light = _heavy_and_light(root, query_views)  # 3 x 32 pairs: about 3 s of work
    with measured("2: 3 views x 32 slow pairs, 0.3 s deadline, then a light call"):
        code, _ = status_of(lambda: rerank(stack.reranker.port, heavy, timeout=0.3))
        start = time.monotonic()
        rerank(stack.reranker.port, light, timeout=10)  # queued behind the heavy one if it kept running
        behind = time.monotonic() - start
    print(f"[hostile] 2: the light call waited {behind:.2f} s")
    assert code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert behind < 0.5, f"the light call waited {behind:.2f} s behind an abandoned one"
    still_healthy(stack, query_views)


def test_a_cancelled_rerank_frees_its_worker(stack, root, query_views, slow_pairs):
    heavy, light = _heavy_and_light(root, query_views)
    with grpc.insecure_channel(f"127.0.0.1:{stack.reranker.port}") as channel:
        stub = pb_grpc.RerankerStub(channel)
        future = stub.Rerank.future(heavy, timeout=30)
        time.sleep(0.3)
        future.cancel()
        start = time.monotonic()
        stub.Rerank(light, timeout=10)
        behind = time.monotonic() - start
    print(f"\n[hostile] 2: light call after a cancelled heavy one waited {behind:.2f} s")
    assert behind < 0.5


# -- 3. embed-gate decoding -----------------------------------------------------------------------


def test_views_beyond_the_pixel_limit_are_refused_from_the_header(stack, query_views):
    bomb = grey_png(6000, 4000)  # 24 Mpx, ~46 KB
    with measured("3: three 24-Mpx greyscale PNGs") as cost:
        code, details = status_of(
            lambda: identify(stack, pb.IdentifyRequest(views=[bomb] * 3, rerank_policy=ALWAYS))
        )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "at most 4096 px" in details
    assert cost.seconds < 1 and cost.peak_growth < 50 * MiB
    still_healthy(stack, query_views)


def test_three_largest_allowed_views_stay_within_time_and_memory(stack, query_views):
    big = grey_png(4096, 3072)
    with measured("3: three 4096x3072 greyscale PNGs, 2 s default deadline") as cost:
        code, _ = status_of(
            lambda: identify(stack, pb.IdentifyRequest(views=[big] * 3, rerank_policy=ALWAYS), 30)
        )
    assert code in (grpc.StatusCode.OK, grpc.StatusCode.DEADLINE_EXCEEDED)
    assert cost.seconds < 3.5, "the default 2 s deadline was not kept between views"
    assert cost.peak_growth < 700 * MiB
    still_healthy(stack, query_views)


# -- 7. candidate lists ---------------------------------------------------------------------------


def test_a_huge_candidate_list_is_refused_before_decode(stack, query_views):
    ids = [f"unknown-item-{i:024d}" for i in range(800_000)]  # ~29 MB
    slow_view = grey_png(4096, 3072)
    request = pb.IdentifyRequest(views=[slow_view] * 3, candidate_item_ids=ids, rerank_policy=ALWAYS)
    with measured("7: 29 MB of unknown candidate ids") as cost:
        code, details = status_of(lambda: identify(stack, request, 30))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "at most 10000 allowed" in details
    unknown = pb.IdentifyRequest(views=[slow_view] * 3, candidate_item_ids=["nope"], rerank_policy=ALWAYS)
    start = time.monotonic()
    code, details = status_of(lambda: identify(stack, unknown, 30))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "not in the catalog" in details
    assert time.monotonic() - start < 0.5  # no decode ran
    assert cost.seconds < 5
    still_healthy(stack, query_views)


def test_domain_refusals_are_logged_at_warning(stack, caplog):
    with caplog.at_level(logging.WARNING, logger="services.common.status"):
        status_of(lambda: identify(stack, pb.IdentifyRequest(views=[])))
    assert any("INVALID_ARGUMENT" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
