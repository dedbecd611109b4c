"""Shared fixtures: the real data beside the checkout (../shared/data, or $HYBRIDLOC_SHARED)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HYBRIDLOC_SHARED", ROOT.parent / "shared" / "data"))


def shared(*parts: str) -> Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data not found: {p}")
    return p


@pytest.fixture
def floor_dir() -> Path:
    return shared("floor_cnn_estimates")


@pytest.fixture
def sevenscenes_dir() -> Path:
    return shared("7scenes_relocalizer_estimates")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
