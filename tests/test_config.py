"""Tests for common.wire.config: deploy/demo.toml holds Table I; bad files fail with a clear ConfigError."""

import math
from pathlib import Path

import numpy as np
import pytest

from common.wire.config import (SCHEMA, ConfigError, ControllerConfig, PlannerConfig, RobotConfig,
                                default_config_path, load_config, parse_config, read_toml, table_keys)
from common.wire.messages import PlanMode

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "deploy" / "demo.toml"


def demo_raw() -> dict:
    return read_toml(DEMO)


def with_table(table: str, **values) -> dict:
    raw = demo_raw()
    raw.setdefault(table, {}).update(values)
    return raw


def test_default_config_path_is_demo_toml():
    assert default_config_path() == DEMO


def test_demo_toml_holds_table_one():
    """Paper section VII / Table I and the simulation setup of the issue."""
    c = load_config(DEMO)
    assert c.K == 4 and c.robot.name == "demo"
    for seg in c.segments:
        assert seg.n == 5
        assert seg.l == pytest.approx(0.07)
        np.testing.assert_allclose(seg.d, 0.01)
        np.testing.assert_allclose(seg.psi, 2 * math.pi * np.arange(5) / 5)
        assert seg.layout().is_symmetric
        assert seg.start == (0.0, 0.0)
    assert c.limits.v_max == 0.01 and c.limits.a_max == 0.01
    assert c.controller.kp == 10.0
    assert c.sim.dt == 0.01 and c.sim.tau == 0.2 and c.sim.noise == 1e-4
    assert c.trajectory.mode is PlanMode.PAPER
    assert c.planner.phi_max == pytest.approx(2 * math.pi / 3)
    assert c.planner.theta_max == pytest.approx(math.pi)
    assert c.planner.moves == 1
    assert c.zenoh.connect == ("tcp/127.0.0.1:7447",)
    bus = c.bus()
    assert bus.connect == ("tcp/127.0.0.1:7447",) and bus.robot == "demo"


def test_empty_file_gives_the_schema_defaults():
    """Also validates every default: parse_config checks a default like a value from the file."""
    c = parse_config({})
    for name, table in SCHEMA.items():
        assert isinstance(getattr(c, name), table)
        for f, _typ in table_keys(table):
            assert getattr(getattr(c, name), f.name) == f.default, (name, f.name)
    assert c.K == RobotConfig().segments


def test_tables_are_typed_frozen_dataclasses():
    c = load_config(DEMO)
    assert isinstance(c.controller, ControllerConfig) and type(c.controller.kp) is float
    assert type(c.planner.seed) is int and type(c.planner.uniform_area) is bool
    assert [typ for _f, typ in table_keys(PlannerConfig)] == [float, float, int, int, float, bool]
    with pytest.raises(AttributeError):
        c.controller.kp = 1.0
    with pytest.raises(AttributeError):
        c.controller.kpp  # noqa: B018 - a typo is an error, not None


def test_every_key_is_documented():
    for name, table in SCHEMA.items():
        for f, _typ in table_keys(table):
            assert f.metadata["doc"] and isinstance(f.metadata["doc"], str), (name, f.name)


def test_unknown_table():
    with pytest.raises(ConfigError, match=r"unknown table\(s\) \['simulation'\]"):
        parse_config({**demo_raw(), "simulation": {"dt": 0.01}}, "x.toml")


def test_unknown_key():
    with pytest.raises(ConfigError, match=r"x.toml: \[sim\] unknown key\(s\) \['dtt'\]; known: "):
        parse_config(with_table("sim", dtt=0.01), "x.toml")


def test_table_that_is_not_a_table():
    raw = demo_raw()
    raw["sim"] = 3
    with pytest.raises(ConfigError, match=r"\[sim\] must be a table"):
        parse_config(raw)


@pytest.mark.parametrize("table,key,value,expected", [
    ("sim", "dt", "0.01", "expected float, got str"),
    ("sim", "dt", True, "expected float, got bool"),
    ("robot", "segments", 4.0, "expected int, got float"),
    ("robot", "n", "5", "expected int, got str"),
    ("robot", "name", 3, "expected str, got int"),
    ("zenoh", "connect", "tcp/127.0.0.1:7447", "expected a list of str, got str"),
    ("planner", "uniform_area", 1, "expected bool, got int"),
    ("planner", "seed", 1.5, "expected int, got float"),
])
def test_wrong_type(table, key, value, expected):
    with pytest.raises(ConfigError) as e:
        parse_config(with_table(table, **{key: value}), "x.toml")
    text = str(e.value)
    assert f"[{table}] {key}" in text and expected in text and "x.toml" in text


@pytest.mark.parametrize("table,key,value,bound", [
    ("sim", "dt", 0.0, "> 0"), ("sim", "dt", -0.01, "> 0"), ("sim", "tau", 0.0, "> 0"),
    ("sim", "noise", -1e-4, ">= 0"), ("sim", "seed", -1, ">= 0"), ("robot", "segments", 0, "> 0"),
    ("robot", "n", 2, ">= 3 (joints of a segment)"), ("robot", "d", 0.0, "> 0"), ("robot", "l", -0.07, "> 0"),
    ("limits", "v_max", 0.0, "> 0"), ("limits", "a_max", -1.0, "> 0"), ("controller", "kp", -10.0, ">= 0"),
    ("trajectory", "mode", "fast", "one of ['paper', 'exact']"),
    ("zenoh", "mode", "broker", "one of ['peer', 'client', 'router']"),
    ("zenoh", "heartbeat_timeout_s", 0.2, ">= 0.4"),
    ("planner", "phi_max", 0.0, "> 0"), ("planner", "moves", -1, ">= 0"),
])
def test_impossible_value_names_file_table_key_value_and_bound(table, key, value, bound):
    with pytest.raises(ConfigError) as e:
        parse_config(with_table(table, **{key: value}), "x.toml")
    assert str(e.value) == f"x.toml: [{table}] {key}: impossible value {value!r} (must be {bound})"


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_value(value):
    with pytest.raises(ConfigError, match=r"\[sim\] tau: must be finite"):
        parse_config(with_table("sim", tau=value))


def test_endpoints_must_look_like_endpoints():
    with pytest.raises(ConfigError, match=r"\[zenoh\] connect\[1\]: impossible value '127.0.0.1:7447' "
                                          r"\(must be an endpoint like 'tcp/127.0.0.1:7447'\)"):
        parse_config(with_table("zenoh", connect=["tcp/127.0.0.1:7447", "127.0.0.1:7447"]))
    with pytest.raises(ConfigError, match=r"\[zenoh\] router_listen\[0\]: expected str, got int 7447"):
        parse_config(with_table("zenoh", router_listen=[7447]))


def test_per_segment_override_with_arbitrary_psi_and_d():
    raw = demo_raw()
    raw["segments"] = {
        "1": {"psi": [0.1, 1.9, 3.0, 4.4], "d": [0.010, 0.012, 0.009, 0.011], "l": 0.05},
        "3": {"n": 3, "d": 0.008, "start": [1e-3, -2e-3]},
    }
    c = parse_config(raw)
    s0, s1, s2, s3 = c.segments
    assert s0.n == 5 and s2.n == 5 and s0.layout().is_symmetric
    assert s1.psi == (0.1, 1.9, 3.0, 4.4) and s1.d == (0.010, 0.012, 0.009, 0.011) and s1.l == 0.05
    assert not s1.layout().is_symmetric
    assert s1.layout().d_ref == pytest.approx(np.mean(s1.d))
    assert s3.n == 3 and s3.d == (0.008,) * 3 and s3.start == (1e-3, -2e-3)
    assert s3.l == pytest.approx(0.07)
    layouts = c.layouts()
    assert [lay.n for lay in layouts] == [5, 4, 5, 3]


def test_psi_offset_applies_to_default_layouts():
    c = parse_config(with_table("robot", psi_offset=0.5))
    np.testing.assert_allclose(c.segments[2].psi, 0.5 + 2 * math.pi * np.arange(5) / 5)


@pytest.mark.parametrize("index", ["4", "7", "-1", "one", "1.0"])
def test_bad_segment_index(index):
    raw = demo_raw()
    raw["segments"] = {index: {"n": 4}}
    with pytest.raises(ConfigError, match=rf"\[segments.{index}\] is not a segment index in 0..3"):
        parse_config(raw)


@pytest.mark.parametrize("seg,expected", [
    ({"psi": [0.0, 1.0]}, "at least 3"),
    ({"psi": [0.0, 1.0, 2.0], "n": 4}, "n = 4 disagrees with 3 psi values"),
    ({"psi": [0.0, 2.0, 4.0], "d": [0.01, 0.01]}, "d: expected 3 values, got 2"),
    ({"d": -0.01}, "every distance must be > 0"),
    ({"d": [0.01, 0.01, 0.0, 0.01, 0.01]}, "every distance must be > 0"),
    ({"psi": [0.0, math.pi, 0.0]}, "invalid joint layout: layout is rank-deficient"),
    ({"psi": "0 1 2"}, "psi: expected a list of float, got str '0 1 2'"),
    ({"psi": [0.0, "1", 2.0]}, r"psi\[1\]: expected float"),
    ({"start": [0.0]}, "start: expected 2 values, got 1"),
    ({"n": 2}, r"n: impossible value 2 \(must be >= 3"),
    ({"l": 0.0}, r"l: impossible value 0.0 \(must be > 0\)"),
    ({"tendons": 5}, r"unknown key\(s\) \['tendons'\]"),
])
def test_bad_segment_table(seg, expected):
    raw = demo_raw()
    raw["segments"] = {"2": seg}
    with pytest.raises(ConfigError, match=expected) as e:
        parse_config(raw, "x.toml")
    assert "x.toml: [segments.2]" in str(e.value)


def test_segments_must_be_tables():
    raw = demo_raw()
    raw["segments"] = [{"n": 4}]
    with pytest.raises(ConfigError, match=r"\[segments\] must be a table"):
        parse_config(raw)
    raw["segments"] = {"0": 5}
    with pytest.raises(ConfigError, match=r"\[segments.0\] must be a table"):
        parse_config(raw)


def test_load_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\ndt = 0.01\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_with_values_revalidates():
    c = load_config(DEMO)
    c2 = c.with_values(robot={"name": "other"}, sim={"seed": 3})
    assert c2.robot.name == "other" and c2.sim.seed == 3 and c.sim.seed == 7
    with pytest.raises(ConfigError):
        c.with_values(sim={"dt": -1.0})


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)
