"""Deploy checks: run by `make test-deploy` (which installs promtool, kubectl, kubernetes-validate, PyYAML).

They are skipped in a plain `make test` unless ROBOEYE_DEPLOY_TESTS=1. Under CI=true a missing tool
fails the run instead of skipping it.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from deploy_helpers import DEPLOY
from manifests_helpers import OVERLAYS, render

HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("ROBOEYE_DEPLOY_TESTS") == "1":
        return
    skip = pytest.mark.skip(reason="deploy checks: run `make test-deploy` (or set ROBOEYE_DEPLOY_TESTS=1)")
    for item in items:
        if HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(skip)


@pytest.fixture(scope="package", params=OVERLAYS)
def rendered(request) -> tuple[str, list[dict]]:
    """(overlay name, its rendered documents): rendered once per overlay for all the manifest checks."""
    return request.param, render(DEPLOY / "k8s" / "overlays" / request.param)
