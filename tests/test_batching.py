import threading
import time

import pytest

from roboeye.errors import CancelledError, DeadlineExceededError, OverloadedError
from services.common.batching import BATCHED_MAX, BatchingConfig, MicroBatcher, for_backend


def _batcher(run, **config):
    return MicroBatcher("test", "unit", run, BatchingConfig(**config))


def test_concurrent_calls_are_grouped_and_answered_in_order():
    sizes = []

    def run(items):
        sizes.append(len(items))
        time.sleep(0.02)
        return [i * 10 for i in items]

    batcher = _batcher(run, max_batch=8, max_delay_seconds=0.05, max_queue=64)
    results = {}
    threads = [
        threading.Thread(target=lambda i=i: results.__setitem__(i, batcher.submit(i))) for i in range(16)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    batcher.close()
    assert results == {i: i * 10 for i in range(16)}
    assert max(sizes) > 1 and max(sizes) <= 8 and sum(sizes) == 16


@pytest.mark.parametrize("max_batch", [1, 2])  # 1: on the caller's thread; 2: on the worker
def test_a_full_queue_refuses_at_once(max_batch):
    release, started = threading.Event(), threading.Event()

    def run(items):
        started.set()
        return [release.wait(5) for _ in items]

    batcher = _batcher(run, max_batch=max_batch, max_queue=1)
    threads = [
        threading.Thread(target=batcher.submit, args=(i,)) for i in range(2)
    ]  # one running, one queued
    threads[0].start()
    assert started.wait(5)
    threads[1].start()
    for _ in range(250):
        if batcher.queue_depth == 1:
            break
        time.sleep(0.02)
    start = time.monotonic()
    with pytest.raises(OverloadedError, match="queue is full"):
        batcher.submit(99)
    assert time.monotonic() - start < 0.1
    release.set()
    for t in threads:
        t.join()
    batcher.close()


@pytest.mark.parametrize("max_batch", [1, 2])
def test_deadline_and_cancellation_drop_queued_calls(max_batch):
    release = threading.Event()
    ran = []

    def run(items):
        release.wait(5)
        ran.extend(items)
        return items

    batcher = _batcher(run, max_batch=max_batch, max_queue=8)
    blocker = threading.Thread(target=batcher.submit, args=("first",))
    blocker.start()
    time.sleep(0.1)
    with pytest.raises(DeadlineExceededError):
        batcher.submit("late", deadline=time.monotonic() + 0.1)
    cancelled = threading.Event()
    cancelled.set()
    errors = []
    canceller = threading.Thread(target=lambda: errors.append(_error(batcher, "gone", cancelled)))
    canceller.start()
    time.sleep(0.1)
    release.set()
    blocker.join()
    canceller.join()
    batcher.close()
    assert ran == ["first"]
    assert isinstance(errors[0], CancelledError)


def test_without_batching_a_call_runs_on_its_own_thread():
    """max_batch 1: no hand-off to a worker thread and back; errors still reach only their call."""
    seen = []

    def run(items):
        seen.append(threading.current_thread())
        return [ValueError("bad") if i < 0 else i for i in items]

    batcher = _batcher(run, max_batch=1)
    assert batcher.submit(7) == 7
    with pytest.raises(ValueError, match="bad"):
        batcher.submit(-1)
    batcher.close()
    assert seen == [threading.current_thread()] * 2
    assert not [t for t in threading.enumerate() if t.name.startswith("unit-batcher")]


def _error(batcher, item, cancelled):
    try:
        batcher.submit(item, cancelled=cancelled)
    except Exception as exc:
        return exc
    return None


def test_one_failing_item_does_not_fail_its_batch_mates():
    def run(items):
        return [ValueError(f"bad {i}") if i == 3 else i for i in items]

    batcher = _batcher(run, max_batch=8, max_delay_seconds=0.05)
    outcomes = {}

    def call(i):
        try:
            outcomes[i] = batcher.submit(i)
        except ValueError as exc:
            outcomes[i] = str(exc)

    threads = [threading.Thread(target=call, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    batcher.close()
    assert outcomes == {0: 0, 1: 1, 2: 2, 3: "bad 3", 4: 4, 5: 5}


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="at least 1"):
        _batcher(lambda items: items, max_queue=0)


def test_the_batch_limit_follows_the_backend_unless_set():

    assert for_backend(BatchingConfig(), gains_from_batches=True).max_batch == BATCHED_MAX
    assert for_backend(BatchingConfig(), gains_from_batches=False).max_batch == 1
    assert for_backend(BatchingConfig(max_batch=3), gains_from_batches=False).max_batch == 3
    with pytest.raises(ValueError):
        _batcher(lambda items: items)  # an unsettled limit is not a batcher's to guess


def test_each_service_batches_by_its_backend(coil_root, monkeypatch):
    """The served default backends (VLAD, SIFT) batch; a backend that does not claim the gain serves one
    call at a time."""
    from roboeye.backends.rootsift_vlad import RootSiftVladEmbedder
    from roboeye.backends.sift_ransac import SiftRansacScorer
    from services.embed_gate import server as embed_gate
    from services.embed_gate.remote_reranker import GrpcReranker
    from services.geometric_rerank import server as rerank

    def limits() -> tuple[int, int]:
        served_rerank = rerank._load(coil_root, rerank.RerankConfig(coil_root))
        config = embed_gate.EmbedGateConfig(coil_root, "127.0.0.1:1")
        served_identify = embed_gate._load(coil_root, config, GrpcReranker(config.reranker))
        served_rerank.close()
        served_identify.close()
        return served_identify.batcher.config.max_batch, served_rerank.batcher.config.max_batch

    assert limits() == (BATCHED_MAX, BATCHED_MAX)
    monkeypatch.setattr(RootSiftVladEmbedder, "gains_from_batches", False)
    monkeypatch.setattr(SiftRansacScorer, "gains_from_batches", False)
    assert limits() == (1, 1)
