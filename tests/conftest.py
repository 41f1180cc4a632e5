"""Suite-wide collection order: `make test` runs the suite on every core (pytest-xdist,
``--dist worksteal``), so a test of minutes that started last would keep one worker busy
while the others sit idle. Tests marked ``long`` are moved to the front of the run."""

from __future__ import annotations

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    long_first = sorted(items, key=lambda item: item.get_closest_marker("long") is None)
    items[:] = long_first
