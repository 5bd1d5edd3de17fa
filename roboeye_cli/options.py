"""``KEY=VALUE`` options of the backends."""

from __future__ import annotations

import json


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
