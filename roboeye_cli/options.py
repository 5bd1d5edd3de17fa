"""The backends a build uses when none is named, and ``KEY=VALUE`` options of the backends."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from roboeye.backends import GeometricScorer, GlobalEmbedder

# Chosen by measurement (README, Backends): cnn_vlad's catalog-only Recall@1 is 0.10-0.23 above
# rootsift_vlad's on the grocery protocols for about 1.4x its stage-one time; sift_ransac holds its own
# against teblid and xfeat at a fraction of xfeat's cost.
DEFAULT_EMBEDDER = "cnn_vlad"
DEFAULT_SCORER = "sift_ransac"
# Reads the references' words at build where installed (README, Reading the label); calibration decides
# whether serving reads the queries'.
DEFAULT_TEXT_READER = "rapidocr"


def default_backends() -> tuple[GlobalEmbedder, GeometricScorer]:
    """The default embedder and scorer with their default settings (what a build names none gets)."""
    from roboeye.backends import embedder_class, scorer_class  # loads no backend until asked

    return embedder_class(DEFAULT_EMBEDDER).from_options({}), scorer_class(DEFAULT_SCORER).from_options({})


def parse_options(pairs: list[str]) -> dict:
    """KEY=VALUE pairs; a VALUE that parses as JSON (numbers, true, lists) is taken as such."""
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"option {pair!r} is not KEY=VALUE")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options
