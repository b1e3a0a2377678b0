"""Analytic rooms with exact multi-view boundaries, shared by the tests."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mlc.synth.layout import RoomViews, render_room_views

# Prefect's server would try to send telemetry out of a machine that cannot reach the internet.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

BOX = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 4.0], [0.0, 4.0]])
# Convex, not Manhattan: no two walls meet at a right angle.
PENTAGON = np.array([[0.0, 0.0], [4.5, -0.8], [6.0, 2.5], [3.0, 5.0], [-0.5, 3.2]])
L_SHAPE = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 3.0], [3.0, 3.0], [3.0, 6.0], [0.0, 6.0]])


def room(footprint: np.ndarray, n_views: int = 12, width: int = 1024, seed: int = 0) -> RoomViews:
    return render_room_views(footprint, n_views, width, np.random.default_rng(seed))


@pytest.fixture(scope="session")
def box_room() -> RoomViews:
    return room(BOX)


@pytest.fixture(scope="session")
def pentagon_room() -> RoomViews:
    return room(PENTAGON)


@pytest.fixture(scope="session")
def l_room() -> RoomViews:
    return room(L_SHAPE, n_views=16)
