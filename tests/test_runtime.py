"""Tests for the wire keys and the runtime without a Zenoh session: contract keys, key kinds, Zenoh config."""

import argparse
import json
import threading

import pytest

from common.wire import messages as msg
from common.runtime.cli import add_bus_arguments, bus_settings_from_args
from common.runtime.session import zenoh_config
from common.wire.config import BusSettings, DEFAULT_ENDPOINT
from common.wire.keys import Keys, key_kind, message_type, service_id

#: ARCHITECTURE.md "Keys (contract)": key template -> message type (k = 2, robot = arm).
CONTRACT_KEYS = {
    "clarke/arm/clock": "Tick",
    "clarke/arm/plan": "Plan",
    "clarke/arm/seg/2/goal": "Clarke",
    "clarke/arm/seg/2/setpoint": "Setpoint",
    "clarke/arm/seg/2/external/setpoint": "Setpoint",
    "clarke/arm/seg/2/source": "Source",
    "clarke/arm/seg/2/measured": "Clarke",
    "clarke/arm/seg/2/command": "Clarke",
    "clarke/arm/seg/2/joints/command": "Joints",
    "clarke/arm/seg/2/joints/measured": "Joints",
    "clarke/arm/seg/2/joints/external": "Joints",
    "clarke/arm/@status/controller/2": "Status",
    "clarke/arm/@errors/controller/2": "Error",
    "clarke/arm/@status/sim": "Status",
    "clarke/arm/@errors/sim": "Error",
}


def test_keys_builders_match_the_contract():
    k = Keys("arm")
    built = {
        k.clock: "Tick", k.plan: "Plan", k.goal(2): "Clarke", k.setpoint(2): "Setpoint",
        k.external_setpoint(2): "Setpoint", k.source(2): "Source", k.measured(2): "Clarke",
        k.command(2): "Clarke", k.joints_command(2): "Joints", k.joints_measured(2): "Joints",
        k.joints_external(2): "Joints", k.status("controller", 2): "Status",
        k.errors("controller", 2): "Error", k.status("sim"): "Status", k.errors("sim"): "Error",
    }
    assert built == CONTRACT_KEYS
    assert k.alive("controller", 2) == "clarke/arm/@alive/controller/2"
    assert k.alive("sim") == "clarke/arm/@alive/sim"
    assert k.alive() == "clarke/arm/@alive/**"
    assert k.root == "clarke/arm"


def test_default_robot_is_demo():
    assert Keys().clock == "clarke/demo/clock"
    assert BusSettings().robot == "demo"


def test_wildcard_segment_builders():
    k = Keys()
    assert k.joints_command("*") == "clarke/demo/seg/*/joints/command"
    assert k.goal("*") == "clarke/demo/seg/*/goal"


@pytest.mark.parametrize("key,type_name", sorted(CONTRACT_KEYS.items()))
def test_key_kind_and_message_type_of_every_contract_key(key, type_name):
    kind, seg = key_kind(key)
    assert message_type(kind) is msg.MESSAGE_TYPES[type_name]
    expected_seg = 2 if key.endswith("/2") or "/seg/2/" in key else None
    assert seg == expected_seg


def test_key_kind_examples():
    assert key_kind("clarke/demo/seg/2/joints/command") == ("joints/command", 2)
    assert key_kind("clarke/demo/seg/0/external/setpoint") == ("external/setpoint", 0)
    assert key_kind("clarke/demo/clock") == ("clock", None)
    assert key_kind("clarke/demo/@status/controller/1") == ("@status", 1)
    assert key_kind("clarke/demo/@errors/trajectory") == ("@errors", None)
    assert key_kind("clarke/demo/@alive/encoder/3") == ("@alive", 3)
    assert key_kind("clarke/demo/seg/x/goal") == ("goal", None)
    assert message_type("@alive") is None
    assert message_type("no/such/kind") is None


def test_segment_of_and_service_id():
    assert Keys.segment_of("clarke/demo/seg/3/measured") == 3
    assert Keys.segment_of("clarke/demo/seg/x/measured") is None
    assert Keys.segment_of("clarke/demo/clock") is None
    assert service_id("controller", 2) == "controller/2"
    assert service_id("sim", None) == "sim"


# ---------------------------------------------------------------- inbox

# ---------------------------------------------------------------- zenoh config

def parse(argv):
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    return p.parse_args(argv)


def test_zenoh_config_defaults_multicast_off_and_endpoints():
    conf = zenoh_config(BusSettings())
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("connect/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"], \
        "peers listen on an ephemeral loopback port only"


def test_zenoh_config_client_and_router():
    conf = zenoh_config(BusSettings(mode="client", connect=("tcp/127.0.0.1:17000",)))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17000"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    conf = zenoh_config(BusSettings(mode="router", connect=(), listen=("tcp/127.0.0.1:17001",)))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17001"]


def test_cli_flags_override_the_toml_defaults():
    toml = BusSettings(mode="peer", connect=("tcp/10.0.0.1:7447",), robot="demo")
    s = bus_settings_from_args(parse(["--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2",
                                      "--robot", "arm", "--mode", "client"]), toml)
    assert s.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2") and s.robot == "arm" and s.mode == "client"
    assert s.explicit == {"connect", "mode"}
    s = bus_settings_from_args(parse([]), toml)
    assert s.connect == ("tcp/10.0.0.1:7447",) and s.robot == "demo" and s.explicit == frozenset()


def test_zenoh_config_env_and_file_precedence(tmp_path, monkeypatch):
    """CLI flags > the Zenoh config file ($ZENOH_CONFIG) > the TOML; multicast stays off."""
    f = tmp_path / "zenoh.json5"
    f.write_text('{ // a user file\n mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17002"] } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(f))
    toml = BusSettings(mode="peer", connect=("tcp/127.0.0.1:7447",))
    s = bus_settings_from_args(parse([]), toml)
    assert s.config_file == str(f)
    conf = zenoh_config(s)
    assert json.loads(conf.get_json("mode")) == "client", "the file wins over the TOML"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17002"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    s = bus_settings_from_args(parse(["--connect", "tcp/127.0.0.1:17003", "--mode", "peer"]), toml)
    conf = zenoh_config(s)
    assert json.loads(conf.get_json("mode")) == "peer", "a flag wins over the file"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17003"]


def test_zenoh_config_file_fills_only_what_it_sets(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ scouting: { gossip: { enabled: true } } }')
    conf = zenoh_config(BusSettings(mode="client", connect=("tcp/127.0.0.1:17004",), config_file=str(f)))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17004"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_zenoh_config_file_may_turn_multicast_on(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ scouting: { multicast: { enabled: true } } }')
    conf = zenoh_config(BusSettings(config_file=str(f)))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True
