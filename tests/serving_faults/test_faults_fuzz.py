"""Malformed Identify requests by the thousand: each refused with a clear status, memory bounded."""

from __future__ import annotations

import io
import random
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import numpy as np
import pytest
from faults_helpers import ALWAYS, health, identify_once
from grpc_health.v1 import health_pb2
from PIL import Image

from roboeye.errors import InvalidInputError
from roboeye.images import ImageLimits, decode_image
from roboeye.v1 import roboeye_pb2 as pb
from roboeye.v1 import roboeye_pb2_grpc as pb_grpc

# -- hostile input ----------------------------------------------------------------------------------


def _png_declaring(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    header = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk))
    return header + struct.pack(">I", 1 << 20) + b"IDAT"


def _encoded(rgb: np.ndarray, fmt: str) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format=fmt)
    return buffer.getvalue()


def malformed_requests(
    count: int, seed: int, base_views: list[bytes]
) -> list[tuple[pb.IdentifyRequest, str]]:
    """Seeded hostile requests, each with the kind of damage done to it."""
    rng = random.Random(seed)
    image = np.asarray(Image.open(io.BytesIO(base_views[0])).convert("RGB"))
    valid = {fmt: _encoded(image, fmt) for fmt in ("JPEG", "PNG", "WEBP")}
    tiny = _encoded(np.zeros((1, 1, 3), np.uint8), "PNG")
    cases = []
    for i in range(count):
        kind = i % 10
        views: list[bytes] = [base_views[0]]
        fields: dict = {}
        if kind == 0:  # truncated
            data = valid[rng.choice(list(valid))]
            views = [data[: rng.randrange(1, len(data) * 3 // 4)]]
        elif kind == 1:  # corrupted magic
            data = bytearray(valid[rng.choice(list(valid))])
            data[rng.randrange(0, 4)] ^= 0xFF
            views = [bytes(data)]
        elif kind == 2:  # random bytes
            views = [rng.randbytes(rng.randrange(1, 4096))]
        elif kind == 3:  # zero-size
            views = [b""]
        elif kind == 4:  # 1x1
            views = [tiny]
        elif kind == 5:  # huge declared dimensions
            views = [_png_declaring(rng.randrange(9000, 1 << 30), rng.randrange(9000, 1 << 30))]
        elif kind == 6:  # wrong view counts
            views = [] if rng.random() < 0.5 else [base_views[0]] * rng.randrange(4, 9)
        elif kind == 7:  # unknown ids
            fields["candidate_item_ids"] = [f"unknown-{rng.randrange(1 << 30)}"]
        elif kind == 8:  # absurd top_k
            fields["top_k"] = rng.choice([101, 10_000, (1 << 32) - 1])
        else:  # one good view, one damaged
            data = valid[rng.choice(list(valid))]
            views = [base_views[0], data[: rng.randrange(1, len(data) // 2)]]
        cases.append((pb.IdentifyRequest(views=views, rerank_policy=ALWAYS, **fields), str(kind)))
    return cases


def _rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def _expect_invalid(request: pb.IdentifyRequest) -> bool:
    """Our own verdict on a request, from the same checks the server applies."""
    if not 1 <= len(request.views) <= 3 or request.top_k > 100 or request.candidate_item_ids:
        return True
    try:
        for view in request.views:
            decode_image(view, ImageLimits())
    except InvalidInputError:
        return True
    return False


def _fuzz(stack, query_request, count: int) -> None:
    _, embed_gate = stack()
    target = f"127.0.0.1:{embed_gate.port}"
    cases = malformed_requests(count, seed=7, base_views=list(query_request.views))
    expected_invalid = [_expect_invalid(request) for request, _ in cases]
    assert sum(expected_invalid) >= 0.99 * count  # the generator really makes bad requests
    rss_before = _rss_bytes()
    with grpc.insecure_channel(target) as channel:
        stub = pb_grpc.IdentifierStub(channel)
        with ThreadPoolExecutor(4) as pool:
            outcomes = list(pool.map(lambda case: identify_once(stub, case[0], 10.0), cases))
    growth = _rss_bytes() - rss_before
    wrong = [
        (kind, o.code)
        for (_, kind), o, invalid in zip(cases, outcomes, expected_invalid, strict=True)
        if (o.code == grpc.StatusCode.INVALID_ARGUMENT) != invalid
        or o.code not in (grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT)
    ]
    assert not wrong, wrong[:10]
    assert health(target) == health_pb2.HealthCheckResponse.SERVING
    assert growth < 300 * 1024 * 1024, f"RSS grew by {growth / 2**20:.0f} MiB over {count} hostile requests"
    print(
        f"fuzz: {count} requests, {sum(expected_invalid)} INVALID_ARGUMENT, "
        f"RSS growth {growth / 2**20:.1f} MiB"
    )


def test_fuzz_1000_malformed_requests(stack, query_request):
    _fuzz(stack, query_request, 1000)


@pytest.mark.slow
def test_fuzz_10000_malformed_requests(stack, query_request):
    _fuzz(stack, query_request, 10_000)
