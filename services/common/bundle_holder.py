"""Catalog swaps without downtime: load a new bundle beside the served one, validate, warm, swap.

Each call leases the served object once (``lease``) and uses it to the end,
so every answer comes from exactly one catalog version; a replaced version is
closed only when its last lease ends. A bundle that fails to
load, validate or warm is refused and the old one keeps serving. The publish
pointer can be watched so a new publication is picked up by itself.

A reload names a version under the publish root, never a path; every attempt is
logged at WARNING with its caller and counted by result.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

from roboeye.bundle import (
    POINTER,
    Manifest,
    check_version_name,
    is_publish_root,
    publish_root_of,
    read_manifest,
    read_pointer,
)
from roboeye.errors import BundleError, CatalogMismatchError, InvalidInputError, RoboEyeError
from services.common import metrics
from services.common.batching import MicroBatcher
from services.common.metrics import RELOADS

log = logging.getLogger(__name__)


class Served(Protocol):
    manifest: Manifest

    def close(self) -> None: ...


S = TypeVar("S", bound=Served)
E = TypeVar("E")


@dataclass
class ServedEngine(Generic[E]):
    """One catalog version as a service holds it: its domain engine and the micro-batcher in front of it."""

    engine: E
    batcher: MicroBatcher = field(repr=False)

    @property
    def manifest(self) -> Manifest:
        return self.engine.catalog.manifest

    def close(self) -> None:
        self.batcher.close()


def publish_catalog_metrics(service: str, served: Served) -> None:
    """The catalog-info gauges for the version just swapped in."""
    manifest = served.manifest
    metrics.set_catalog(
        service,
        manifest.version,
        manifest.content.embedder.backend,
        manifest.content.scorer.backend,
        manifest.content.item_count,
        datetime.fromisoformat(manifest.created_at).timestamp(),
    )
    stats = (manifest.content.confidence or {}).get("stats", {})
    answers = stats.get("answers")
    metrics.set_calibration(
        service, answers["identified_share"] if answers else None, stats.get("target_precision")
    )


def backend_identity(manifest: Manifest) -> dict[str, Any]:
    """What must not change across a swap: backend ids and the checksums of any weights they load."""
    identity: dict[str, Any] = {}
    for stage, spec in (("embedder", manifest.content.embedder), ("scorer", manifest.content.scorer)):
        identity[stage] = spec.backend
        for key, value in spec.config.items():
            if key.endswith("sha256"):
                identity[f"{stage}.{key}"] = value
    return identity


class BundleHolder(Generic[S]):
    """Holds the served catalog object (and, with ``keep`` > 1, the previous ones by version).

    ``source`` is a publish root, or a version directory (then its parent is the root reloads name
    versions in).
    """

    def __init__(
        self,
        service: str,
        source: Path,
        load: Callable[[Path], S],
        keep: int = 1,
        on_swap: Callable[[S], None] = lambda _: None,
    ) -> None:
        self.service, self.source, self._load, self.keep, self._on_swap = service, source, load, keep, on_swap
        self.root = source if is_publish_root(source) else publish_root_of(source)
        self._lock = threading.Lock()  # one reload at a time
        self._served: OrderedDict[str, S] = OrderedDict()  # version -> object, newest last
        self._leases: dict[int, int] = {}  # id(object) -> calls using it
        self._retired: dict[int, S] = {}  # replaced, closed when its last lease ends
        self._lease_lock = threading.Lock()
        first = load(source)
        self.identity = backend_identity(first.manifest)
        self._install(first)
        self._stop = threading.Event()
        self._watcher: threading.Thread | None = None
        self._polled_state = self._pointer_state()  # what the watcher last acted on
        self._refused_at: float | None = None

    @property
    def current(self) -> S:
        return next(reversed(self._served.values()))

    @property
    def version(self) -> str:
        return self.current.manifest.version

    @contextmanager
    def lease(self, version: str = "") -> Iterator[S]:
        """The current object (or the one serving ``version``), kept open until the block ends."""
        with self._lease_lock:
            if version:
                served = self._served.get(version)
                if served is None:
                    raise CatalogMismatchError(
                        f"catalog {version[:128]!r} is not loaded here (serving {', '.join(self._served)})"
                    )
            else:
                served = self.current
            self._leases[id(served)] = self._leases.get(id(served), 0) + 1
        try:
            yield served
        finally:
            with self._lease_lock:
                self._leases[id(served)] -= 1
                if self._leases[id(served)] == 0:
                    del self._leases[id(served)]
                    if id(served) in self._retired:
                        self._retired.pop(id(served)).close()

    def _install(self, served: S) -> None:
        with self._lease_lock:
            versions = self._served.copy()
            replaced = versions.pop(served.manifest.version, None)  # same version, other content
            versions[served.manifest.version] = served
            old = [replaced] if replaced is not None else []
            while len(versions) > self.keep:
                old.append(versions.popitem(last=False)[1])
            for item in old:
                if id(item) in self._leases:
                    self._retired[id(item)] = item
                else:
                    item.close()
            self._served = versions
        self._on_swap(served)

    def _target(self, version: str) -> tuple[Path, str, str | None]:
        """What a reload of ``version`` ('' = the published one) loads: (load path, version, pinned hash).

        The published version is loaded through the root, so its manifest is checked against the pin.
        """
        if version:
            try:
                check_version_name(version)
            except BundleError as exc:
                raise InvalidInputError(
                    f"Reload takes a version name under the publish root; {exc}"
                ) from None
        if not is_publish_root(self.source):
            if version and version != self.source.name:
                return self.root / version, version, None
            return self.source, self.source.name, None
        pointer = read_pointer(self.source)
        if not version or version == pointer.version:
            return self.source, pointer.version, pointer.manifest_sha256
        return self.root / version, version, None

    def _serves(self, version: str, pinned: str | None) -> bool:
        served = self._served.get(version)
        return served is not None and served is self.current and pinned in (None, served.manifest.sha256)

    def reload(self, version: str = "", caller: str = "unknown") -> tuple[str, str, bool]:
        """Swap in ``version`` under the publish root (default: the published one).

        Returns (previous, current, changed); a refusal raises and the old catalog keeps serving.
        """
        with self._lock:
            previous = self.version
            try:
                path, wanted, pinned = self._target(version)
                if self._serves(wanted, pinned):
                    RELOADS.labels(self.service, "unchanged").inc()
                    log.warning("%s: reload by %s: already serving %s", self.service, caller, previous)
                    return previous, previous, False
                identity = backend_identity(read_manifest(path, verify_checksums=False))
                if identity != self.identity:
                    raise BundleError(f"bundle {wanted} uses {identity}, this service serves {self.identity}")
                served = self._load(path)
            except Exception as exc:  # whatever went wrong, the old catalog keeps serving
                RELOADS.labels(self.service, "refused").inc()
                reason = str(exc) if isinstance(exc, RoboEyeError | OSError) else type(exc).__name__
                log.warning(
                    "%s: reload by %s refused, still serving %s: %s", self.service, caller, previous, reason
                )
                if isinstance(exc, InvalidInputError):
                    raise
                raise BundleError(
                    f"refused catalog {version or POINTER}, still serving {previous}: {reason}"
                ) from None
            self._install(served)
            RELOADS.labels(self.service, "swapped").inc()
            log.warning(
                "%s: reload by %s: swapped catalog %s -> %s",
                self.service,
                caller,
                previous,
                served.manifest.version,
            )
            return previous, served.manifest.version, True

    def _pointer_state(self) -> bytes | str:
        """The raw publish pointer (or why it cannot be read); the watcher acts when it changes."""
        if not is_publish_root(self.source):
            return b""
        try:
            with open(self.source / POINTER, "rb") as handle:
                return handle.read(4096)
        except OSError as exc:
            return f"unreadable: {exc.errno}"

    def poll(self, retry_seconds: float = 60.0) -> None:
        """One watcher step: reload when the pointer changed, or retry a refused one after ``retry_seconds``.

        Never raises: reload logs and counts its own refusals, anything else is logged here.
        """
        try:
            state, now = self._pointer_state(), time.monotonic()
            retry = self._refused_at is not None and now - self._refused_at >= retry_seconds
            if state == self._polled_state and not retry:
                return
            self._polled_state = state
            try:
                self.reload(caller="watcher")
                self._refused_at = None
            except RoboEyeError:
                self._refused_at = now  # logged and counted by reload
        except Exception:  # the watcher must outlive any error
            log.exception("%s: catalog watcher step failed; still serving %s", self.service, self.version)

    def watch(self, interval_seconds: float, retry_seconds: float = 60.0) -> None:
        """Poll the publish pointer every ``interval_seconds`` and reload when it changes."""

        def loop() -> None:
            while not self._stop.wait(interval_seconds):
                self.poll(retry_seconds)

        self._watcher = threading.Thread(target=loop, name=f"{self.service}-catalog-watch", daemon=True)
        self._watcher.start()

    def close(self) -> None:
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(timeout=5)
        with self._lease_lock:
            for served in [*self._served.values(), *self._retired.values()]:
                served.close()
