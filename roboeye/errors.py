"""Domain errors. Services map them to gRPC status codes in one place (services/common/status.py)."""


class RoboEyeError(Exception):
    """Base class of every error this package raises on purpose."""


class InvalidInputError(RoboEyeError):
    """The caller sent something we cannot accept (maps to INVALID_ARGUMENT)."""


class OverloadedError(RoboEyeError):
    """Too much work queued; the caller should retry later (maps to RESOURCE_EXHAUSTED)."""


class UnavailableError(RoboEyeError):
    """No catalog loaded, shutting down, or a dependency is down (maps to UNAVAILABLE)."""


class NotFoundError(RoboEyeError):
    """Something the caller named does not exist here, e.g. a catalog version (maps to NOT_FOUND)."""


class UnsupportedError(RoboEyeError):
    """This service, as configured, does not offer the call (maps to UNIMPLEMENTED)."""


class CatalogMismatchError(RoboEyeError):
    """Two parts disagree on the catalog version (maps to FAILED_PRECONDITION)."""


class OptionError(RoboEyeError):
    """A backend option the user gave is unknown or out of range."""


class BundleError(RoboEyeError):
    """An index bundle is missing, incomplete, corrupt or built by another backend."""


class CheckpointError(RoboEyeError):
    """A model checkpoint is missing keys, has unexpected keys or mismatched shapes."""


class RerankFailedError(RoboEyeError):
    """Stage two could not answer; embed-gate falls back to the 2D ranking with ``reason`` as the cause."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason  # e.g. "reranker_unavailable", "deadline", "catalog_mismatch"


class DeadlineExceededError(RoboEyeError):
    """The call's deadline passed before its work could run (maps to DEADLINE_EXCEEDED)."""


class CancelledError(RoboEyeError):
    """The caller cancelled the call; its work was dropped (maps to CANCELLED)."""
