"""ExternalEncoderCore without Zenoh: layouts, validation, projection episodes, rescaling, velocity."""

import math
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.wire import messages as msg
from common.clarke import JointLayout
from common.wire.config import load_config
from services.external_encoder import ExternalEncoderCore, VelocityEstimator, layout_from_config

def setpoint_of(out):
    """The setpoint an Outcome publishes on ``external/setpoint`` (None if it publishes none)."""
    return next((m for name, m, _ in out.publish if name == "external/setpoint"), None)


def extras_of(out):
    return next((extra for name, _, extra in out.publish if name == "external/setpoint"), None)


def errors_of(out):
    return [reason for reason, _ in out.rejects]


def note_of(out):
    return " ".join(out.notes)


def wire(out):
    """The payload the service publishes for ``out`` (the setpoint with its extra fields)."""
    return msg.encode(setpoint_of(out), extras_of(out))


CONFIG = load_config(Path(__file__).resolve().parents[1] / "deploy" / "external.toml")
LAYOUT_B = CONFIG.segments[0].layout()  # robot B: n = 5, d = 10 mm
PSI_A = tuple(math.radians(a) for a in (90.0, -30.0, 210.0))
LAYOUT_A = JointLayout(PSI_A, 0.008)
WIRE_A = {"psi": PSI_A, "d": (0.008,) * 3}


def core(**kw):
    args = dict(tolerance_m=1e-4, phi_max=2 * math.pi / 3, window_s=0.05) | kw
    return ExternalEncoderCore(LAYOUT_B, **args)


def joints(seq, t, q, layout=WIRE_A, q_dot=None):
    return msg.Joints(seq=seq, t=t, q=tuple(map(float, q)), layout=layout,
                      q_dot=None if q_dot is None else tuple(map(float, q_dot)))


def q_of(layout, phi, theta):
    return layout.decode(layout.d_ref * phi * np.array([math.cos(theta), math.sin(theta)]))


def phi_theta(rho, d_ref):
    return math.hypot(*rho) / d_ref, math.atan2(rho[1], rho[0])


@st.composite
def layouts(draw):
    n = draw(st.integers(3, 8))
    base = np.linspace(0.0, 2 * math.pi, n, endpoint=False) + draw(st.floats(-math.pi, math.pi))
    psi = base + np.array(draw(st.lists(st.floats(-0.3, 0.3), min_size=n, max_size=n)))
    d = np.array(draw(st.lists(st.floats(0.002, 0.03), min_size=n, max_size=n)))
    return JointLayout(psi, d)


@settings(max_examples=200, deadline=None)
@given(layout_a=layouts(), layout_b=layouts(), phi=st.floats(0.0, 2.0), theta=st.floats(-math.pi, math.pi))
def test_bending_angle_and_plane_are_preserved_between_any_designs(layout_a, layout_b, phi, theta):
    c = ExternalEncoderCore(layout_b, tolerance_m=1e-4, phi_max=2.1, window_s=0.05)
    q = q_of(layout_a, phi, theta)
    out = c.step(joints(0, 0.0, q, {"psi": tuple(layout_a.psi), "d": tuple(layout_a.d)}))
    assert not errors_of(out), errors_of(out)
    phi_b, theta_b = phi_theta(setpoint_of(out).rho, layout_b.d_ref)
    assert phi_b == pytest.approx(phi, abs=1e-12)
    if phi > 1e-6:
        assert math.remainder(theta_b - theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    # decoding for robot B lands on B's manifold (the controller's commands will too)
    assert float(layout_b.residual(layout_b.decode(setpoint_of(out).rho))) <= 1e-15


def test_d_ref_of_the_external_layout_cancels():
    q = q_of(LAYOUT_A, 0.4, 0.7)
    rhos = [setpoint_of(core(d_ref=d_ref).step(joints(0, 0.0, q))).rho for d_ref in (None, 0.001, 0.05)]
    np.testing.assert_allclose(rhos[1], rhos[0], atol=1e-15)
    np.testing.assert_allclose(rhos[2], rhos[0], atol=1e-15)


def test_layout_from_the_message_wins_over_the_configured_one():
    config_layout = layout_from_config(CONFIG)
    assert config_layout.n == 3 and np.allclose(config_layout.psi, LAYOUT_A.psi)
    other = JointLayout.symmetric(4, 0.012)
    c = core(config_layout=config_layout)
    out = c.step(joints(0, 0.0, q_of(other, 0.5, 1.0), {"psi": tuple(other.psi), "d": tuple(other.d)}))
    assert c.layout_source == "message" and phi_theta(setpoint_of(out).rho, 0.01)[0] == pytest.approx(0.5)
    out = c.step(joints(1, 0.01, q_of(LAYOUT_A, 0.3, 1.0), layout=None))
    assert c.layout_source == "config" and phi_theta(setpoint_of(out).rho, 0.01)[0] == pytest.approx(0.3)
    assert c.detail()["layout"] == "config"


@pytest.mark.parametrize("message, config_layout, needle", [
    (joints(0, 0.0, [1e-3, -1e-3, 1e-3], {"psi": (0.0, math.pi, 0.0), "d": (0.008,) * 3}), None, "rank-deficient"),
    (joints(0, 0.0, [0.0, 0.0, 0.0], {"psi": PSI_A, "d": (0.008, -0.008, 0.008)}), None, "d[1]"),
    (joints(0, 0.0, [0.0, 0.0, 0.0], layout=None), None, "no layout"),
    (joints(0, 0.0, [0.0, 0.0, 0.0, 0.0], layout=None), LAYOUT_A, "expected 3 joint values for the config layout"),
    (joints(0, 0.0, q_of(LAYOUT_A, 2.5, 0.0)), None, "phi_max"),
])
def test_invalid_inputs_are_rejected_with_a_reason_and_the_core_keeps_working(message, config_layout, needle):
    c = core(config_layout=config_layout)
    out = c.step(message)
    assert setpoint_of(out) is None and len(errors_of(out)) == 1 and needle in errors_of(out)[0], errors_of(out)
    out = c.step(joints(5, 1.0, q_of(LAYOUT_A, 0.2, 0.1)))
    assert setpoint_of(out) is not None and not errors_of(out)
    assert c.detail()["rejected"] == 1 and c.detail()["accepted"] == 1


def test_malformed_wire_payloads_never_reach_the_core():
    """Wrong declared-layout length, NaN, garbage: the message decoder rejects them first."""
    bad = [
        {"v": 1, "seq": 0, "t": 0.0, "q": [0.0, 0.0, 0.0], "layout": {"psi": [0.0, 1.0, 2.0, 3.0], "d": [0.01] * 4}},
        {"v": 1, "seq": 0, "t": 0.0, "q": [float("nan"), 0.0, 0.0]},
        {"v": 1, "seq": 0, "t": float("inf"), "q": [0.0, 0.0, 0.0]},
        {"v": 1, "seq": 0, "t": 0.0, "q": [0.0, 0.0, 0.0], "q_dot": [0.0]},
    ]
    for m in bad:
        with pytest.raises(msg.MessageError):
            msg.decode(msg.Joints, msgpack.packb(m))
    with pytest.raises(msg.MessageError):
        msg.decode(msg.Joints, b"\xc1garbage")


def test_off_manifold_input_is_projected_and_reported_once_per_episode():
    c = core()
    q_on = q_of(LAYOUT_A, 0.3, 1.0)
    q_off = q_on + 5e-4  # normal to A's manifold (n = 3 symmetric): residual 0.87 mm
    errors, notes, seq = [], [], 0
    for block in ("on", "off", "off", "off", "on", "on", "off", "off"):
        out = c.step(joints(seq, seq * 0.01, q_on if block == "on" else q_off))
        seq += 1
        errors += errors_of(out)
        notes += [note_of(out)] if note_of(out) else []
        np.testing.assert_allclose(setpoint_of(out).rho, LAYOUT_A.encode(q_on) * (0.01 / 0.008), atol=1e-15)
        assert extras_of(out)["projected"] == (block == "off")
    assert len(errors) == 2 and all("off robot A's manifold by 8.660e-04 m" in e for e in errors), errors
    assert len(notes) == 1 and "back on robot A's manifold" in notes[0]
    assert c.detail()["off_manifold_episodes"] == 2 and c.detail()["projecting"]


def test_small_residuals_below_the_tolerance_are_accepted_silently():
    c = core()
    out = c.step(joints(0, 0.0, q_of(LAYOUT_A, 0.3, 1.0) + 5e-5))  # residual 8.7e-5 m < 1e-4 m
    assert not errors_of(out) and not extras_of(out)["projected"]


def test_sender_time_must_increase_and_a_restarted_sender_starts_a_new_stream():
    c = core()
    q = q_of(LAYOUT_A, 0.3, 1.0)
    assert setpoint_of(c.step(joints(10, 5.0, q))) is not None
    out = c.step(joints(11, 5.0, q))  # same t, newer seq: out of order / duplicate
    assert setpoint_of(out) is None and "is not after the previous input's t = 5.0" in errors_of(out)[0]
    out = c.step(joints(0, 0.0, q))  # seq and t both restart: a new stream
    assert setpoint_of(out) is not None and not errors_of(out) and "new external stream" in note_of(out)
    assert len(c.estimator.t) == 1


def test_output_stamps_and_trace_fields():
    c = core()
    q = q_of(LAYOUT_A, 0.3, 1.0)
    m = msg.Joints(seq=7, t=123.4, stamp_ns=42, q=tuple(q), layout=WIRE_A)
    out = c.step(m, t_clock=2.5, stamp_ns=99)
    sp = setpoint_of(out)
    assert (sp.seq, sp.t, sp.stamp_ns, sp.source) == (1, 2.5, 99, msg.SetpointSource.EXTERNAL)
    assert extras_of(out) == {"input_seq": 7, "input_t": 123.4, "input_stamp_ns": 42, "projected": False}
    raw = msgpack.unpackb(wire(out))
    assert raw["input_seq"] == 7 and msg.decode(msg.Setpoint, wire(out)) == sp
    assert setpoint_of(c.step(joints(8, 123.5, q))).seq == 2


def test_velocity_and_acceleration_of_a_polynomial_stream_are_exact():
    c = core()
    rng = np.random.default_rng(503)
    p0, v0, a0 = rng.uniform(-2e-3, 2e-3, 2), rng.uniform(-4e-3, 4e-3, 2), rng.uniform(-5e-3, 5e-3, 2)
    t = np.cumsum(rng.uniform(0.008, 0.012, 30))  # jittery sender times
    for i, ti in enumerate(t):
        rho_b = p0 + v0 * ti + 0.5 * a0 * ti * ti
        out = c.step(joints(i, float(ti), LAYOUT_A.decode(rho_b * 0.008 / 0.01)))
        if i >= 2:
            np.testing.assert_allclose(setpoint_of(out).rho_dot, v0 + a0 * ti, atol=1e-12)
            np.testing.assert_allclose(setpoint_of(out).rho_ddot, a0, atol=1e-9)
        elif i == 1:  # two samples: the secant
            np.testing.assert_allclose(setpoint_of(out).rho_dot, v0 + a0 * (t[0] + t[1]) / 2, atol=1e-12)
        else:
            assert setpoint_of(out).rho_dot == (0.0, 0.0)


def test_velocity_of_the_inject_circle_is_accurate_at_100_hz():
    """Third-order error of the quadratic fit: ~ r w^3 window^2 / 12 (about 1e-7 m/s here)."""
    c = core()
    r, w = 0.5, 2 * math.pi / 8  # phi = 0.5 rad, one turn in 8 s
    worst = 0.0
    for i in range(200):
        t = i * 0.01
        out = c.step(joints(i, t, q_of(LAYOUT_A, r, w * t)))
        if i > 10:
            v_true = 0.01 * r * w * np.array([-math.sin(w * t), math.cos(w * t)])
            worst = max(worst, float(np.hypot(*(np.asarray(setpoint_of(out).rho_dot) - v_true))))
    assert worst < 1e-6  # of 3.9e-3 m/s


def test_sender_q_dot_is_used_as_the_velocity():
    c = core()
    for i in range(10):
        t = i * 0.01
        q, q_dot = q_of(LAYOUT_A, 0.4, 1.0), LAYOUT_A.decode([1e-3 + 2e-3 * t, -5e-4])
        out = c.step(joints(i, t, q, q_dot=q_dot))
        np.testing.assert_allclose(setpoint_of(out).rho_dot, [(1e-3 + 2e-3 * t) * 1.25, -5e-4 * 1.25], atol=1e-15)
    np.testing.assert_allclose(setpoint_of(out).rho_ddot, [2e-3 * 1.25, 0.0], atol=1e-9)


def test_the_velocity_window_drops_old_samples():
    est = VelocityEstimator(0.05)
    for i in range(20):
        est.add(i * 0.01, np.array([i * 1e-4, 0.0]))
    assert len(est.t) in (5, 6) and est.t[-1] - est.t[0] <= 0.05
    est.add(10.0, np.array([0.0, 0.0]))  # after a long gap: only the new sample
    assert len(est.t) == 1
    with pytest.raises(ValueError):
        VelocityEstimator(0.0)


@pytest.mark.parametrize("ext, needle", [
    ({"psi": [0.0, 2.0, 4.0], "d": [0.01, 0.01]}, "expected 1 or 3"),
    ({"psi": [], "d": [0.01]}, "psi is empty"),
    ({"psi": [0.0, 0.0, math.pi], "d": [0.01]}, "rank-deficient"),
])
def test_invalid_external_layout_in_the_config(ext, needle):
    with pytest.raises(ValueError, match=needle):
        layout_from_config(CONFIG.with_values(external=ext))
    assert layout_from_config(CONFIG.with_values(external={"psi": [], "d": []})) is None
