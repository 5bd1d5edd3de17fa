"""Long work stops early: between views and between pairs it checks the call's deadline and cancellation."""

from __future__ import annotations

import threading
import time

from roboeye.errors import CancelledError, DeadlineExceededError


def check_stop(deadline: float | None, cancelled: threading.Event | None = None, what: str = "work") -> None:
    """Raise when the caller cancelled or ``deadline`` (a time.monotonic() value) has passed."""
    if cancelled is not None and cancelled.is_set():
        raise CancelledError(f"the call was cancelled during {what}")
    if deadline is not None and time.monotonic() >= deadline:
        raise DeadlineExceededError(f"the deadline passed during {what}")
