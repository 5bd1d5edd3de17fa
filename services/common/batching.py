"""Micro-batching in the manner of Triton's dynamic batcher.

Calls wait in a bounded queue; a worker takes up to ``max_batch`` of them, or
whatever arrived within ``max_delay_seconds`` of the first, and runs them as
one batch. A full queue refuses new calls at once (OverloadedError). Calls
whose deadline passed or that were cancelled while queued are dropped before
the batch runs.

At ``max_batch`` 1 there is nothing to group, so a call runs on its caller's
thread (no hand-off to the worker and back, measured in ``bench/grpc_overhead.py``),
one at a time, with the same bounded wait, refusals and drops; a call that has
started runs to its end, as the worker's batch does.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Generic, TypeVar

from roboeye.errors import CancelledError, DeadlineExceededError, OverloadedError, UnavailableError
from services.common.metrics import BATCH_SIZE, QUEUE_DEPTH, REJECTED

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True)
class BatchingConfig:
    max_batch: int | None = None  # None: by the backend (batched_max), 1 = no batching
    max_delay_seconds: float = 0.002
    max_queue: int = 64


BATCHED_MAX = 8  # the micro-batch limit for backends that gain from batching


def for_backend(config: BatchingConfig, gains_from_batches: bool) -> BatchingConfig:
    """``config`` with its batch limit settled: micro-batching only for a backend that gains from it
    (its ``gains_from_batches``, set from ``python -m bench.run --only batching``)."""
    if config.max_batch is not None:
        return config
    return replace(config, max_batch=BATCHED_MAX if gains_from_batches else 1)


def _dropped(deadline: float | None, cancelled: threading.Event | None) -> Exception | None:
    """Why a queued call must not run, if it must not."""
    if cancelled is not None and cancelled.is_set():
        return CancelledError("the call was cancelled while queued")
    if deadline is not None and time.monotonic() >= deadline:
        return DeadlineExceededError("the deadline passed while the call was queued")
    return None


@dataclass
class _Pending(Generic[T, R]):
    item: T
    deadline: float | None
    cancelled: threading.Event | None
    future: Future = field(default_factory=Future)


class MicroBatcher(Generic[T, R]):
    """``run(items) -> results`` is called on the worker thread (at ``max_batch`` 1, the caller's) with
    1..max_batch items, in arrival order.

    A result that is an exception instance fails only its own call.
    """

    def __init__(
        self, service: str, name: str, run: Callable[[list[T]], list[R]], config: BatchingConfig
    ) -> None:
        if config.max_batch is None or config.max_batch < 1 or config.max_queue < 1:
            raise ValueError(f"batching sizes must be at least 1, got {config}")
        self.service, self.name, self.run, self.config = service, name, run, config
        self._depth = QUEUE_DEPTH.labels(service, name)  # label lookups once, not per call
        self._sizes = BATCH_SIZE.labels(service, name)
        self._refused = REJECTED.labels(service, "queue_full")
        self._queue: queue.Queue[_Pending[T, R] | None] = queue.Queue(maxsize=config.max_queue)
        self._closed = False
        self._inline = config.max_batch == 1
        self._slot = threading.BoundedSemaphore(1)  # inline: the one call running
        self._waiting = 0  # inline: calls waiting for the slot
        self._waiting_lock = threading.Lock()
        self._worker: threading.Thread | None = None
        if not self._inline:
            self._worker = threading.Thread(target=self._work, name=f"{name}-batcher", daemon=True)
            self._worker.start()

    @property
    def queue_depth(self) -> int:
        return self._waiting if self._inline else self._queue.qsize()

    def submit(self, item: T, deadline: float | None = None, cancelled: threading.Event | None = None) -> R:
        """Queue one call and wait for its result (or its error) until ``deadline`` (time.monotonic())."""
        if self._closed:
            raise UnavailableError(f"the {self.name} batcher is shut down")
        if self._inline:
            return self._run_inline(item, deadline, cancelled)
        pending: _Pending[T, R] = _Pending(item, deadline, cancelled)
        try:
            self._queue.put_nowait(pending)
        except queue.Full:
            raise self._full() from None
        self._depth.set(self._queue.qsize())
        timeout = None if deadline is None else max(deadline - time.monotonic(), 0.0)
        try:
            return pending.future.result(timeout=timeout)
        except TimeoutError:
            pending.future.cancel()
            raise DeadlineExceededError(f"the deadline passed waiting for {self.name}") from None

    def _full(self) -> OverloadedError:
        self._refused.inc()
        waiting = self.config.max_queue
        return OverloadedError(f"{self.name} queue is full ({waiting} calls waiting); retry later")

    def _run_inline(self, item: T, deadline: float | None, cancelled: threading.Event | None) -> R:
        with self._waiting_lock:
            if self._waiting >= self.config.max_queue:
                raise self._full()
            self._waiting += 1
            self._depth.set(self._waiting)
        try:
            timeout = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            acquired = self._slot.acquire(timeout=timeout)
        finally:
            with self._waiting_lock:
                self._waiting -= 1
                self._depth.set(self._waiting)
        if not acquired:
            raise DeadlineExceededError(f"the deadline passed waiting for {self.name}")
        try:
            if (error := _dropped(deadline, cancelled)) is not None:
                raise error
            self._sizes.observe(1)
            (result,) = self.run([item])
        finally:
            self._slot.release()
        if isinstance(result, Exception):
            raise result
        return result

    def _collect(self) -> list[_Pending[T, R]] | None:
        first = self._queue.get()
        if first is None:
            return None
        batch = [first]
        until = time.monotonic() + self.config.max_delay_seconds
        while len(batch) < self.config.max_batch:
            try:
                nxt = self._queue.get(timeout=max(until - time.monotonic(), 0.0))
            except queue.Empty:
                break
            if nxt is None:
                self._queue.put(None)  # the next _collect sees the stop, after this batch
                break
            batch.append(nxt)
        self._depth.set(self._queue.qsize())
        return batch

    def _work(self) -> None:
        while (batch := self._collect()) is not None:
            live = []
            for pending in batch:
                error = _dropped(pending.deadline, pending.cancelled)
                if not pending.future.set_running_or_notify_cancel():
                    continue  # its caller gave up already
                if error is not None:
                    pending.future.set_exception(error)
                else:
                    live.append(pending)
            if not live:
                continue
            self._sizes.observe(len(live))
            try:
                results = self.run([p.item for p in live])
            except Exception as exc:  # a failed batch fails each of its calls, not the worker
                for pending in live:
                    pending.future.set_exception(exc)
                continue
            for pending, result in zip(live, results, strict=True):
                if isinstance(result, Exception):
                    pending.future.set_exception(result)
                else:
                    pending.future.set_result(result)

    def close(self) -> None:
        """Refuse new calls; stop the worker after the calls already queued."""
        self._closed = True
        self._queue.put(None)
        if self._worker is not None:
            self._worker.join(timeout=30)
