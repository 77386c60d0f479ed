"""Shared fixtures: the built-in town, CARLA's maps from ../shared/maps when present, a seeded rng."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support import shared_map


@pytest.fixture(scope="session")
def town():
    from lmmcodrive.maps import load_map

    return load_map()


@pytest.fixture(scope="session")
def town10hd():
    from lmmcodrive.maps import load_map

    return load_map(shared_map("Town10HD"))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
