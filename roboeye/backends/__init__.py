"""Backend registry: the names a config or a bundle manifest uses for each stage implementation."""

from __future__ import annotations

from roboeye.backends.base import GeometricScorer, GlobalEmbedder, ReferenceData
from roboeye.backends.beit3_embedder import Beit3Embedder
from roboeye.backends.rootsift_vlad import RootSiftVladEmbedder
from roboeye.backends.sift_ransac import SiftRansacScorer
from roboeye.backends.vggt_scorer import VGGTScorer

__all__ = [
    "GeometricScorer",
    "GlobalEmbedder",
    "ReferenceData",
    "RootSiftVladEmbedder",
    "SiftRansacScorer",
    "embedder_class",
    "scorer_class",
]

_EMBEDDERS: dict[str, type[GlobalEmbedder]] = {
    cls.backend_id: cls for cls in (RootSiftVladEmbedder, Beit3Embedder)
}
_SCORERS: dict[str, type[GeometricScorer]] = {cls.backend_id: cls for cls in (SiftRansacScorer, VGGTScorer)}


def embedder_class(backend_id: str) -> type[GlobalEmbedder]:
    try:
        return _EMBEDDERS[backend_id]
    except KeyError:
        raise ValueError(f"unknown 2D backend {backend_id!r}; known: {sorted(_EMBEDDERS)}") from None


def scorer_class(backend_id: str) -> type[GeometricScorer]:
    try:
        return _SCORERS[backend_id]
    except KeyError:
        raise ValueError(f"unknown geometric backend {backend_id!r}; known: {sorted(_SCORERS)}") from None
