"""One view's local features as any extractor hands them over: N keypoints and N descriptors of a width
and dtype the extractor declares in its ``FeatureLayout``.

Stage one may extract them anyway (the VLAD embedders do); a verifier whose ``feature_layout`` is the
same re-uses them instead of decoding and detecting the view again, in process or over the wire. The
wire layer packs and checks them by their layout alone, knowing no backend.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FeatureLayout:
    """What one extractor's features are; equal layouts, interchangeable features."""

    extractor: str  # names the extractor and its settings, e.g. "sift:{...}"
    descriptor_width: int  # D: values per descriptor
    descriptor_dtype: str  # numpy dtype of the descriptors' values, e.g. "u1"
    max_keypoints: int  # N is at most this


@dataclass(frozen=True)
class LocalFeatures:
    """One view's keypoints and descriptors, as the extractor ``layout`` names gave them."""

    layout: FeatureLayout
    points: np.ndarray  # (N, 2) float32, (x, y) in the extractor's frame
    descriptors: np.ndarray  # (N, D) of layout.descriptor_dtype
