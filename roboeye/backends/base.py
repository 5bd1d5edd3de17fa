"""The two backend interfaces every stage implementation plugs into.

Images are RGB ``uint8`` arrays of shape (H, W, 3). Legend: N images, D descriptor
dimension, K candidate references.
"""

from __future__ import annotations

import types
import typing
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from roboeye.errors import OptionError
from roboeye.local_features import FeatureLayout, LocalFeatures


def check_options(backend: str, known: frozenset[str], options: dict[str, Any]) -> dict[str, Any]:
    """``options`` if every key is one of ``known``, else OptionError naming the unknown and known ones."""
    unknown = sorted(set(options) - known)
    if unknown:
        raise OptionError(
            f"the {backend} backend has no option {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    return options


def dataclass_option_names(config_type: type) -> frozenset[str]:
    return frozenset(f.name for f in fields(config_type))


def check_option_types(backend: str, config: Any) -> None:
    """OptionError naming the first field of the dataclass ``config`` whose value does not have its
    annotated type (user options arrive as parsed JSON): int (not bool), float (an int too), str,
    bool, a Literal's values, a union of these or None, tuple[X, ...], a nested dataclass."""
    hints = typing.get_type_hints(type(config))
    for f in fields(config):
        value = getattr(config, f.name)
        if not _has_type(value, hints[f.name]):
            raise OptionError(f"{backend} option {f.name} must be {_type_name(hints[f.name])}, got {value!r}")


def _has_type(value: Any, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_has_type(value, arg) for arg in args)
    if origin is Literal:
        return value in args
    if origin is tuple:
        return isinstance(value, (tuple, list)) and all(_has_type(v, args[0]) for v in value)
    if hint is type(None):
        return value is None
    if hint in (int, float):
        return isinstance(value, (int, float) if hint is float else int) and not isinstance(value, bool)
    if hint in (str, bool) or is_dataclass(hint):
        return isinstance(value, hint)
    return True  # not checked here


def _type_name(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return "one of " + ", ".join(repr(arg) for arg in args)
    if origin is tuple:
        return f"a list of {_type_name(args[0])}"
    return getattr(hint, "__name__", None) or str(hint)


Blocks = Sequence[tuple[int, float]]  # (length, share of the squared norm) of each unit block, in order


def block_rescaling(old: Blocks, new: Blocks) -> Callable[[np.ndarray], np.ndarray]:
    """For vectors of unit blocks side by side with the shares ``old``: the map of (N, D) such
    vectors, or means of them, to unit rows with the shares ``new`` (same lengths). A block at 0
    is zeros, so one that holds 0 in ``old`` cannot be scaled back."""
    if [size for size, _ in old] != [size for size, _ in new]:
        raise ValueError(f"the blocks' lengths differ: {list(old)} against {list(new)}")
    lost = [i for i, ((_, o), (_, n)) in enumerate(zip(old, new, strict=True)) if o <= 0.0 < n]
    if lost:
        raise ValueError(f"blocks {lost} hold 0 of the norm in {list(old)}, so not {list(new)}")
    factors = [np.sqrt(n / o) if o > 0.0 else 0.0 for (_, o), (_, n) in zip(old, new, strict=True)]
    scale = np.repeat(np.array(factors, np.float32), [size for size, _ in old])  # (D,)
    dim = len(scale)

    def convert(vectors: np.ndarray) -> np.ndarray:
        rows = np.asarray(vectors, np.float32).reshape(-1, dim) * scale
        return (rows / np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)).astype(np.float32)

    return convert


class GlobalEmbedder(ABC):
    """Stage one: one L2-normalised global vector per image.

    Implementations with parts learned from the catalog (codebooks, PCA) fit them
    in ``fit``; deep backends ignore it. ``save``/``load`` move those parts, and
    any config, in and out of an index bundle directory.
    """

    backend_id: ClassVar[str]
    learns_from_photos: ClassVar[bool] = False  # whether ``fit`` uses labelled training photos
    gains_from_batches: ClassVar[bool] = False  # one ``embed`` of B images beats B calls (a batched forward)

    @classmethod
    @abstractmethod
    def option_names(cls) -> frozenset[str]:
        """The options a user may give (``--embedder-option KEY=VALUE``); see ``from_options``."""

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> GlobalEmbedder:
        """``from_config`` on user options, after refusing any unknown key."""
        return cls.from_config(check_options(cls.backend_id, cls.option_names(), options))

    @property
    @abstractmethod
    def dim(self) -> int:
        """D, the length of each embedding."""

    def fit(  # noqa: B027 (optional hook, not abstract)
        self,
        images: Sequence[np.ndarray],
        item_ids: Sequence[str] = (),
        training: Sequence[tuple[np.ndarray, str]] = (),
    ) -> None:
        """Learn catalog-specific parts from the reference images (default: nothing to learn).

        ``item_ids`` name each image's item; ``training`` = (photo, item id) pairs of labelled
        query photos, for backends that learn from them (the VLAD embedder's learned whitening).
        """

    @abstractmethod
    def embed(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Embed N images: returns (N, D) float32, each row of unit length."""

    def embed_with_features(self, images: Sequence[np.ndarray]) -> tuple[np.ndarray, list[Any] | None]:
        """``embed`` and the N images' local features where the backend extracts some a verifier can
        re-use (``roboeye.local_features.LocalFeatures``); None when it has none (the default)."""
        return self.embed(images), None

    def embed_views(self, views: Sequence[np.ndarray]) -> np.ndarray:
        """One query's S views -> one (D,) unit vector. Backends with a trained fusion head override this."""
        return self.fuse_views(self.embed(views))

    def embed_queries(self, queries: Sequence[Sequence[np.ndarray]]) -> list[np.ndarray]:
        """Several queries' views in one ``embed`` call (what micro-batching buys): B x (D,) unit vectors."""
        return [embedding for embedding, _ in self.embed_queries_and_features(queries)]

    def embed_queries_and_features(
        self, queries: Sequence[Sequence[np.ndarray]]
    ) -> list[tuple[np.ndarray, list[Any] | None]]:
        """``embed_queries`` with each query's per-view local features (see ``embed_with_features``)."""
        if type(self).embed_views is not GlobalEmbedder.embed_views:  # a trained fusion head: per query
            return [(self.embed_views(views), None) for views in queries]
        vectors, features = self.embed_with_features([image for views in queries for image in views])
        bounds = np.cumsum([0] + [len(views) for views in queries]).tolist()
        return [
            (self.fuse_views(vectors[a:b]), None if features is None else features[a:b])
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]

    def part_weights(self) -> dict[str, tuple[float, tuple[float, ...]]]:
        """Weights between descriptor parts that calibration may re-choose without refitting:
        name -> (current value, candidate values). Empty when there are none (the default)."""
        return {}

    def part_blocks(self) -> Blocks:
        """The embedding's unit blocks and their shares of the squared norm: one block (the default).
        Two settings of ``part_weights`` with the same blocks embed alike."""
        return [(self.dim, 1.0)]

    def reweighted(
        self, weights: dict[str, float]
    ) -> tuple[GlobalEmbedder, Callable[[np.ndarray], np.ndarray]]:
        """A copy with other ``part_weights``, and the map from this embedder's (N, D) vectors
        (references or fused queries) to the copy's."""
        raise NotImplementedError(f"the {self.backend_id} embedder has no part weights to change")

    def fuse_views(self, view_embeddings: np.ndarray) -> np.ndarray:
        """Combine the (S, D) embeddings of one query's views into one (D,) unit vector."""
        fused = view_embeddings.mean(axis=0)
        return (fused / max(float(np.linalg.norm(fused)), 1e-12)).astype(np.float32)

    @classmethod
    @abstractmethod
    def from_config(cls, config: dict[str, Any]) -> GlobalEmbedder:
        """Build an unfitted embedder from settings (what ``config()`` returns, or a subset of it)."""

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """JSON-serialisable settings recorded in the bundle manifest (checkpoint checksums included)."""

    @abstractmethod
    def save(self, directory: Path) -> list[str]:
        """Write the learned parts into ``directory``; returns the file names written."""

    @classmethod
    @abstractmethod
    def load(cls, directory: Path, config: dict[str, Any]) -> GlobalEmbedder:
        """Rebuild the embedder from a bundle directory and its recorded config."""


@dataclass
class ReferenceData:
    """What the scorer gets for one catalog reference.

    ``arrays`` holds what ``GeometricScorer.precompute_reference`` stored at index
    time; ``load_image`` fetches the reference pixels from the bundle when a
    backend needs them.
    """

    reference_id: int
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    load_image: Callable[[], np.ndarray] | None = None


class GeometricScorer(ABC):
    """Stage two: a match score in [0, 1] for each query/reference pair."""

    backend_id: ClassVar[str]
    gains_from_batches: ClassVar[bool] = False  # the re-ranker serves more calls/s with micro-batching

    @classmethod
    @abstractmethod
    def option_names(cls) -> frozenset[str]:
        """The options a user may give (``--scorer-option KEY=VALUE``); see ``from_options``."""

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> GeometricScorer:
        """``from_config`` on user options, after refusing any unknown key."""
        return cls.from_config(check_options(cls.backend_id, cls.option_names(), options))

    @abstractmethod
    def precompute_reference(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Per-reference data the indexer stores so a query pays only for itself ({} if none)."""

    @abstractmethod
    def prepare_query(self, image: np.ndarray) -> Any:
        """Work done once per query view (keypoints, preprocessing), reused for all K pairs."""

    @property
    def feature_layout(self) -> FeatureLayout | None:
        """The local features ``prepare_features`` takes; None (the default): the scorer takes none."""
        return None

    def accepts_features(self, features: Any) -> bool:
        """Whether ``prepare_features`` can stand in for ``prepare_query`` on these local features
        (an embedder's ``embed_with_features``): they have the scorer's ``feature_layout``."""
        layout = self.feature_layout
        return layout is not None and isinstance(features, LocalFeatures) and features.layout == layout

    def prepare_features(self, features: LocalFeatures) -> Any:
        """``prepare_query``'s result from accepted local features, without the view's pixels."""
        raise NotImplementedError(f"the {self.backend_id} scorer takes no local features")

    @abstractmethod
    def score(self, query: Any, references: Sequence[ReferenceData]) -> np.ndarray:
        """Score one prepared query view against K references: (K,) float32 in [0, 1]."""

    def item_outline(
        self, query: Any, reference: ReferenceData, view_size: tuple[int, int]
    ) -> np.ndarray | None:
        """Where the reference's item lies in the query view of ``view_size`` (H, W): an (N, 2)
        polygon in that view's px, or None where the pair is no confident match or the scorer
        cannot say (the default)."""
        return None

    @classmethod
    @abstractmethod
    def from_config(cls, config: dict[str, Any]) -> GeometricScorer:
        """Build a scorer from settings (what ``config()`` returns, or a subset of it)."""

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """JSON-serialisable settings recorded in the bundle manifest."""
