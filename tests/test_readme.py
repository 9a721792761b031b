"""The README documents what the code defines: every config key, every message field, the CLI."""

import dataclasses
import re
from pathlib import Path

from common.wire import messages
from common.wire.config import SCHEMA, SEGMENT_KEYS, reference_table, table_keys
from services.cli import COMMANDS
from services.tools.launcher import DEFAULTS, ENTRY_KEYS

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_quick_start_has_the_two_commands_and_ci_runs_the_test_one():
    assert "make demo" in README and "make test" in README
    ci = (ROOT / ".ci" / "run").read_text()
    assert "README" in ci and re.search(r"^make test$", ci, re.M)


def test_config_reference_is_generated_from_the_schema():
    """Regenerate the table with ``python -m common.wire.config`` when the schema changes."""
    assert reference_table() in README


def test_every_config_key_is_in_the_reference_table():
    for name, table in SCHEMA.items():
        for f, _typ in table_keys(table):
            assert f"| `[{name}]` | `{f.name}` |" in README, f"[{name}] {f.name} missing from the README"
    for key in SEGMENT_KEYS:
        assert f"| `[segments.<k>]` | `{key}` |" in README, f"[segments.<k>] {key} missing"


def test_every_message_type_and_field_is_in_the_message_table():
    header = {"v", "seq", "t", "stamp_ns"}
    for name, cls in messages.MESSAGE_TYPES.items():
        row = next((line for line in README.splitlines() if line.startswith(f"| `{name} v{messages.SCHEMA_VERSION}`")), None)
        assert row is not None, f"{name} has no row in the README's message table"
        for f in dataclasses.fields(cls):
            if f.name not in header:
                assert f"`{f.name}" in row, f"{name}.{f.name} is not documented"


def test_every_enum_and_its_values_are_in_the_enum_table():
    for enum in (messages.State, messages.SetpointSource, messages.PlanMode, messages.ClockMode):
        row = next((line for line in README.splitlines() if line.startswith(f"| `{enum.__name__}` |")), None)
        assert row is not None, f"{enum.__name__} has no row in the README's enum table"
        values = row.split("|")[3]
        assert re.findall(r"`([a-z-]+)`", values) == [m.value for m in enum], f"{enum.__name__}: {values}"


def test_every_command_and_launch_key_is_documented():
    for name in COMMANDS:
        assert f"`clarkeflow {name}" in README, f"clarkeflow {name} missing from the README"
    for key in ENTRY_KEYS | set(DEFAULTS):
        assert f"| `{key}` |" in README, f"launch descriptor key {key} missing"
