"""Fixtures for the multi-process tests (see ``harness.py`` for what they start and check)."""

from pathlib import Path

import pytest

from tests.integration.harness import endpoint, host, keys, recorder, services, session  # noqa: F401

HERE = Path(__file__).resolve().parent


@pytest.fixture
def figure(record_property):
    """``figure(name, **values)``: record a figure this test measured (the README's measured numbers).

    Recorded as a property of the test (also in ``--junitxml``) and listed at the end of the run by
    :func:`pytest_terminal_summary`, whatever the test order and without ``-s``.
    """
    def record(name: str, **values) -> None:
        record_property("figure", {name: values})
    return record


def pytest_terminal_summary(terminalreporter):
    """List the figures the passed tests recorded with the ``figure`` fixture."""
    figures = [value for report in terminalreporter.stats.get("passed", [])
               for name, value in report.user_properties if name == "figure"]
    if figures:
        terminalreporter.write_sep("-", "figures")
        for fig in figures:
            for name, values in fig.items():
                terminalreporter.write_line(f"FIGURE {name}: {values}")


def pytest_collection_modifyitems(config, items):
    """Every test in this folder starts real processes: mark it ``integration``."""
    for item in items:
        if HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.integration)
