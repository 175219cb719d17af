"""Shared fixtures: the optional real data in ../shared/data and small deterministic inputs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_root() -> Path:
    """``$CRFSTEREO_SHARED_DATA`` or ``<repo>/../shared/data``."""
    return Path(os.environ.get("CRFSTEREO_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real stereo pairs of ../shared/data; skips the test, saying why, when absent."""
    root = shared_data_root()
    if not (root / "DATA.md").is_file():
        pytest.skip(
            f"real data not found at {root} (set CRFSTEREO_SHARED_DATA to the folder holding "
            "DATA.md to run this test)"
        )
    return root
