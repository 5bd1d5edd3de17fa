"""Helpers of the deploy checks: where deploy/ is, and tools that skip (or fail under CI) when missing."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"


def require_tool(*names: str) -> str:
    """The first of ``names`` on PATH; skip without it, or fail under CI (`make test-deploy` installs it)."""
    for name in names:
        found = shutil.which(name)
        if found:
            return found
    message = f"{' or '.join(names)} not found on PATH (`make test-deploy` installs it)"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


def require_module(name: str):
    try:
        return __import__(name)
    except ImportError:
        message = f"python module {name} missing (`make test-deploy` installs it into .venv)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
