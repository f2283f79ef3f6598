"""External programs some tests drive (node for our JavaScript, chromium for the dashboard)."""

from __future__ import annotations

import os
import shutil

import pytest


def require_tool(name: str, purpose: str) -> str:
    """The path of program ``name``. Missing: a failure under CI (``.ci/run`` installs it), else
    a skip naming what goes untested."""
    path = shutil.which(name)
    if path is None:
        if os.environ.get("CI"):
            pytest.fail(f"{name} is required under CI to test {purpose} (.ci/run installs it)")
        pytest.skip(f"{name} not installed: {purpose} not tested")
    return path
