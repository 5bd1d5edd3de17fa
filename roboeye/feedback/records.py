"""What an exception station says about an answer, and the checks a record passes before it is written.

A robot cell sends what it could not identify, or identified wrongly, to an exception station, where a
person says what the item is. A record holds the views the robot sent, the answer it got (catalog
version, ranked item ids, verdict, confidence) and that decision: the true item id, or a new item with
the id it will have. Every size and id is checked here, before a store writes anything.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

from roboeye.answers import MAX_ITEM_ID_CHARS, Verdict
from roboeye.bundle.store import VERSION_NAME
from roboeye.errors import InvalidInputError, NotFoundError

if TYPE_CHECKING:
    from roboeye.feedback.store import FeedbackStore
    from roboeye.images import ImageLimits

MAX_VIEWS = 3  # as Identify takes
MAX_ANSWERED_ITEMS = 100  # Identify's largest top_k
MAX_REQUEST_ID_CHARS = 128
# by the format read_header reports; MPO is a JPEG with further pictures after the first (phone and
# stereo cameras), which every JPEG reader reads as its first
IMAGE_EXTENSIONS = {"JPEG": "jpg", "MPO": "jpg", "PNG": "png", "WEBP": "webp"}


@dataclass(frozen=True)
class AnswerSeen:
    """The Identify answer the robot got, as it reports it."""

    catalog_version: str  # empty: the version the service serves now
    item_ids: tuple[str, ...]  # the matches' item ids, in answer order
    verdict: Verdict
    confidence: float | None


@dataclass(frozen=True)
class Feedback:
    """One exception-station decision about one answer."""

    views: tuple[bytes, ...]  # encoded as the robot sent them
    answer: AnswerSeen
    true_item_id: str
    new_item: bool  # the catalog lacks the item: true_item_id is the id it will have
    station_id: str
    request_id: str = ""  # the caller's id for retries: a record is written once per request id

    @property
    def top_right(self) -> bool:
        """Whether the answer's top item was the true one (never for an item the catalog lacked)."""
        return not self.new_item and self.answer.item_ids[:1] == (self.true_item_id,)


@dataclass(frozen=True)
class Receipt:
    record_id: int
    created: bool  # False: the request id was recorded before, nothing new was written


class KnownCatalog(Protocol):
    """What a service can check feedback against."""

    served_version: str

    def has_version(self, version: str) -> bool:
        """Whether ``version`` (a plain version name) is a catalog version this service could have served."""
        ...

    def has_item(self, item_id: str) -> bool:
        """Whether the served catalog holds ``item_id``."""
        ...


def check_id(value: str, what: str, max_chars: int = MAX_ITEM_ID_CHARS) -> str:
    """``value`` if it is a non-empty id of at most ``max_chars`` characters that is safe as a file or path
    component (exports name files after records) and reads back from a CSV as itself (the offline jobs
    strip each cell); InvalidInputError naming the problem otherwise."""
    if not value:
        raise InvalidInputError(f"{what} is empty")
    if len(value) > max_chars:
        raise InvalidInputError(f"{what} has {len(value)} characters, at most {max_chars} allowed")
    if value != value.strip():
        raise InvalidInputError(f"{what} {value[:64]!r} begins or ends with whitespace")
    if "/" in value or "\\" in value or ".." in value or any(ord(c) < 32 or ord(c) == 127 for c in value):
        raise InvalidInputError(
            f"{what} {value[:64]!r} contains a path character ('/', '\\', '..' or a control character)"
        )
    return value


def check_feedback(feedback: Feedback, limits: ImageLimits | None = None) -> list[str]:
    """Check every size and id of ``feedback`` without decoding a pixel; returns each view's image format
    (a key of IMAGE_EXTENSIONS) from its header. Identify's image limits apply to each view."""
    from roboeye.images import ImageLimits, read_header  # loads cv2: not when a client imports this module

    limits = limits or ImageLimits()
    views = feedback.views
    if not views:
        raise InvalidInputError("the feedback has no views; send the 1 to 3 views the robot sent")
    if len(views) > MAX_VIEWS:
        raise InvalidInputError(f"got {len(views)} views, at most {MAX_VIEWS} allowed")
    formats = [str(read_header(data, limits, f"view {i + 1}").format) for i, data in enumerate(views)]
    check_id(feedback.true_item_id, "true_item_id")
    check_id(feedback.station_id, "station_id")
    if feedback.request_id:
        check_id(feedback.request_id, "request_id", MAX_REQUEST_ID_CHARS)
    answer = feedback.answer
    if len(answer.item_ids) > MAX_ANSWERED_ITEMS:
        raise InvalidInputError(
            f"got {len(answer.item_ids)} answered item ids, at most {MAX_ANSWERED_ITEMS} allowed"
        )
    for rank, item_id in enumerate(answer.item_ids, start=1):
        check_id(item_id, f"answered item {rank}")
    if answer.catalog_version and not VERSION_NAME.fullmatch(answer.catalog_version):
        raise InvalidInputError(
            f"catalog_version {answer.catalog_version[:64]!r} is not a version name (1-128 letters, digits, "
            "'.', '_' or '-', starting with a letter or digit)"
        )
    if answer.confidence is not None and not 0.0 <= answer.confidence <= 1.0:
        raise InvalidInputError(f"confidence is {answer.confidence}, it must be in [0, 1] (or unset)")
    return formats


def check_against_catalog(feedback: Feedback, catalog: KnownCatalog) -> Feedback:
    """``feedback`` with its catalog version filled in (empty: the served one), once the version is known
    (NotFoundError otherwise) and a true item not marked new is in the served catalog."""
    version = feedback.answer.catalog_version or catalog.served_version
    if not catalog.has_version(version):
        raise NotFoundError(f"catalog version {version!r} is not under this service's publish root")
    if not feedback.new_item and not catalog.has_item(feedback.true_item_id):
        raise InvalidInputError(
            f"true item {feedback.true_item_id!r} is not in catalog {catalog.served_version}: "
            "record it as a new item if the catalog lacks it"
        )
    return replace(feedback, answer=replace(feedback.answer, catalog_version=version))


def record_feedback(
    store: FeedbackStore,
    feedback: Feedback,
    catalog: KnownCatalog | None = None,
    limits: ImageLimits | None = None,
) -> tuple[Feedback, Receipt]:
    """Check ``feedback`` (and, given a catalog, its version and true item), then write it in one
    transaction; returns it as recorded and the receipt, once the record is durable. Nothing is written
    when a check fails."""
    formats = check_feedback(feedback, limits)
    if catalog is not None:
        feedback = check_against_catalog(feedback, catalog)
    elif not feedback.answer.catalog_version:
        raise InvalidInputError("catalog_version is empty; name the version that answered")
    return feedback, store.record(feedback, formats)
