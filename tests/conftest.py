"""Shared fixtures. Real-data tests read ../shared/data/real (or $CALIBBEV_REAL_DATA) and skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
RIGS = REPO / "rigs"
REAL_DATA = Path(os.environ.get("CALIBBEV_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real data not found at {REAL_DATA} (set CALIBBEV_REAL_DATA to its folder)")
    return REAL_DATA


@pytest.fixture(scope="session")
def rigs_dir() -> Path:
    return RIGS
