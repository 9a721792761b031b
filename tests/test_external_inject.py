"""``clarkeflow inject``: the wire format alone is enough (no ``common``), and what it sends is right."""

import inspect
import json
import math
import re
import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from common.wire import messages as msg
from common.clarke import JointLayout
from services.tools import inject
from services.external_encoder import ExternalEncoderCore

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_A = JointLayout(inject.robot_a_layout()["psi"], inject.robot_a_layout()["d"])


def test_inject_imports_only_zenoh_msgpack_and_the_standard_library():
    code = ("import sys, services.tools.inject; "
            "bad = sorted(m for m in sys.modules if m == 'common' or m.startswith('common.') or m == 'numpy'); "
            "print(bad)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
    source = (ROOT / "services" / "tools" / "inject.py").read_text()
    assert not re.search(r"^\s*(from|import)\s+(common|services)\b", source, re.M)


def test_robot_a_joints_lie_on_its_manifold_and_encode_the_circle():
    rng = np.random.default_rng(504)
    for phi, theta in rng.uniform([0.0, -math.pi], [2.0, math.pi], (50, 2)):
        q, q_dot = inject.robot_a_joints(phi, theta, theta_dot=0.7)
        assert float(LAYOUT_A.residual(q)) <= 1e-17
        rho = LAYOUT_A.encode(q)
        assert math.hypot(*rho) / 0.008 == pytest.approx(phi, abs=1e-12)
        if phi > 1e-6:
            assert math.remainder(math.atan2(rho[1], rho[0]) - theta, 2 * math.pi) == pytest.approx(0, abs=1e-9)
        h = 1e-6
        q2, _ = inject.robot_a_joints(phi, theta + 0.7 * h)
        np.testing.assert_allclose(q_dot, (np.subtract(q2, q)) / h, atol=1e-8)


def test_its_messages_decode_with_the_contract_schemas_and_drive_the_encoder():
    q, q_dot = inject.robot_a_joints(0.5, 1.2, 0.8)
    j = msg.decode(msg.Joints, inject.joints_message(3, 0.25, q, q_dot))
    assert (j.seq, j.t, j.q, j.q_dot) == (3, 0.25, tuple(q), tuple(q_dot))
    assert msg.decode(msg.Source, inject.source_message("external")).source == msg.SetpointSource.EXTERNAL
    robot_b = JointLayout.symmetric(5, 0.01)
    out = ExternalEncoderCore(robot_b, tolerance_m=1e-4, phi_max=2.0, window_s=0.05).step(j)
    assert not out.rejects
    ((_, sp, _),) = out.publish
    assert math.hypot(*sp.rho) / 0.01 == pytest.approx(0.5, abs=1e-12)
    assert math.atan2(sp.rho[1], sp.rho[0]) == pytest.approx(1.2, abs=1e-12)


def readme_snippet() -> str:
    """``inject.readme_client`` as it stands between the README markers (the README shows it whole)."""
    return inspect.getsource(inject.readme_client)


def test_readme_snippet_is_short_self_contained_and_in_the_readme_if_documented():
    source = (ROOT / "services" / "tools" / "inject.py").read_text()
    assert "# --- README snippet: begin" in source and "# --- README snippet: end" in source
    snippet = readme_snippet()
    assert len(snippet.splitlines()) <= 21
    imports = re.findall(r"^\s*import (.+?)(?:\s+#.*)?$", snippet, re.M)
    assert {m.strip() for line in imports for m in line.split(",")} == {"math", "time", "msgpack", "zenoh"}
    readme = (ROOT / "README.md").read_text()
    if "Driving the robot from another framework" not in readme:
        pytest.skip("README section not written yet (the lead owns README.md)")
    normalise = lambda text: [line.rstrip() for line in text.strip().splitlines() if line.strip()]
    block = readme.split("Driving the robot from another framework", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    assert normalise(block) == normalise(snippet)


def local_session() -> zenoh.Session:
    """A peer session that talks to nobody (no router, multicast off): publishers meet local subscribers."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([]))
    return zenoh.open(conf)


def test_injector_streams_at_its_rate_and_switches_the_source_there_and_back():
    got: dict[str, list] = {"joints": [], "source": []}
    lock = threading.Lock()

    def on(kind):
        def cb(sample):
            with lock:
                got[kind].append(msgpack.unpackb(sample.payload.to_bytes()))
        return cb

    session = local_session()
    try:
        subs = [session.declare_subscriber("clarke/test/seg/*/joints/external", on("joints")),
                session.declare_subscriber("clarke/test/seg/*/source", on("source"))]
        inj = inject.Injector(session, "test", [0, 2])
        assert inj.wait_for_listeners(5.0)
        n = inj.stream(seconds=0.6, phi=0.5, period=8.0, rate_hz=100.0, send_q_dot=True)
        for s in subs:
            s.undeclare()
    finally:
        session.close()
    assert 50 <= n <= 61 and len(got["joints"]) == 2 * n
    seqs = [m["seq"] for m in got["joints"][::2]]
    assert seqs == list(range(n))
    ts = np.array([m["t"] for m in got["joints"][::2]])
    assert np.all(np.diff(ts) > 0) and np.median(np.diff(ts)) == pytest.approx(0.01, abs=0.003)
    sources = [m["source"] for m in got["source"]]
    assert sources == [msg.SetpointSource.EXTERNAL] * (2 * inject.SWITCH_REPEATS) + [msg.SetpointSource.TRAJECTORY] * 2
    first = msg.decode(msg.Joints, msgpack.packb(got["joints"][0]))
    assert first.q_dot is not None and first.layout is not None


def test_cli_validates_its_numbers_and_documents_every_option():
    with pytest.raises(SystemExit, match="--period"):
        inject.main(["--period", "0"])
    with pytest.raises(SystemExit) as e:
        inject.main(["--help"])
    assert e.value.code == 0
    help_text = inject.parser("clarkeflow inject").format_help()
    for option in ("--segment", "--seconds", "--phi", "--period", "--connect", "--robot", "--rate", "--q-dot"):
        assert option in help_text
