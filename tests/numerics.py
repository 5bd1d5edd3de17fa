"""The CPU path a numerics test runs on, so CI can vary it.

``make test-numerics`` runs the tests marked ``numerics`` under ``ATEN_CPU_CAPABILITY=default`` and
``avx2`` (torch's kernels, read when torch is imported) with 1 and 2 threads: ``ROBOEYE_TEST_THREADS``
names the thread count, and every test that would pin its own count takes it from here instead.
"""

from __future__ import annotations

import os

THREADS_ENV = "ROBOEYE_TEST_THREADS"


def thread_count(default: int) -> int:
    """``ROBOEYE_TEST_THREADS`` when set, else the test's own ``default``."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if not value:
        return default
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"{THREADS_ENV} must be a positive integer, got {value!r}")
    return int(value)


def use_threads(default: int) -> int:
    """Set torch's intra-op threads and FAISS's OpenMP threads to ``thread_count(default)``."""
    import faiss
    import torch

    count = thread_count(default)
    torch.set_num_threads(count)
    faiss.omp_set_num_threads(count)
    return count
