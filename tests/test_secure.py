"""Secure mode without a router: the permission table, the keystore, the checks and their errors."""

from __future__ import annotations

import datetime as dt
import json
import re
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from common.runtime.session import secure_settings, zenoh_config
from common.runtime.tls import (CA_FILE, CA_KEY_FILE, ROUTER_CONFIG_FILE, SecureConfigError, check_identity,
                                check_keystore, identity_files, secure_endpoint)
from common.wire.config import BusSettings, load_config
from common.wire.keys import Keys
from common.wire.permissions import (KEY_RULES, ROUTER_IDENTITY, access_control, default_identity, grant,
                                     identities, identity_names, permissions_table)
from services.tools.launcher import ProcessSpec, secure_args
from services.tools.secure import init, issue, renew, write_certificate, write_private

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config(ROOT / "deploy" / "demo.toml")
KEYS = Keys("demo")


@pytest.fixture(scope="module")
def keystore(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("ks") / "keys"
    init(d, CONFIG, ["localhost", "127.0.0.1"])
    return d


def _by_name(K: int = 4):
    return {i.name: i for i in identities(K)}


# ---------------------------------------------------------------- the permission table

def test_identities_cover_every_service_instance_and_are_unique():
    names = identity_names(3)
    assert len(names) == len(set(names))
    for k in range(3):
        assert {f"controller-{k}", f"encoder-{k}", f"external-{k}"} <= set(names)
    assert {"sim", "trajectory", "planner", "logger", "launcher", "operator", "observer"} <= set(names)
    assert ROUTER_IDENTITY not in names


def test_each_identity_publishes_only_the_keys_it_owns():
    ids = _by_name()
    g = grant(ids["controller-1"], KEYS)
    assert set(g.publish) == {"clarke/demo/seg/1/joints/command", "clarke/demo/seg/1/command",
                              "clarke/demo/@status/controller/1", "clarke/demo/@errors/controller/1"}
    assert g.token == ("clarke/demo/@alive/controller/1",)
    assert set(grant(ids["sim"], KEYS).publish) == {"clarke/demo/clock", "clarke/demo/seg/*/joints/measured",
                                                    "clarke/demo/@status/sim", "clarke/demo/@errors/sim"}
    assert set(grant(ids["encoder-2"], KEYS).publish) >= {"clarke/demo/seg/2/measured"}
    assert set(grant(ids["external-0"], KEYS).publish) >= {"clarke/demo/seg/0/external/setpoint"}
    assert set(grant(ids["operator"], KEYS).publish) == {"clarke/demo/seg/*/source", "clarke/demo/seg/*/joints/external",
                                                         "clarke/demo/seg/*/goal"}
    observer = grant(ids["observer"], KEYS)
    assert observer.publish == () and observer.token == () and observer.answer == ()
    launcher = grant(ids["launcher"], KEYS)
    assert set(launcher.token) == {"clarke/demo/@alive/launcher", "clarke/demo/@alive/demo"}


def test_only_controller_k_may_write_segment_k_joint_commands():
    writers = {}
    for ident in identities(4):
        for key in grant(ident, KEYS).publish:
            if key.endswith("/joints/command"):
                writers.setdefault(key, []).append(ident.name)
    assert writers == {f"clarke/demo/seg/{k}/joints/command": [f"controller-{k}"] for k in range(4)}


def test_subscriptions_the_services_declare_are_granted():
    """Each service's subscriptions (services/*.py) are included in a rule of its identity."""
    ids = _by_name()
    wanted = {
        "sim": ["clarke/demo/seg/*/joints/command", "clarke/demo/@status/controller/*"],
        "controller-2": ["clarke/demo/clock", "clarke/demo/seg/2/measured", "clarke/demo/seg/2/setpoint",
                         "clarke/demo/seg/2/external/setpoint", "clarke/demo/seg/2/source"],
        "encoder-3": ["clarke/demo/seg/3/joints/measured", "clarke/demo/clock"],
        "external-1": ["clarke/demo/seg/1/joints/external", "clarke/demo/clock"],
        "trajectory": ["clarke/demo/plan", "clarke/demo/seg/*/goal", "clarke/demo/clock"],
        "planner": ["clarke/demo/seg/*/goal", "clarke/demo/plan", "clarke/demo/clock"],
        "logger": ["clarke/demo/**", "clarke/demo/@status/**", "clarke/demo/@errors/**"],
    }
    for name, exprs in wanted.items():
        rules = [zenoh.KeyExpr(r) for r in grant(ids[name], KEYS).subscribe]
        for e in exprs:
            assert any(r.includes(zenoh.KeyExpr(e)) for r in rules), (name, e)
    # nobody else reads the joint commands or the clock it has no use for
    assert not any(zenoh.KeyExpr(r).includes(zenoh.KeyExpr("clarke/demo/seg/0/joints/command"))
                   for r in grant(ids["controller-1"], KEYS).subscribe)


def test_access_control_is_default_deny_with_one_policy_per_certificate():
    acl = access_control(2, "demo")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert set(subjects) == set(identity_names(2)) | {ROUTER_IDENTITY}
    assert all(s["cert_common_names"] == [s["id"]] for s in subjects.values())
    rule_ids = {r["id"] for r in acl["rules"]}
    assert len(rule_ids) == len(acl["rules"])
    for p in acl["policies"]:
        assert p["subjects"] == [p["id"]] and set(p["rules"]) <= rule_ids
    for r in acl["rules"]:
        assert r["permission"] == "allow" and r["flows"] in (["ingress"], ["egress"]) and r["key_exprs"]
        for e in r["key_exprs"]:
            assert str(zenoh.KeyExpr(e)) == e  # valid and canonical
    observer_puts = [e for r in acl["rules"] if r["id"].startswith("observer:") and "put" in r["messages"]
                     and r["flows"] == ["ingress"] for e in r["key_exprs"]]
    assert observer_puts == []


def test_admin_space_has_rules_of_its_own():
    """``**`` does not match ``@``-chunks (middleware.md section 6): @alive/@status/@errors are explicit."""
    acl = access_control(1, "demo")
    exprs = {e for r in acl["rules"] for e in r["key_exprs"]}
    assert {"clarke/demo/@alive/**", "clarke/demo/@status/**", "clarke/demo/@errors/**"} <= exprs
    assert not zenoh.KeyExpr("clarke/demo/**").includes(zenoh.KeyExpr("clarke/demo/@alive/sim"))


def test_default_identity_of_each_command():
    assert default_identity("controller", 2) == "controller-2"
    assert default_identity("encoder", 1) == "encoder-1"
    assert default_identity("encoder", 1, external=True) == "external-1"
    assert default_identity("sim") == "sim" and default_identity("logger") == "logger"
    assert default_identity("up") == default_identity("demo") == "launcher"
    assert default_identity("inject") == "operator"
    spec = ProcessSpec("encoder", 3, args=("--external",))
    assert secure_args(spec, "/ks") == ("--secure", "/ks", "--identity", "external-3")


def test_readme_secure_section_is_the_generated_table():
    readme = (ROOT / "README.md").read_text()
    assert permissions_table() in readme
    for rule in KEY_RULES:
        assert f"`{rule.leaf.replace('{k}', '<k>')}`" in readme


# ---------------------------------------------------------------- the keystore

def test_init_writes_every_certificate_with_private_keys_0600(keystore):
    for name in ["ca", ROUTER_IDENTITY] + identity_names(CONFIG.K):
        pem = keystore / f"{name}.pem"
        key = keystore / f"{name}.key"
        assert pem.is_file() and key.is_file(), name
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, name
    for name in identity_names(CONFIG.K) + [ROUTER_IDENTITY]:
        check_identity(keystore, name)
    assert len(re.findall(r"^\| `controller-\d+` \|", (keystore / "permissions.md").read_text(), re.M)) == CONFIG.K


def test_router_certificate_names_every_host(keystore):
    cert = x509.load_pem_x509_certificate((keystore / "router.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    ca = x509.load_pem_x509_certificate((keystore / CA_FILE).read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca


def test_router_config_is_complete_and_zenoh_accepts_it(keystore):
    text = (keystore / ROUTER_CONFIG_FILE).read_text()
    conf = json.loads(re.sub(r"^//.*$", "", text, flags=re.M))
    assert conf["mode"] == "router" and conf["listen"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
    assert conf["scouting"]["multicast"]["enabled"] is False and conf["scouting"]["gossip"]["enabled"] is False
    assert conf["access_control"] == access_control(CONFIG.K, CONFIG.robot.name)
    z = zenoh.Config.from_file(str(keystore / ROUTER_CONFIG_FILE))
    assert json.loads(z.get_json("access_control/default_permission")) == "deny"


def test_init_never_overwrites_without_force(tmp_path):
    d = tmp_path / "ks"
    init(d, CONFIG, ["localhost"])
    before = (d / CA_FILE).read_bytes()
    with pytest.raises(SecureConfigError, match="not empty; pass --force"):
        init(d, CONFIG, ["localhost"])
    assert (d / CA_FILE).read_bytes() == before
    init(d, CONFIG, ["localhost"], force=True)
    assert (d / CA_FILE).read_bytes() != before


def test_renew_rotates_one_certificate_under_the_same_ca(tmp_path):
    d = tmp_path / "ks"
    init(d, CONFIG, ["localhost", "10.0.0.2"])
    ca, sim, router = ((d / f).read_bytes() for f in (CA_FILE, "sim.pem", "router.pem"))
    key = (d / "sim.key").read_bytes()
    renew(d, ["sim", ROUTER_IDENTITY])
    assert (d / CA_FILE).read_bytes() == ca
    assert (d / "sim.pem").read_bytes() != sim and (d / "sim.key").read_bytes() != key
    check_identity(d, "sim")
    new_router = x509.load_pem_x509_certificate((d / "router.pem").read_bytes())
    san = new_router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.0.0.2"] and router != d / "router.pem"


# ---------------------------------------------------------------- bad configurations: clear errors

def _copy_keystore(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_missing_key_file(keystore, tmp_path):
    d = _copy_keystore(keystore, tmp_path / "ks")
    (d / "sim.key").unlink()
    with pytest.raises(SecureConfigError, match=r"private key .*sim\.key: no such file"):
        check_identity(d, "sim")


def test_unreadable_or_garbage_key_file(keystore, tmp_path):
    d = _copy_keystore(keystore, tmp_path / "ks")
    (d / "sim.key").unlink()
    (d / "sim.key").mkdir()  # unreadable as a file even for root
    with pytest.raises(SecureConfigError, match=r"sim\.key: cannot read it"):
        check_identity(d, "sim")
    (d / "planner.key").write_text("not a key")
    with pytest.raises(SecureConfigError, match=r"planner\.key: not an unencrypted PEM private key"):
        check_identity(d, "planner")
    (d / "logger.key").write_bytes((d / "trajectory.key").read_bytes())
    with pytest.raises(SecureConfigError, match="does not belong to certificate"):
        check_identity(d, "logger")


def test_certificate_from_another_ca(keystore, tmp_path):
    other = tmp_path / "other"
    init(other, CONFIG, ["localhost"])
    d = _copy_keystore(keystore, tmp_path / "ks")
    for f in ("sim.pem", "sim.key"):
        (d / f).write_bytes((other / f).read_bytes())
    with pytest.raises(SecureConfigError, match=r"sim\.pem .* is not signed by the keystore's CA"):
        check_identity(d, "sim")


def test_identity_without_a_certificate(keystore):
    with pytest.raises(SecureConfigError, match=r"identity 'nobody' has no certificate in .*identities there: .*controller-0"):
        check_identity(keystore, "nobody")
    with pytest.raises(SecureConfigError, match="no such keystore directory"):
        check_identity(keystore / "missing", "sim")


def test_expired_and_not_yet_valid_certificates(keystore, tmp_path):
    d = _copy_keystore(keystore, tmp_path / "ks")
    ca_key = serialization.load_pem_private_key((d / CA_KEY_FILE).read_bytes(), password=None)
    ca = x509.load_pem_x509_certificate((d / CA_FILE).read_bytes())
    now = dt.datetime.now(dt.timezone.utc)
    key, cert = issue(ca_key, ca, "sim", days=1, not_before=now - dt.timedelta(days=3))
    pem, key_path = identity_files(d, "sim")
    write_private(key_path, key)
    write_certificate(pem, cert)
    with pytest.raises(SecureConfigError, match=r"sim\.pem expired on .* \(renew it: `clarkeflow secure renew"):
        check_identity(d, "sim")
    with pytest.raises(SecureConfigError, match="is not valid before"):
        check_identity(keystore, "sim", now=now - dt.timedelta(days=1))


def test_secure_settings_are_client_over_tls(keystore):
    s = secure_settings(BusSettings(connect=("tcp/127.0.0.1:7447",), secure_dir=str(keystore), identity="sim"))
    assert s.mode == "client" and s.connect == ("tls/127.0.0.1:7447",) and s.listen == ()
    conf = zenoh_config(BusSettings(connect=("tcp/127.0.0.1:7447",), secure_dir=str(keystore), identity="sim"))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")).endswith("/sim.pem")
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    with pytest.raises(SecureConfigError, match="--mode peer with --secure"):
        secure_settings(BusSettings(mode="peer", secure_dir=str(keystore), identity="sim", explicit=frozenset({"mode"})))
    with pytest.raises(SecureConfigError, match="listens nowhere"):
        secure_settings(BusSettings(listen=("tcp/127.0.0.1:0",), secure_dir=str(keystore), identity="sim",
                                    explicit=frozenset({"listen"})))
    with pytest.raises(SecureConfigError, match="udp"):
        secure_endpoint("udp/127.0.0.1:7447")


@pytest.mark.parametrize("argv, expected", [
    (["sim", "--identity", "nobody"], "identity 'nobody' has no certificate"),
    (["controller", "--segment", "1", "--mode", "peer"], "secure mode is client mode through routers"),
])
def test_services_exit_2_with_the_reason(keystore, argv, expected):
    r = subprocess.run([sys.executable, "-m", "services.cli", *argv, "--secure", str(keystore)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and expected in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_secure_router_refuses_a_config_without_access_control(keystore, tmp_path):
    conf = json.loads(re.sub(r"^//.*$", "", (keystore / ROUTER_CONFIG_FILE).read_text(), flags=re.M))
    conf["access_control"]["default_permission"] = "allow"
    f = tmp_path / "open.json5"
    f.write_text(json.dumps(conf))
    r = subprocess.run([sys.executable, "-m", "services.cli", "router", "--secure", str(keystore), "--zenoh-config",
                        str(f), "--listen", "tcp/127.0.0.1:1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "default-deny access control" in r.stderr, r.stderr


def test_router_hosts_add_what_config_and_launch_descriptor_connect_to():
    from services.tools.secure import router_hosts
    assert router_hosts(["robot.lab"], CONFIG, ["tcp/10.0.0.7:7447", "tls/[::1]:7447", "tcp/0.0.0.0:7447"]) == \
        ["robot.lab", "127.0.0.1", "10.0.0.7", "::1"]


def test_secure_init_command_writes_and_then_refuses_to_overwrite(tmp_path):
    d = tmp_path / "keys"
    cmd = [sys.executable, "-m", "services.cli", "secure", "init", str(d), "--launch",
           str(ROOT / "deploy" / "two-hosts.toml"), "--hosts", "robot.lab,10.1.2.3"]
    first = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert first.returncode == 0, first.stderr
    assert "router subjectAltName: robot.lab, 10.1.2.3, 127.0.0.1" in first.stderr
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "pass --force" in again.stderr


def test_a_keystore_for_another_robot_or_fewer_segments_is_refused(keystore):
    check_keystore(keystore, "demo", CONFIG.K)
    check_keystore(keystore, "demo", CONFIG.K - 1)
    with pytest.raises(SecureConfigError, match=r"written for robot 'demo' with 4 segments, the config has robot 'arm' with 4"):
        check_keystore(keystore, "arm", CONFIG.K)
    with pytest.raises(SecureConfigError, match="with 4 segments, the config has robot 'demo' with 6"):
        check_keystore(keystore, "demo", 6)
    r = subprocess.run([sys.executable, "-m", "services.cli", "sim", "--robot", "arm", "--secure", str(keystore)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "would deny this robot's keys" in r.stderr, r.stderr


def test_a_keystore_from_an_older_permission_table_is_refused_until_its_policy_is_rewritten(keystore, tmp_path):
    """A router.json5 generated from another version of the table (here: the keystore description of
    a keystore written before the table recorded its digest, as before the encoders could read the
    clock) is found before a run; ``secure policy`` rewrites it and keeps every key and certificate."""
    import shutil
    old = tmp_path / "old"
    shutil.copytree(keystore, old)
    (old / "keystore.json").write_text(json.dumps({"robot": "demo", "segments": CONFIG.K}) + "\n")
    with pytest.raises(SecureConfigError, match=r"another version of the permission table.*secure policy"):
        check_keystore(old, "demo", CONFIG.K)
    keys_before = {p.name: p.read_bytes() for p in old.glob("*.key")}
    r = subprocess.run([sys.executable, "-m", "services.cli", "secure", "policy", str(old), "--config",
                        str(ROOT / "deploy" / "demo.toml")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    check_keystore(old, "demo", CONFIG.K)
    assert {p.name: p.read_bytes() for p in old.glob("*.key")} == keys_before
    router = json.loads(re.sub(r"^//.*$", "", (old / ROUTER_CONFIG_FILE).read_text(), flags=re.M))
    assert router["access_control"] == access_control(CONFIG.K, "demo")
    r = subprocess.run([sys.executable, "-m", "services.cli", "secure", "policy", str(tmp_path / "none")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no keystore there" in r.stderr
