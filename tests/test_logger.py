"""The logger's pure parts (no Zenoh): tendon geometry, message -> column conversion, and the Rerun
writer against a real ``.rrd`` read back with ``rerun.chunk.RrdReader`` (strict mode)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.wire import messages as msg
from common.wire.keys import Keys
from common.wire.config import load_config
from common.kinematics import backbone, segment_transform
from common.trajectory import PointToPoint
from services.logger.geometry import (RobotShape, joint_offsets, polyline_length, quaternions_xyzw,
                                      robot_geometry)
from services.logger.rows import DERIVED_EVERY, PLAN_EVERY, LogModel, entity_tree

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config(ROOT / "deploy" / "demo.toml")
KEYS = Keys("demo")


def mixed_config():
    """Segments with different joint counts and an irregular layout (the drawing must follow them)."""
    return CONFIG.with_values(segments={"0": {"n": 3}, "1": {"psi": [0.1, 1.9, 3.0, 4.4], "d": [0.01, 0.012, 0.009, 0.011]},
                                        "2": {"n": 6}, "3": {"n": 5, "l": 0.05}})


def synthetic_run(config, ticks: int = 60, seed: int = 0):
    """(key, message) pairs like one lockstep move: clock, setpoints, measured, command, joints,
    a plan and goals, statuses, one error; measured = setpoint + small noise."""
    rng = np.random.default_rng(seed)
    dt, K = config.sim.dt, config.K
    layouts = config.layouts()
    goals = np.array([[0.006 * math.cos(k), 0.006 * math.sin(k)] for k in range(K)])
    T = (ticks - 10) * dt
    trajs = [PointToPoint([0.0, 0.0], goals[k], T, t0=2 * dt) for k in range(K)]
    out = []
    plan = msg.Plan(seq=1, t=2 * dt, t0=2 * dt, T=T, mode=msg.PlanMode.PAPER, goal_seq=1,
                    segments=tuple(msg.PlanSegment(start=(0.0, 0.0), goal=tuple(goals[k]), T_own=T) for k in range(K)))
    for i in range(ticks):
        t = i * dt
        stamp = 1_000_000_000 + i * 10_000_000
        if i == 1:
            for k in range(K):
                out.append((KEYS.goal(k), msg.Clarke(seq=1, t=t, rho=tuple(goals[k]))))
        if i == 2:
            out.append((KEYS.plan, plan))
        for k in range(K):
            pos, vel, acc = trajs[k].sample(t)
            me = pos + rng.uniform(-1e-5, 1e-5, 2)
            q = layouts[k].decode(me)
            out.append((KEYS.joints_measured(k), msg.Joints(seq=i, t=t, stamp_ns=stamp, q=tuple(q))))
            out.append((KEYS.measured(k), msg.Clarke(seq=i, t=t, stamp_ns=stamp, rho=tuple(me))))
            out.append((KEYS.setpoint(k), msg.Setpoint(seq=i, t=t, stamp_ns=stamp, rho=tuple(pos),
                                                      rho_dot=tuple(vel), rho_ddot=tuple(acc))))
            out.append((KEYS.command(k), msg.Clarke(seq=i, t=t, stamp_ns=stamp, rho=tuple(pos + 0.2 * vel))))
            out.append((KEYS.joints_command(k), msg.Joints(seq=i, t=t, stamp_ns=stamp,
                                                          q=tuple(layouts[k].decode(pos + 0.2 * vel)))))
        out.append((KEYS.clock, msg.Tick(seq=i, t=t, stamp_ns=stamp, dt=dt)))
        if i % 10 == 0:
            for name, seg in (("sim", None), ("controller", 1)):
                out.append((KEYS.status(name, seg), msg.Status(seq=i // 10 + 1, t=t, service=name, segment=seg,
                                                                state=msg.State.RUNNING if i else msg.State.WAITING,
                                                                rate_hz=100.0, missed=i // 20)))
        if i == 30:
            out.append((KEYS.errors("encoder", 2), msg.Error(seq=1, t=t, key=KEYS.joints_measured(2),
                                                             reason="q: expected 5 joint values, got 4", input_seq=29)))
    return out


# ------------------------------------------------------------------------------------ geometry

@pytest.mark.parametrize("config", [CONFIG, mixed_config()], ids=["demo", "mixed-layouts"])
def test_tendon_lengths_match_the_decoded_joint_values(config):
    """A tendon routed through many disks is ``l - q_i`` long (q = M_P^-1 rho, shortening positive)."""
    shape = RobotShape.from_config(config, disks=400)
    rng = np.random.default_rng(3)
    rho = rng.uniform(-0.015, 0.015, (3, config.K, 2))
    g = robot_geometry(rho, shape)
    for k, (seg, lay) in enumerate(zip(config.segments, config.layouts())):
        assert g.tendons[k].shape == (3, seg.n, 401, 3)
        q = lay.decode(rho[:, k])
        np.testing.assert_allclose(polyline_length(g.tendons[k]), seg.l - q, atol=2e-6)


def test_tendons_sit_at_the_joint_locations_of_every_frame():
    config = mixed_config()
    shape = RobotShape.from_config(config)
    rho = np.array([[[0.004, -0.002], [0.0, 0.007], [-0.01, 0.0], [0.002, 0.002]]])
    g = robot_geometry(rho, shape)
    for k, seg in enumerate(config.segments):
        frames = g.frames[0, k, ::2]                     # the disk frames j = 0..D
        local = np.einsum("jab,njb->nja", np.linalg.inv(frames),
                          np.concatenate([g.tendons[k][0], np.ones(g.tendons[k][0].shape[:2] + (1,))], axis=-1))
        expect = joint_offsets(seg.psi, seg.d)[:, None, :]
        np.testing.assert_allclose(local, np.broadcast_to(expect, local.shape), atol=1e-12)
        # straight-through check in the segment's own base frame for segment 0
    straight = robot_geometry(np.zeros((1, config.K, 2)), shape)
    seg0 = config.segments[0]
    np.testing.assert_allclose(straight.tendons[0][0, :, -1, :2],
                               np.stack([np.multiply(seg0.d, np.cos(seg0.psi)), np.multiply(seg0.d, np.sin(seg0.psi))], 1),
                               atol=1e-15)
    np.testing.assert_allclose(straight.tendons[0][0, :, -1, 2], seg0.l)


def test_backbone_tips_and_disks_follow_the_kinematics():
    shape = RobotShape.from_config(CONFIG)
    rho = np.array([[[0.01, 0.004], [-0.003, 0.012], [0.0, 0.0], [0.007, -0.007]]])
    g = robot_geometry(rho, shape)
    ref = backbone(rho[0], shape.d_ref, shape.l, points=shape.points)
    np.testing.assert_allclose(g.backbone[0].reshape(-1, 3), ref[:, :3, 3])
    T = np.eye(4)
    for k in range(CONFIG.K):
        T = T @ segment_transform(rho[0, k], shape.d_ref[k], shape.l[k])
        np.testing.assert_allclose(g.tips[0, k], T, atol=1e-15)
    # disk normal (rotated +z) is the backbone tangent at the disk
    q = g.disk_quaternions[0]
    x, y, z, w = q.T
    normal = np.stack([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)], 1)
    tangents = ref.reshape(CONFIG.K, shape.points, 4, 4)[:, 2::2, :3, 2].reshape(-1, 3)
    np.testing.assert_allclose(normal, tangents, atol=1e-12)


def test_quaternions_round_trip():
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(500, 3, 3)))
    Q *= np.sign(np.linalg.det(Q))[:, None, None]
    Q = np.concatenate([Q, np.eye(3)[None], np.diag([1.0, -1.0, -1.0])[None], np.diag([-1.0, 1.0, -1.0])[None],
                        np.diag([-1.0, -1.0, 1.0])[None]])
    x, y, z, w = quaternions_xyzw(Q).T
    R = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                  2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                  2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)
    np.testing.assert_allclose(R, Q, atol=1e-12)


# ------------------------------------------------------------------------------------ rows

def collect(model, final=True):
    by = {}
    for c in model.take(final=final):
        by.setdefault((c.entity, c.kind), []).append(c)
    return {k: v for k, v in by.items()}


def rows_of(cols):
    ticks = np.concatenate([c.ticks for c in cols])
    times = np.concatenate([c.times for c in cols])
    key = "scalars" if "scalars" in cols[0].data else next(iter(cols[0].data))
    if key in ("scalars", "rho"):
        values = np.concatenate([c.data[key] for c in cols])
    else:
        values = [v for c in cols for v in c.data[key]]
    return ticks, times, values


def previewed(run, preview=5):
    """The same run with each segment's setpoints sent ``preview`` ticks per message (Setpoint
    ``preview``), the message in the place of its first tick."""
    series: dict[str, list] = {}
    for key, m in run:
        if isinstance(m, msg.Setpoint):
            series.setdefault(key, []).append(m)
    windows = {(key, sps[i].seq): msg.Setpoint.of_ticks(sps[i:i + preview])
               for key, sps in series.items() for i in range(0, len(sps), preview)}
    return [(key, windows[(key, m.seq)] if isinstance(m, msg.Setpoint) else m) for key, m in run
            if not isinstance(m, msg.Setpoint) or (key, m.seq) in windows]


def test_setpoints_with_a_preview_become_the_same_columns():
    run = synthetic_run(CONFIG)
    five = previewed(run)
    assert sum(isinstance(m, msg.Setpoint) for _, m in five) == CONFIG.K * 12
    cols = []
    for stream in (run, five):
        model = LogModel(CONFIG, derived_every=1)
        for key, m in stream:
            model.add(key, m)
        cols.append(collect(model))
    assert cols[0].keys() == cols[1].keys()
    for entity in cols[0]:
        for a, b in zip(rows_of(cols[0][entity]), rows_of(cols[1][entity])):
            if isinstance(a, list):
                assert a == b, entity
            else:
                np.testing.assert_array_equal(a, b, err_msg=str(entity))  # NaN equals NaN here


def test_messages_become_columns_on_message_timelines():
    run = synthetic_run(CONFIG)
    model = LogModel(CONFIG, derived_every=1)
    for key, m in run:
        model.add(key, m)
    cols = collect(model)
    layouts = CONFIG.layouts()
    for k in range(CONFIG.K):
        sps = [m for key, m in run if key == KEYS.setpoint(k)]
        mes = [m for key, m in run if key == KEYS.measured(k)]
        ticks, times, rho = rows_of(cols[(f"seg/{k}/setpoint", "scalars")])
        assert ticks.tolist() == [m.seq for m in sps]
        np.testing.assert_array_equal(times, [m.t for m in sps])
        np.testing.assert_array_equal(rho, [m.rho for m in sps])
        _, _, q_d = rows_of(cols[(f"seg/{k}/setpoint/joints", "scalars")])
        np.testing.assert_allclose(q_d, layouts[k].decode(np.array([m.rho for m in sps])))
        _, _, v_d = rows_of(cols[(f"seg/{k}/setpoint/joints/velocity", "scalars")])
        np.testing.assert_allclose(v_d, layouts[k].decode(np.array([m.rho_dot for m in sps])))
        _, _, bend = rows_of(cols[(f"seg/{k}/measured/bending", "scalars")])
        rho_m = np.array([m.rho for m in mes])
        np.testing.assert_allclose(bend[:, 0], np.hypot(*rho_m.T) / layouts[k].d_ref)
        phi_min = 3.0 * CONFIG.sim.noise / layouts[k].d_ref
        theta = np.arctan2(rho_m[:, 1], rho_m[:, 0])
        np.testing.assert_allclose(bend[:, 1], np.where(bend[:, 0] < phi_min, np.nan, theta))
        assert np.isnan(bend[0, 1]) and not np.isnan(bend[-1, 1])  # straight at the start: theta undefined
        et, _, err = rows_of(cols[(f"seg/{k}/error", "scalars")])
        np.testing.assert_allclose(err[:, :2], np.array([m.rho for m in sps]) - rho_m)
        np.testing.assert_allclose(err[:, 2], np.hypot(err[:, 0], err[:, 1]))
        assert et.tolist() == list(range(len(sps)))
        jt, _, q_m = rows_of(cols[(f"seg/{k}/joints/measured", "scalars")])
        assert q_m.shape == (len(sps), CONFIG.segments[k].n)
        gt, _, goal = rows_of(cols[(f"seg/{k}/goal", "scalars")])
        assert gt.tolist() == [1]  # tick = round(t / dt) for a non-tick message
    # status: rates and missed deadlines per service instance; state changes only on change
    st, stime, rate = rows_of(cols[("status/controller/1", "scalars")])
    assert st.tolist() == [0, 10, 20, 30, 40, 50] and np.all(rate == 100.0)
    _, _, states = rows_of(cols[("status/controller/1", "state")])
    assert states == [msg.State.WAITING, msg.State.RUNNING]
    _, _, missed = rows_of(cols[("missed/sim", "scalars")])
    assert missed[:, 0].tolist() == [0, 0, 1, 1, 2, 2]
    et, _, text = rows_of(cols[("errors/encoder/2", "text")])
    assert et.tolist() == [30] and "expected 5 joint values" in text[0]
    # plan: sampled on every 5th tick of the move and at its end, on both timelines
    pt, ptimes, planned = rows_of(cols[("plan/seg/0", "scalars")])
    assert pt.tolist() == list(range(2, 52, 5)) + [52]
    np.testing.assert_allclose(ptimes, pt * CONFIG.sim.dt)
    sp0 = {m.seq: m.rho for key, m in run if key == KEYS.setpoint(0)}
    np.testing.assert_allclose(planned[pt < 60], [sp0[t] for t in pt[pt < 60]], atol=1e-15)
    # the 3D poses: one row per tick, all segments
    rt, _, poses = rows_of(cols[("robot/measured", "robot")])
    assert rt.tolist() == list(range(60)) and poses.shape == (60, CONFIG.K, 2)
    for k in range(CONFIG.K):
        np.testing.assert_array_equal(poses[:, k], [m.rho for key, m in run if key == KEYS.measured(k)])


def test_duplicates_are_dropped_and_open_loop_is_a_pt1():
    run = synthetic_run(CONFIG, ticks=30)
    model2 = LogModel(CONFIG, derived_every=1)
    for key, m in run:
        model2.add(key, m)
        model2.add(key, m)  # lockstep re-publish: same seq twice in a row
    assert model2.duplicates == len(run)
    cols = collect(model2)
    _, _, q_d = rows_of(cols[("seg/0/setpoint/joints", "scalars")])
    _, _, ol = rows_of(cols[("seg/0/setpoint/joints/open_loop", "scalars")])
    alpha = math.exp(-CONFIG.sim.dt / CONFIG.sim.tau)
    np.testing.assert_allclose(ol[0], q_d[0])
    np.testing.assert_allclose(ol[1:], q_d[:-1] + (ol[:-1] - q_d[:-1]) * alpha, atol=1e-15)


def test_derived_quantities_are_written_on_every_nth_tick_and_the_streams_on_every_tick():
    run = synthetic_run(CONFIG)
    every, full = LogModel(CONFIG), LogModel(CONFIG, derived_every=1)
    assert every.derived_every == DERIVED_EVERY == 5
    for key, m in run:
        every.add(key, m)
        full.add(key, m)
    a, b = collect(every), collect(full)
    for name in ("seg/1/setpoint", "seg/1/measured", "seg/1/error", "seg/1/joints/measured"):
        assert rows_of(a[(name, "scalars")])[0].tolist() == rows_of(b[(name, "scalars")])[0].tolist()
    for leaf in ("setpoint/rho_dot", "setpoint/bending", "setpoint/joints", "setpoint/joints/open_loop",
                 "measured/bending"):
        ta, _, va = rows_of(a[(f"seg/1/{leaf}", "scalars")])
        tb, _, vb = rows_of(b[(f"seg/1/{leaf}", "scalars")])
        assert ta.tolist() == [t for t in tb.tolist() if t % 5 == 0] and len(ta) < len(tb)
        np.testing.assert_array_equal(va, vb[tb % 5 == 0])  # the same values (the model steps every tick)


def test_robot_poses_wait_for_every_segment_and_carry_forward():
    model = LogModel(CONFIG)
    K = CONFIG.K
    for k in range(K):
        model.add(KEYS.measured(k), msg.Clarke(seq=0, t=0.0, rho=(0.001 * k, 0.0)))
    for k in range(K - 1):  # tick 1 is incomplete: segment K-1 has not arrived yet
        model.add(KEYS.measured(k), msg.Clarke(seq=1, t=0.01, rho=(0.002, 0.0)))
    poses = [c for c in model.take() if c.entity == "robot/measured"]
    assert [c.ticks.tolist() for c in poses] == [[0]]
    for k in range(K):  # tick 2 complete: tick 1 goes out too, carrying segment K-1 from tick 0
        model.add(KEYS.measured(k), msg.Clarke(seq=2, t=0.02, rho=(0.003, 0.0)))
    (c,) = [c for c in model.take() if c.entity == "robot/measured"]
    assert c.ticks.tolist() == [1, 2]
    assert c.data["rho"][0, K - 1, 0] == pytest.approx(0.001 * (K - 1))
    model.add(KEYS.measured(0), msg.Clarke(seq=3, t=0.03, rho=(0.004, 0.0)))
    assert not [c for c in model.take() if c.entity == "robot/measured"]
    (c,) = [c for c in model.take(final=True) if c.entity == "robot/measured"]
    assert c.ticks.tolist() == [3]


def test_entity_tree_lists_every_segment():
    tree = entity_tree(CONFIG)
    for k in range(CONFIG.K):
        assert f"demo/seg/{k}/setpoint/joints/open_loop" in tree
        assert f"demo/robot/measured/tip/{k}" in tree


# ------------------------------------------------------------------------------------ writer + .rrd

def test_writer_produces_a_readable_recording(tmp_path):
    """Strict mode: every archetype and column is valid; what was added is what is read back."""
    import rerun as rr
    from rerun.chunk import RrdReader

    from services.logger.service import RerunWriter
    from services.logger.blueprint import blueprint

    config = mixed_config()
    rr.set_strict_mode(True)
    path = tmp_path / "unit.rrd"
    rec = rr.RecordingStream("clarkeflow", recording_id="unit-test")
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=blueprint(config, "demo"))
    model = LogModel(config)
    writer = RerunWriter(rec, config, "demo")
    writer.write_static()
    run = synthetic_run(config)
    for i, (key, m) in enumerate(run):
        model.add(key, m)
        if i % 97 == 0:
            writer.write(model.take())
    writer.write(model.take(final=True))
    rec.flush(timeout_sec=5.0)
    rec.disconnect()

    reader = RrdReader(str(path))
    assert [r.recording_id for r in reader.recordings()] == ["unit-test"]
    assert reader.blueprints()
    chunks = reader.stream().to_chunks()
    temporal = {}
    for c in chunks:
        if not c.is_static:
            temporal.setdefault(c.entity_path, []).append(c)
    expected = [f"/{p}" for p, what in entity_tree(config).items() if "static" not in what]
    missing = [p for p in expected if p not in temporal]
    assert not missing
    for c in temporal["/demo/seg/1/joints/measured"]:
        assert set(c.timeline_names) == {"tick", "sim_time"}
    # the final tendons have the real joint count of every segment
    (last,) = [c for c in temporal["/demo/robot/measured/tendons"]][-1:]
    strips = last.to_record_batch().column("LineStrips3D:strips").to_pylist()[-1]
    assert len(strips) == sum(s.n for s in config.segments)
    assert all(len(s) == RobotShape.from_config(config).disks + 1 for s in strips)


def test_robot_every_n_ticks_keeps_the_last_pose():
    run = synthetic_run(CONFIG, ticks=25)
    model = LogModel(CONFIG, robot_every=10)
    for key, m in run:
        model.add(key, m)
    rt, _, poses = rows_of(collect(model)[("robot/measured", "robot")])
    assert rt.tolist() == [0, 10, 20, 24]
    np.testing.assert_array_equal(poses[-1, 2], [m.rho for key, m in run if key == KEYS.measured(2)][-1])


def test_keys_of_unknown_segments_and_huge_plans_are_harmless():
    model = LogModel(CONFIG)
    assert not model.add("clarke/demo/seg/9/measured", msg.Clarke(seq=1, t=0.01, rho=(0.0, 0.0)))
    assert not model.add("clarke/demo/seg/x/measured", msg.Clarke(seq=1, t=0.01, rho=(0.0, 0.0)))
    assert model.ignored == 2
    huge = msg.Plan(seq=1, t=0.0, t0=0.0, T=1e7, mode=msg.PlanMode.PAPER,
                    segments=tuple(msg.PlanSegment(start=(0.0, 0.0), goal=(0.001, 0.0), T_own=1e7)
                                   for _ in range(CONFIG.K)))
    assert model.add(KEYS.plan, huge)
    (c,) = [c for c in model.take(final=True) if c.entity == "plan/seg/0"]
    assert len(c) <= 20_000 and c.ticks[-1] == round(1e7 / CONFIG.sim.dt)


def test_a_replaced_plan_is_drawn_up_to_the_switch_and_the_new_one_from_there():
    from common.trajectory import plan, replan, motion_state
    from common.wire.messages import trajectory_of
    model = LogModel(CONFIG)
    dt, K = CONFIG.sim.dt, CONFIG.K
    layouts = CONFIG.layouts()
    goals = np.array([[0.006 * math.cos(k), 0.006 * math.sin(k)] for k in range(K)])
    T, trajs = plan(np.zeros((K, 2)), goals, layouts, 0.01, 0.01)
    first = msg.Plan(seq=1, t=0.0, t0=0.0, T=T, mode="paper", goal_seq=1,
                     segments=tuple(msg.PlanSegment(start=(0.0, 0.0), goal=tuple(g), T_own=T) for g in goals))
    model.add(KEYS.plan, first)
    for i in range(21):
        model.add(KEYS.clock, msg.Tick(seq=i, t=i * dt, dt=dt))
    early = model.take()  # up to the newest tick (20): what ran so far
    assert max(c.ticks.max() for c in early if c.entity == "plan/seg/0") == 20
    t_switch = 20 * dt
    rows = [motion_state(tr, t_switch) for tr in trajs]
    state = [np.array([r[i] for r in rows]) for i in range(4)]
    r = replan(state[0], -goals, layouts, 0.01, 0.01, *state[1:], t0=t_switch)
    second = msg.Plan(seq=2, t=t_switch, t0=t_switch, T=r.T, mode="paper", goal_seq=2, replaces=1, segments=tuple(
        msg.PlanSegment(start=tuple(m.start), goal=tuple(m.goal), T_own=float(own), start_rho_dot=tuple(m.rho_dot),
                        start_rho_ddot=tuple(m.rho_ddot), start_rho_dddot=tuple(m.rho_dddot), T_brake=m.T_brake,
                        T_ramp=m.T_ramp) for m, own in zip(r.motions, r.T_own)))
    model.add(KEYS.plan, second)
    cols = {}
    for c in early + model.take(final=True):
        cols.setdefault((c.entity, c.kind), []).append(c)
    ticks, times, planned = rows_of(cols[("plan/seg/0", "scalars")])
    assert np.all(np.diff(ticks) > 0) and np.all(np.diff(ticks) <= PLAN_EVERY) and ticks[0] == 0, \
        "a sample every PLAN_EVERY ticks (and at each plan's end), no tick twice"
    assert ticks[-1] == int(math.ceil(second.t_end / dt - 1e-9))
    np.testing.assert_allclose(planned[ticks < 20], trajs[0].sample(times[ticks < 20])[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(planned[ticks >= 20], trajectory_of(second, second.segments[0]).sample(
        times[ticks >= 20])[0], rtol=0, atol=1e-15)
    _, _, text = rows_of(cols[("plan", "text")])
    assert "replaces plan 1 mid-move" in text[-1]
