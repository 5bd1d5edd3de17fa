"""Learning from exceptions: feedback records (``records``) and the stores that keep them (``store``)."""

from roboeye.feedback.records import (
    AnswerSeen,
    Feedback,
    KnownCatalog,
    Receipt,
    check_feedback,
    check_id,
    record_feedback,
)
from roboeye.feedback.store import FeedbackStore, StoredRecord, StoredView, open_store

__all__ = [
    "AnswerSeen",
    "Feedback",
    "FeedbackStore",
    "KnownCatalog",
    "Receipt",
    "StoredRecord",
    "StoredView",
    "check_feedback",
    "check_id",
    "open_store",
    "record_feedback",
]
