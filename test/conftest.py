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


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "long: takes half a minute or more; collected first (see below)")


def pytest_collection_modifyitems(config, items) -> None:
    """Long tests first: `make test` runs on two workers (pytest-xdist, work stealing), and a long
    test started last would run alone while the other worker idles."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)
