"""Backend registry: the names a config or a bundle manifest uses for each stage implementation.

The deep backends (torch) and the OCR reader (rapidocr) are imported only when asked for, so that
clients and the weight-free default path start without loading them.
"""

from __future__ import annotations

from importlib import import_module

from roboeye.backends.base import GeometricScorer, GlobalEmbedder, ReferenceData
from roboeye.backends.rootsift_vlad import RootSiftVladEmbedder
from roboeye.backends.sift_ransac import SiftRansacScorer
from roboeye.backends.text_reader import TextReader

__all__ = [
    "GeometricScorer",
    "GlobalEmbedder",
    "ReferenceData",
    "RootSiftVladEmbedder",
    "SiftRansacScorer",
    "TextReader",
    "embedder_class",
    "reader_class",
    "scorer_class",
]

_EMBEDDERS = {
    "rootsift_vlad": "roboeye.backends.rootsift_vlad:RootSiftVladEmbedder",
    "beit3": "roboeye.backends.beit3_embedder:Beit3Embedder",
    "cnn": "roboeye.backends.cnn_embedder:CnnEmbedder",
    "cnn_vlad": "roboeye.backends.cnn_vlad:CnnVladEmbedder",
}
_SCORERS = {
    "sift_ransac": "roboeye.backends.sift_ransac:SiftRansacScorer",
    "teblid": "roboeye.backends.teblid_scorer:TeblidScorer",
    "vggt": "roboeye.backends.vggt_scorer:VGGTScorer",
    "xfeat": "roboeye.backends.xfeat_scorer:XFeatScorer",
}
_READERS = {
    "rapidocr": "roboeye.backends.text_reader:RapidOcrReader",
}


def _load(registry: dict[str, str], backend_id: str, stage: str) -> type:
    if backend_id not in registry:
        raise ValueError(f"unknown {stage} backend {backend_id!r}; known: {sorted(registry)}")
    module, name = registry[backend_id].split(":")
    cls = getattr(import_module(module), name)
    if cls.backend_id != backend_id:
        raise RuntimeError(f"{registry[backend_id]} calls itself {cls.backend_id!r}, not {backend_id!r}")
    return cls


def embedder_class(backend_id: str) -> type[GlobalEmbedder]:
    return _load(_EMBEDDERS, backend_id, "2D")


def scorer_class(backend_id: str) -> type[GeometricScorer]:
    return _load(_SCORERS, backend_id, "geometric")


def reader_class(backend_id: str) -> type[TextReader]:
    return _load(_READERS, backend_id, "text")
