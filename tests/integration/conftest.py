"""Fixtures for the multi-process tests (see ``harness.py`` for what they start and check)."""

from pathlib import Path

import pytest

from tests.integration.harness import endpoint, keys, recorder, services, session  # noqa: F401

HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    """Every test in this folder starts real processes: mark it ``integration``."""
    for item in items:
        if HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.integration)
