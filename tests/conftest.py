"""Shared fixtures. Tests that need ../shared skip with a reason when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("VFE_SHARED", REPO.parent / "shared"))
MODELNET_DEV = SHARED / "data" / "modelnet10-dev"


@pytest.fixture(scope="session")
def modelnet_root() -> Path:
    if not (MODELNET_DEV / "MANIFEST.tsv").is_file():
        pytest.skip(f"ModelNet10 dev data not found at {MODELNET_DEV} (set VFE_SHARED to the shared folder)")
    return MODELNET_DEV
