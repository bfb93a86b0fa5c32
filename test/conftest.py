"""Shared test fixtures: the gate of every test that starts the real backend_node."""
from __future__ import annotations

import pytest

from robust_backend.tools import live_run


@pytest.fixture
def backend_node() -> str:
    """The installed backend_node executable; the test is skipped (with the install command)
    when rclpy or the executable is missing."""
    pytest.importorskip("rclpy")
    exe = live_run.executable("backend_node")
    if exe is None:
        pytest.skip("backend_node not installed (pip install -e . --no-deps)")
    return exe
