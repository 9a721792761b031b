"""Fixtures for the multi-process tests (see ``harness.py`` for what they start and check)."""

from tests.integration.harness import endpoint, keys, recorder, services, session  # noqa: F401
