"""Secure mode through a real router and real processes: mutual TLS and access control.

The keystore is written by ``clarkeflow secure init`` (the real command) into a temporary directory.
The attacks run during a lockstep run and are observed from an authorised subscriber (the
``observer`` identity, which may read every key): none of their puts may arrive, the robot moves
exactly as in a plain (insecure) run of the same seed, and the operator's source switch (a positive
control) does arrive.

Mutation check: ``CLARKEFLOW_SECURE_TEST_ACL=off`` starts the secure router on a copy of
``router.json5`` with access control disabled (TLS unchanged); the attack test must then fail.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from common.runtime.session import zenoh_config
from common.runtime.tls import CA_FILE, CA_KEY_FILE, ROUTER_CONFIG_FILE, identity_files
from common.wire import messages as msg
from common.wire.config import BusSettings, load_config
from common.wire.keys import Keys
from services.tools.demo import free_port, run_demo, wait_port
from services.tools.recorder import Recorder
from services.tools.secure import issue, write_certificate, write_private
from services.tools.summary import run_end, summarize
from tests.integration.harness import (DEMO_CONFIG, ROOT, STOP_TIMEOUT_S, Services, planner_done,
                                      router, run_split_over_two_routers, wait_until)

ATTACK_SEQ = 900_000_000
"""seq of every forged message (so an observer can tell them from the services' own)."""
OPERATOR_SEQ = 4242
TRACKING_TOL_M = 5e-4
"""Bound on the largest Clarke tracking error of a run under attack, m (plain runs: see the test)."""
ACL_OFF = os.environ.get("CLARKEFLOW_SECURE_TEST_ACL") == "off"


@pytest.fixture(scope="module")
def keystore(tmp_path_factory) -> Path:
    """``clarkeflow secure init`` for the demo config, plus an ``intruder`` certificate signed by its CA."""
    d = tmp_path_factory.mktemp("secure") / "keys"
    r = subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(d), "--config", str(DEMO_CONFIG)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ca_key = serialization.load_pem_private_key((d / CA_KEY_FILE).read_bytes(), password=None)
    ca = x509.load_pem_x509_certificate((d / CA_FILE).read_bytes())
    key, cert = issue(ca_key, ca, "intruder")
    pem, key_path = identity_files(d, "intruder")
    write_private(key_path, key)
    write_certificate(pem, cert)
    return d


@contextlib.contextmanager
def secure_router(keystore: Path, log_dir: Path):
    """``clarkeflow router --secure DIR`` on a free loopback TLS port; yields the ``tls/`` endpoint."""
    if ACL_OFF:
        conf = json.loads(re.sub(r"^//.*$", "", (keystore / ROUTER_CONFIG_FILE).read_text(), flags=re.M))
        conf["access_control"]["enabled"] = False
        open_conf = log_dir / "router-acl-off.json5"
        open_conf.write_text(json.dumps(conf))
        args = ("--zenoh-config", str(open_conf))
    else:
        args = ("--secure", str(keystore))
    with router(log_dir, "tls", args) as ep:
        yield ep


def secure_session(endpoint: str, keystore: Path, identity: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(BusSettings(connect=(endpoint,), secure_dir=str(keystore), identity=identity)))


def raw_client(endpoint: str, mode: str = "client", tls: dict | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in (tls or {}).items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    return conf


class SecureServices(Services):
    """:class:`Services` whose processes run with ``--secure DIR`` (identity from service and segment)."""

    def __init__(self, endpoint: str, log_dir: Path, keystore: Path) -> None:
        super().__init__(endpoint, log_dir)
        self.keystore = keystore

    def start(self, service: str, *args: str, segment: int | None = None, config: Path | None = None):
        return super().start(service, *args, "--secure", str(self.keystore), segment=segment, config=config)


def run_chain(services: Services, rec: Recorder, during) -> dict:
    """A lockstep move (seed 1) through sim, encoders, controllers, trajectory and planner; calls
    ``during()`` once the clock runs; returns the demo's summary of the run (its checks)."""
    services.start_system(lockstep=True, planner_args=("--seed", "1", "--moves", "1"))
    wait_until(lambda: (c := rec.latest("clock")) is not None and c.t >= 0.3, 120, what="the clock running")
    during()
    wait_until(lambda: planner_done(rec), 180, what="planner done")
    codes = services.stop_all()
    assert all(c == 0 for c in codes.values()), codes
    status = rec.latest_status("sim")
    return summarize(rec, load_config(DEMO_CONFIG), mode=msg.ClockMode.LOCKSTEP, seed=1, moves=1, wall_time_s=0.0,
                     processes=[], missed=status.missed if status else -1)


def max_tracking_error(rec: Recorder, k: int, end: float) -> float:
    """Largest |setpoint - measured| (Clarke, m) of segment k over the run, tick by tick."""
    sp = {m.seq: m.rho for m in rec.get("setpoint", k) if m.t <= end}
    me = {m.seq: m.rho for m in rec.get("measured", k)}
    return max(float(np.hypot(*np.subtract(sp[s], me[s]))) for s in set(sp) & set(me))


def test_secure_router_refuses_plain_and_certificate_less_clients(keystore, tmp_path):
    """Plain TCP to the TLS port and a TLS client without a certificate get no session."""
    other = tmp_path / "other"
    subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(other)], cwd=ROOT,
                   check=True, capture_output=True, timeout=120)
    with secure_router(keystore, tmp_path) as ep:
        with pytest.raises(zenoh.ZError):
            zenoh.open(raw_client("tcp/" + ep.split("/", 1)[1]))
        with pytest.raises(zenoh.ZError):
            zenoh.open(raw_client(ep, tls={"root_ca_certificate": str(keystore / CA_FILE)}))
        with pytest.raises(zenoh.ZError):  # client certificate offered, but not signed by the router's CA
            zenoh.open(zenoh_config(BusSettings(connect=(ep,), secure_dir=str(other), identity="operator")))
        with secure_session(ep, keystore, "observer") as s:  # the positive control: a valid identity
            assert list(s.info.routers_zid())


def test_attacks_during_a_run_reach_nobody_and_the_robot_moves_as_in_a_plain_run(keystore, tmp_path):
    keys = Keys("demo")
    report: dict[str, object] = {}
    with secure_router(keystore, tmp_path) as ep, \
            Recorder(ep, secure_dir=str(keystore), identity="observer") as rec:
        services = SecureServices(ep, tmp_path, keystore)

        def forged_command() -> bytes:
            clock = rec.latest("clock")
            return msg.encode(msg.Joints(seq=clock.seq + 1 if clock else ATTACK_SEQ, t=0.0,
                                         stamp_ns=msg.now_ns(), q=(0.02, -0.02, 0.02, -0.02, 0.02)))

        def forged_source(i: int) -> bytes:
            return msg.encode(msg.Source(seq=ATTACK_SEQ + i, t=0.0, stamp_ns=msg.now_ns(), source="external"))

        def attack() -> None:
            # 1. a certificate of the project's CA whose common name has no rights
            # 2. controller-1's certificate writing segment 0's joint command (and its own source)
            # 3. plain TCP to the TLS port in peer mode (opens, but links to nobody)
            attackers = {"intruder": secure_session(ep, keystore, "intruder"),
                         "controller-1": secure_session(ep, keystore, "controller-1"),
                         "plain-peer": zenoh.open(raw_client("tcp/" + ep.split("/", 1)[1], mode="peer"))}
            operator = secure_session(ep, keystore, "operator")
            try:
                for i in range(20):
                    for name, s in attackers.items():
                        for k in range(4):
                            if name != "controller-1" or k != 1:  # its own segment is its right
                                s.put(keys.joints_command(k), forged_command())
                            s.put(keys.source(k), forged_source(i))
                    time.sleep(0.05)
                report["alive_during_attack"] = sorted(
                    str(r.ok.key_expr) for r in attackers["controller-1"].liveliness().get(keys.alive(), timeout=2)
                    if r.ok is not None)
                # positive control: the operator may select the source (no-op: trajectory stays selected)
                for k in range(4):
                    operator.put(keys.source(k), msg.encode(msg.Source(seq=OPERATOR_SEQ, t=0.0, stamp_ns=msg.now_ns(),
                                                                       source="trajectory")))
            finally:
                for s in list(attackers.values()) + [operator]:
                    s.close()

        summary = run_chain(services, rec, during=attack)
        sources = {k: [m.seq for m in rec.get("source", k)] for k in range(4)}
        commands = {k: [m for m in rec.get("joints/command", k)] for k in range(4)}
        statuses = {name: rec.latest_status(name, seg) for name, seg in
                    [("sim", None), ("trajectory", None), ("planner", None)]
                    + [(s, k) for s in ("controller", "encoder") for k in range(4)]}
        end = run_end(rec, load_config(DEMO_CONFIG))
        tracking = [max_tracking_error(rec, k, end) for k in range(4)]

    forged = {k: [s for s in seqs if s >= ATTACK_SEQ] for k, seqs in sources.items()}
    assert not any(forged.values()), f"forged source messages arrived: {forged}"
    bad = {k: [m.seq for m in ms if m.q == (0.02, -0.02, 0.02, -0.02, 0.02)] for k, ms in commands.items()}
    assert not any(bad.values()), f"forged joint commands arrived: {bad}"
    assert all(OPERATOR_SEQ in seqs for seqs in sources.values()), f"the operator's switch did not arrive: {sources}"
    # liveliness and Status keep working for the authorised identities (seen by the observer and controller-1)
    assert all(st is not None and st.state in ("running", "done", "stopped") for st in statuses.values()), statuses
    assert {f"clarke/demo/@alive/{n}" for n in ("sim", "controller/0", "encoder/0")} <= set(report["alive_during_attack"])
    # the robot moves as in a plain run: the demo's checks hold, and it tracks the plan as closely
    # (plain lockstep runs stay within 0.25 mm; one forged 20 mm command applied for one tick moves
    # an actuator by 1 mm, dt / tau of the way; a forged source switch holds the segment)
    assert summary["ok"], summary["checks"]
    assert max(tracking) < TRACKING_TOL_M, tracking


def test_demo_secure_lockstep(keystore, tmp_path):
    summary = run_demo(str(DEMO_CONFIG), tmp_path / "out", lockstep=True, seed=4, moves=1,
                       launch_path=str(ROOT / "deploy" / "launch.toml"), quiet=True, secure_dir=str(keystore))
    assert summary["secure"] and summary["endpoint"].startswith("tls/")
    assert summary["ok"], json.dumps(summary["checks"])
    assert summary["missed_deadlines"] == 0


@pytest.mark.slow
def test_demo_secure_realtime(keystore, tmp_path, host):
    """The demo's checks in realtime. Those that depend on keeping up with wall time (no missed
    deadline, and the final error, which missed commands spoil) are, like test_realtime.py,
    an expected failure when other jobs oversubscribed the cores before the run started or the
    hypervisor took a large share of the CPU time during it (``harness.HostWindow``)."""
    summary = run_demo(str(DEMO_CONFIG), tmp_path / "out", lockstep=False, seed=4, moves=1,
                       launch_path=str(ROOT / "deploy" / "launch.toml"), quiet=True, secure_dir=str(keystore))
    checks = dict(summary["checks"])
    timing = {name: checks.pop(name) for name in ("deadlines", "final_error_below_noise")}
    assert all(checks.values()), json.dumps(summary["checks"])
    figures = {"checks": timing, "missed": summary["missed_deadlines"], "ticks": summary["ticks"],
               "load_average_1min (before, after)": (host.load_before, round(os.getloadavg()[0], 2)),
               "host steal %": summary["machine"]["steal_percent"]}
    with host.on_time("the realtime checks"):
        assert all(timing.values()), f"realtime checks failed: {figures}"


def test_a_router_of_another_keystore_is_a_clear_error(keystore, tmp_path):
    other = tmp_path / "other"
    subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(other)], cwd=ROOT, check=True,
                   capture_output=True, timeout=120)
    with secure_router(keystore, tmp_path) as ep:
        r = subprocess.run([sys.executable, "-m", "services.cli", "sim", "--secure", str(other), "--connect", ep],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "cannot connect to" in r.stderr and "'sim'" in r.stderr and "TLS handshake failed" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_secure_two_hosts_routers_linked_over_tls(keystore, tmp_path):
    """``deploy/secure-two-hosts.md`` on loopback: two routers on the keystore's router.json5, the
    control side's linked to the robot side's over TLS with the router certificate (DNS name
    ``localhost`` checked against its subjectAltName), services split as in deploy/two-hosts.toml."""
    a, b = f"tls/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    link = "tls/localhost:" + a.rsplit(":", 1)[1]
    routers = []
    for listen, connect, name in ((a, None, "robot"), (b, link, "control")):
        cmd = [sys.executable, "-m", "services.cli", "router", "--secure", str(keystore), "--listen", listen]
        cmd += ["--connect", connect] if connect else []
        with open(tmp_path / f"router-{name}.log", "w") as log:
            routers.append(subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log,
                                            stderr=subprocess.STDOUT))
        assert wait_port(listen), (tmp_path / f"router-{name}.log").read_text()
    host_endpoint = {"robot": a, "control": b}
    try:
        with Recorder(b, secure_dir=str(keystore), identity="observer") as rec:  # the control side
            codes = run_split_over_two_routers(rec, lambda host: SecureServices(host_endpoint[host], tmp_path, keystore))
    finally:
        for r in routers:
            r.terminate()
            r.wait(STOP_TIMEOUT_S)
    assert all(c == 0 for c in codes.values()), codes


@pytest.mark.parametrize("identity, arrives", [("operator", True), ("observer", False)])
def test_inject_secure_streams_only_as_an_identity_that_may(keystore, tmp_path, identity, arrives):
    """``clarkeflow inject --secure DIR`` (zenoh, msgpack and the standard library only) connects over
    mutual TLS; its joint stream reaches subscribers as the operator and nobody as the observer."""
    with secure_router(keystore, tmp_path) as ep, Recorder(ep, secure_dir=str(keystore), identity="observer") as rec:
        r = subprocess.run([sys.executable, "-m", "services.cli", "inject", "--connect", ep, "--secure", str(keystore),
                            "--identity", identity, "--segment", "0", "--seconds", "1", "--wait-s", "0"],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        rec.wait_quiet(0.3, timeout=5.0)
        got = rec.get("joints/external", 0)
    assert (len(got) > 10) if arrives else (got == []), (identity, len(got))
