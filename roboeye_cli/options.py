"""The backends a build uses when none is named, and ``KEY=VALUE`` options of the backends."""

from __future__ import annotations

import json

# Chosen by measurement (README, Backends): cnn_vlad's catalog-only Recall@1 is 0.10-0.23 above
# rootsift_vlad's on the grocery protocols for about 1.4x its stage-one time; sift_ransac holds its own
# against teblid and xfeat at a fraction of xfeat's cost.
DEFAULT_EMBEDDER = "cnn_vlad"
DEFAULT_SCORER = "sift_ransac"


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
