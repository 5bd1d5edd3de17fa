"""The manifest as types: what a bundle version holds, how it was built and what calibration chose.

``manifest.json`` is written from ``Manifest.as_json`` and read by ``parse_manifest``, nowhere else.
Format 2 is written today; format 1 (bundles before this module) is read through ``migrate_v1``,
which fills the blocks older format-1 bundles lack with what their readers assumed.

A backend's ``config`` and the ``index``, ``confidence``, gate ``stats``/``training`` and ``update``
blocks stay plain JSON objects here: the backend's typed config, ``IndexSpec``, the ``Calibrator``
and the reports that print them parse their own.
"""

from __future__ import annotations

import types
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal

from roboeye.errors import BundleError

MANIFEST = "manifest.json"
FORMAT_VERSION = 2
GATE_KINDS = ("learned", "margin_rule")


def check_file_name(name: str) -> str:
    """A manifest entry must be a plain file name inside the bundle: no '/', '\\', '..' or absolute path."""
    if not name or "/" in name or "\\" in name or ".." in name or name.startswith(".") or name == MANIFEST:
        raise BundleError(f"manifest lists an invalid file name {name[:80]!r}: plain names only")
    return name


@dataclass(frozen=True)
class FileEntry:
    sha256: str
    bytes: int


@dataclass(frozen=True)
class Backend:
    """A stage's backend id and its settings (the backend's own typed config parses ``config``)."""

    backend: str
    config: dict[str, Any]


@dataclass(frozen=True)
class Embedder(Backend):
    fitted_on_queries: tuple[str, ...] = ()  # labelled query ids it learned from; gate training skips them


@dataclass(frozen=True)
class Rerank:
    pool_size: int  # K, the 2D top references sent to re-ranking
    fusion: dict[str, Any]  # ``roboeye.ranking.Fusion.as_dict()``
    # stage two verifies the pool references within this of the best 2D score (``ranking.verified``),
    # all of them where the words are read; None: all of them
    pool_margin: float | None = None

    def __post_init__(self) -> None:
        if self.pool_margin is not None and not self.pool_margin >= 0:
            raise BundleError(f"manifest rerank pool_margin must be >= 0, got {self.pool_margin}")


@dataclass(frozen=True)
class GateRecord:
    """What gate training published: a learned gate (``gate.pt``) or the label-free margin rule."""

    kind: Literal["learned", "margin_rule"]
    parent: str  # the version it was trained on
    stats: dict[str, Any]
    training: dict[str, Any]  # every choice calibration made and the figures it made it by
    threshold: float | None = None  # learned: fires at this probability
    max_margin: float | None = None  # margin rule: fires when the 2D top item leads by at most this

    def __post_init__(self) -> None:
        if self.kind not in GATE_KINDS:
            raise BundleError(f"manifest gate kind {str(self.kind)[:40]!r} is not one of {list(GATE_KINDS)}")
        if self.kind == "margin_rule" and self.max_margin is None:
            raise BundleError("manifest gate is a margin rule without max_margin")


@dataclass(frozen=True)
class Fit:
    """The catalog the embedder (and the trained index parts) were fitted on, at the last full build."""

    reference_count: int
    item_count: int


@dataclass(frozen=True)
class Changes:
    """References and items added or removed by ``index add`` / ``index remove`` since the fit."""

    added_references: int = 0
    removed_references: int = 0
    added_items: int = 0


@dataclass(frozen=True)
class Text:
    """The words the catalog's items carry (``catalog_text.json``) and the reader that read them."""

    reader: Backend | None  # read the references' words at build; stage two reads the queries' with it
    sources: tuple[str, ...]  # "references" (read off the reference views), "catalog" (its text columns)
    items_with_words: int
    read_seconds: float = 0.0  # what reading the references cost the build
    items_with_brand: int = 0  # items whose brand the catalog gives: their siblings are its items


@dataclass(frozen=True)
class Content:
    """Everything a manifest says about the catalog; the store adds version, time and files."""

    embedder: Embedder
    scorer: Backend
    dimension: int
    reference_count: int
    item_count: int
    index: dict[str, Any]  # ``IndexSpec.as_manifest()``: kind, factory, params, measured recall
    rerank: Rerank
    fit: Fit
    changes_since_fit: Changes = Changes()
    gate: GateRecord | None = None  # None: built, not yet calibrated (AUTO never re-ranks)
    confidence: dict[str, Any] | None = None  # ``Calibrator.as_dict()``; None: answers carry none
    metric: str = "inner_product"
    source: str = ""  # the catalog CSV it was built from
    built_with: str = "local"  # local | ray (ADDRESS)
    update: dict[str, Any] | None = None  # the last ``index add``/``remove``: op, parent, counts
    text: Text | None = None  # None: no words known (no reader, no catalog text)


@dataclass(frozen=True)
class Manifest:
    """A bundle version as read (or just written): where it lies, what it holds, the hash it was read at."""

    directory: Path
    version: str
    created_at: str  # ISO 8601, UTC
    content: Content
    files: dict[str, FileEntry] = field(default_factory=dict)
    sha256: str = ""  # of manifest.json as read

    def file(self, name: str) -> Path:
        if name not in self.files:
            raise BundleError(f"bundle {self.version} has no file {name!r}")
        return self.directory / check_file_name(name)

    def as_json(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "version": self.version,
            "created_at": self.created_at,
            **asdict(self.content),
            "files": {name: asdict(entry) for name, entry in self.files.items()},
        }


def parse_manifest(data: Any, directory: Path, sha256: str = "") -> Manifest:
    """A ``Manifest`` from the JSON of ``manifest.json`` (format 1 is migrated first); BundleError
    naming the first key that is missing, unknown or of the wrong type."""
    where = str(directory / MANIFEST)
    if not isinstance(data, dict):
        raise BundleError(f"{where} is not a JSON object")
    if data.get("format_version") == 1:
        data = migrate_v1(data, where)
    found = data.get("format_version")
    if found != FORMAT_VERSION:
        shown = found if isinstance(found, int) else repr(str(found)[:20])
        raise BundleError(f"{directory} has bundle format {shown}, this build reads 1 and {FORMAT_VERSION}")
    store_keys = {"format_version", "version", "created_at", "files"}
    for key in store_keys - {"format_version"}:
        if key not in data:
            raise BundleError(f"{where} lacks {key!r}")
    content = _build(Content, {k: v for k, v in data.items() if k not in store_keys}, where)
    files = _typed(dict[str, FileEntry], data["files"], f"{where}: files")
    version, created = (_typed(str, data[k], f"{where}: {k}") for k in ("version", "created_at"))
    return Manifest(directory, version, created, content, files, sha256)


def migrate_v1(data: dict[str, Any], where: str = "manifest") -> dict[str, Any]:
    """Format 1 -> 2. Format 1 grew by optional keys whose absence readers filled in; format 2 has
    them all: the embedder's training queries (none), the index (exact), the fit (the catalog as it
    is) and its changes (none); the re-rank fusion is a block (old ones held ``fusion_weight``); a
    gate names its kind (a ``threshold`` was a learned gate, a ``margin_rule`` block the rule)."""
    try:
        out = dict(data, format_version=2)
        out["embedder"] = {"fitted_on_queries": [], **data["embedder"]}
        out["index"] = data.get("index") or {"kind": "exact"}  # a legacy "type" block: IndexSpec reads it
        rerank = data["rerank"]
        fusion = rerank.get("fusion") or {"kind": "linear", "weight": rerank["fusion_weight"]}
        out["rerank"] = {"pool_size": rerank["pool_size"], "fusion": fusion}
        out.setdefault("fit", {"reference_count": data["reference_count"], "item_count": data["item_count"]})
        out["changes_since_fit"] = {**asdict(Changes()), **(data.get("changes_since_fit") or {})}
        gate = data.get("gate")
        if gate:
            kept = {"parent": gate.get("parent", ""), "stats": gate.get("stats", {})}
            kept["training"] = gate.get("training", {})
            if "margin_rule" in gate:
                out["gate"] = {**kept, "kind": "margin_rule", "max_margin": gate["margin_rule"]["max_margin"]}
            else:
                out["gate"] = {**kept, "kind": "learned", "threshold": gate.get("threshold")}
        else:
            out["gate"] = None
    except (KeyError, TypeError, AttributeError) as exc:
        raise BundleError(f"{where}: format 1 manifest cannot be read: missing or malformed {exc}") from None
    return out


def _build(cls: type, data: Any, where: str) -> Any:
    """An instance of dataclass ``cls`` from a JSON object, each field checked against its type."""
    if not isinstance(data, dict):
        raise BundleError(f"{where} is not a JSON object")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise BundleError(f"{where} has unknown keys {unknown[:5]}; known: {sorted(known)}")
    values = {}
    for name, spec in known.items():
        if name not in data:
            if spec.default is MISSING and spec.default_factory is MISSING:
                raise BundleError(f"{where} lacks {name!r}")
            continue
        values[name] = _typed(hints[name], data[name], f"{where}: {name}")
    return cls(**values)


def _typed(hint: Any, value: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (hint,) = [a for a in args if a is not type(None)]
        return _typed(hint, value, where)
    if is_dataclass(hint):
        return _build(hint, value, where)
    if origin is Literal:
        return value  # checked by the dataclass
    if origin is tuple:
        if not isinstance(value, list) or not all(isinstance(v, args[0]) for v in value):
            raise BundleError(f"{where} is not a list of {args[0].__name__}")
        return tuple(value)
    if origin is dict:
        if not isinstance(value, dict):
            raise BundleError(f"{where} is not a JSON object")
        return {k: _typed(args[1], v, f"{where}.{k}") for k, v in value.items()} if args else value
    ok = (
        isinstance(value, int | float) and not isinstance(value, bool)
        if hint is float
        else isinstance(value, hint) and not (hint is int and isinstance(value, bool))
        if hint is not Any
        else True
    )
    if not ok:
        raise BundleError(f"{where} is {type(value).__name__}, expected {getattr(hint, '__name__', hint)}")
    return float(value) if hint is float else value
