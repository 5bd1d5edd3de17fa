"""Catalog swaps without downtime: load a new bundle beside the served one, validate, warm, swap.

Each call leases the served object once (``lease``) and uses it to the end,
so every answer comes from exactly one catalog version; a replaced version is
closed only when its last lease ends. A bundle that fails to
load, validate or warm is refused and the old one keeps serving. The publish
pointer can be watched so a new publication is picked up by itself.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

from roboeye.bundle import Manifest, read_manifest, resolve_bundle
from roboeye.errors import BundleError, CatalogMismatchError, RoboEyeError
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
    data = served.manifest.data
    metrics.set_catalog(
        service,
        served.manifest.version,
        data["embedder"]["backend"],
        data["scorer"]["backend"],
        int(data["item_count"]),
        datetime.fromisoformat(data["created_at"]).timestamp(),
    )


def backend_identity(manifest: Manifest) -> dict[str, Any]:
    """What must not change across a swap: backend ids and the checksums of any weights they load."""
    identity: dict[str, Any] = {}
    for stage in ("embedder", "scorer"):
        spec = manifest.data[stage]
        identity[stage] = spec["backend"]
        for key, value in spec["config"].items():
            if key.endswith("sha256"):
                identity[f"{stage}.{key}"] = value
    return identity


class CatalogHolder(Generic[S]):
    """Holds the served catalog object (and, with ``keep`` > 1, the previous ones by version)."""

    def __init__(
        self,
        service: str,
        source: Path,
        load: Callable[[Path], S],
        keep: int = 1,
        on_swap: Callable[[S], None] = lambda _: None,
    ) -> None:
        self.service, self.source, self._load, self.keep, self._on_swap = service, source, load, keep, on_swap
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
                        f"catalog {version} is not loaded here (serving {', '.join(self._served)})"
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
            versions[served.manifest.version] = served
            while len(versions) > self.keep:
                _, old = versions.popitem(last=False)
                if id(old) in self._leases:
                    self._retired[id(old)] = old
                else:
                    old.close()
            self._served = versions
        self._on_swap(served)

    def reload(self, bundle: Path | None = None) -> tuple[str, str, bool]:
        """Swap in ``bundle`` (default: what the source names now); returns (previous, current, changed)."""
        with self._lock:
            previous = self.version
            target = resolve_bundle(bundle or self.source)
            if target.name == previous:
                return previous, previous, False
            try:
                identity = backend_identity(read_manifest(target, verify_checksums=False))
                if identity != self.identity:
                    raise BundleError(
                        f"bundle {target.name} uses {identity}, this service serves {self.identity}"
                    )
                served = self._load(target)
            except (RoboEyeError, OSError, ValueError) as exc:
                RELOADS.labels(self.service, "refused").inc()
                log.error("refused catalog %s, still serving %s: %s", target, previous, exc)
                raise BundleError(f"refused catalog {target.name}, still serving {previous}: {exc}") from None
            self._install(served)
            RELOADS.labels(self.service, "swapped").inc()
            log.info("%s: swapped catalog %s -> %s", self.service, previous, served.manifest.version)
            return previous, served.manifest.version, True

    def watch(self, interval_seconds: float) -> None:
        """Poll the publish pointer every ``interval_seconds`` and reload when it changes."""

        def loop() -> None:
            while not self._stop.wait(interval_seconds):
                try:
                    if resolve_bundle(self.source).name != self.version:
                        self.reload()
                except RoboEyeError:
                    pass  # logged by reload; the old catalog keeps serving

        self._watcher = threading.Thread(target=loop, name=f"{self.service}-catalog-watch", daemon=True)
        self._watcher.start()

    def close(self) -> None:
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(timeout=5)
        with self._lease_lock:
            for served in [*self._served.values(), *self._retired.values()]:
                served.close()
