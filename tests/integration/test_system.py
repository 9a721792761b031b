"""Issue 3, "What must be shown": the real router and the real service processes, checked on the bus.

- ``test_lockstep_run_checked_on_the_bus``: every contract key carries valid messages, desired joint
  velocity/acceleration within v_max/a_max, synchronised end, final tracking error below the noise,
  every joint command on the manifold, the latest Plan reaches a late joiner, every process exits 0
  and none is left running.
- ``test_demo_summary`` / ``test_lockstep_demo_is_deterministic``: ``run_demo`` (what ``clarkeflow demo
  --lockstep`` runs) writes a summary.json with the issue's fields whose checks hold; two runs with
  one seed give identical per-segment figures.
- ``test_shuffled_start``: services started one by one in a shuffled order still complete a move.
- ``test_trajectory_restart_mid_move`` / ``test_controller_restart_mid_move``: the trajectory
  generator (a controller) SIGTERMed mid-move and started again: the run ends at the goal, with
  outputs bit-identical to an undisturbed run.
- ``test_bad_input_on_every_subscribed_key``: garbage, wrong version, NaN, wrong length, off-manifold
  joints, out-of-range goal on every key a service subscribes to: an Error from the subscriber on
  ``@errors``, no crash, and the run's outputs bit-identical to an undisturbed run.
"""

from __future__ import annotations

import json
import math
import random
import time
from pathlib import Path

import msgpack
import pytest

from common.wire import messages as msg
from common.runtime.node import alive_services
from common.wire.keys import Keys
from common.trajectory import PointToPoint
from services.tools.demo import run_demo
from services.tools.launcher import default_launch_path
from services.tools.recorder import Recorder
from tests.integration.harness import DEMO_CONFIG, Services, wait_until
from tests.integration.system import (CONFIG, DT, INJECTED_SEQ, K, NOISE, RUN_TIMEOUT_S, ErrorLog,
                                      assert_same_streams, check_run, planner_done, process,
                                      processes_connected_to, router, run_end, start_planner_first,
                                      stop_and_check_all, streams)

pytestmark = pytest.mark.integration
KEYS = Keys("demo")
LAYOUT = CONFIG.segments[0].layout()


def pack(m) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def expected_services() -> set[str]:
    return {"sim", "trajectory", "planner"} | {f"{s}/{k}" for s in ("encoder", "controller") for k in range(K)}


# ---------------------------------------------------------------- an undisturbed reference run

@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Per-tick streams of one undisturbed deterministic lockstep run (2 moves)."""
    d = tmp_path_factory.mktemp("reference")
    with router(d) as ep, Recorder(ep) as rec:
        s = Services(ep, d)
        try:
            start_planner_first(s, rec, ("--moves", "2"))
            wait_until(lambda: planner_done(rec), RUN_TIMEOUT_S, what="reference run done")
        finally:
            stop_and_check_all(s, ep)
        rec.wait_quiet(0.3, timeout=5.0)
        figures = check_run(rec, moves=2)
        return {"streams": streams(rec, run_end(rec)), "plans": rec.get("plan"), "figures": figures}


# ---------------------------------------------------------------- (a) the lockstep run

def test_lockstep_run_checked_on_the_bus(services, recorder, session, endpoint):
    services.start_system(lockstep=True)
    services.start("encoder", "--external", segment=3)
    wait_until(lambda: recorder.get("plan"), RUN_TIMEOUT_S, what="the first plan")
    # keys nobody publishes in a trajectory-only run: a no-op source switch and an external stream
    for k in range(K):
        session.put(KEYS.source(k), msg.encode(msg.Source(source=msg.SetpointSource.TRAJECTORY)))
    layout = {"psi": list(LAYOUT.psi), "d": list(LAYOUT.d)}
    for i in range(5):
        q = LAYOUT.decode([1e-3 * i, 0.0])
        session.put(KEYS.joints_external(3), msg.encode(msg.Joints(seq=i, t=0.01 * i, q=tuple(q.tolist()),
                                                                   layout=layout)))
    wait_until(lambda: planner_done(recorder), RUN_TIMEOUT_S, what="planner done")
    alive = alive_services(session, KEYS, timeout=2.0)
    assert expected_services() | {"external/3"} <= alive, alive

    # a late joiner gets the latest Plan (latched)
    replies = [r.ok for r in session.get(KEYS.plan, timeout=5.0) if r.ok is not None]
    assert replies, "no latched Plan for a late joiner"
    late = msg.decode(msg.Plan, replies[0].payload.to_bytes())
    assert late == recorder.get("plan")[-1]

    stop_and_check_all(services, endpoint)
    recorder.wait_quiet(0.3, timeout=5.0)
    assert not recorder.invalid, recorder.invalid[:5]
    present = {("clock", None), ("plan", None)}
    present |= {(kind, k) for k in range(K) for kind in
                ("goal", "setpoint", "source", "measured", "command", "joints/command", "joints/measured")}
    present |= {("joints/external", 3), ("external/setpoint", 3)}
    missing = [where for where in sorted(present, key=str) if not recorder.get(*where)]
    assert not missing, f"contract keys without messages: {missing}"
    for name in expected_services():
        service, _, seg = name.partition("/")
        st = recorder.latest_status(service, int(seg) if seg else None)
        assert st is not None and st.service == service, name
    errors = [(k, e.reason) for k in [None, *range(K)] for e in recorder.get("@errors", k)]
    unexpected = [e for e in errors if "lockstep tick" not in e[1]]  # a loaded machine may stall a tick
    assert not unexpected, unexpected
    figures = check_run(recorder)
    clock = sorted({m.seq for m in recorder.get("clock")})
    assert len(clock) >= 0.99 * (clock[-1] + 1)
    sim = recorder.latest_status("sim")
    assert sim.missed == 0 and sim.detail["mode"] == msg.ClockMode.LOCKSTEP
    print(json.dumps({"lockstep_latency_ms": sim.detail.get("latency_ms"), **figures}, indent=1))


# ---------------------------------------------------------------- (a) + (e) the demo

@pytest.fixture(scope="module")
def demo_runs(tmp_path_factory):
    """Two ``run_demo`` lockstep runs with the default seed (what ``clarkeflow demo --lockstep`` does):
    the first without the logger (the summary from the demo's recorder), the second with it (from
    the logger's message log)."""
    out = []
    for i in range(2):
        d = tmp_path_factory.mktemp(f"demo{i}")
        summary = run_demo(str(DEMO_CONFIG), d, lockstep=True, seed=None, moves=None,
                           launch_path=str(default_launch_path()), rrd=i == 1, timeout_s=RUN_TIMEOUT_S, quiet=True)
        assert json.loads((d / "summary.json").read_text()) == json.loads(json.dumps(summary))
        out.append(summary)
    return out


def test_demo_summary(demo_runs):
    s = demo_runs[0]
    assert s["ok"] is True, {k: v for k, v in s["checks"].items() if not v}
    for field in ("ok", "mode", "segments", "n", "moves", "seed", "sim_time_s", "wall_time_s", "ticks",
                  "missed_deadlines", "v_max", "a_max", "max_constraint_residual", "processes", "per_segment"):
        assert field in s, field
    assert (s["mode"], s["segments"], s["n"], s["moves"], s["seed"]) == (msg.ClockMode.LOCKSTEP, 4, 5, 1, CONFIG.planner.seed)
    assert (s["v_max"], s["a_max"]) == (0.01, 0.01)
    assert s["missed_deadlines"] == 0 and s["max_constraint_residual"] <= 1e-9
    assert s["ticks"] >= 0.99 * round(s["sim_time_s"] / DT) and s["wall_time_s"] > 0
    # lockstep: the chain keeps the default policy (real-time scheduling is for realtime runs only)
    assert s["chain_scheduling"] == {name: "other" for name in ["sim", "trajectory"] + [
        f"{n}/{k}" for k in range(K) for n in ("encoder", "controller")]}
    assert s["late_setpoint_ticks"] == {f"controller/{k}": 0 for k in range(K)}  # lockstep: each waits for its own
    assert s["late_setpoint_at"] == {f"controller/{k}": [] for k in range(K)}
    assert s["machine"]["cpus"] >= 1 and len(s["machine"]["load_avg_1min"]) == 2
    assert s["machine"]["steal_percent"] is None or s["machine"]["steal_percent"] >= 0.0
    services = {(p["service"], p["segment"]) for p in s["processes"]}
    assert services == {(n, None) for n in ("sim", "trajectory", "planner", "router")} | \
        {(n, k) for n in ("encoder", "controller") for k in range(K)}
    for p in s["processes"]:
        assert p["exit"] == 0 and isinstance(p["pid"], int)
        assert not Path(f"/proc/{p['pid']}").exists() or \
            Path(f"/proc/{p['pid']}/stat").read_text().rsplit(")", 1)[-1].split()[0] == "Z", p
    assert len(s["per_segment"]) == 4
    T = {p["T"] for p in s["per_segment"]}
    assert len(T) == 1 and T.pop() > 0
    for p in s["per_segment"]:
        for field in ("T", "max_joint_vel_desired", "max_joint_acc_desired", "final_error_clarke",
                      "final_error_joint", "rmse_tracking_clarke"):
            assert isinstance(p[field], float) and math.isfinite(p[field]), (field, p)
        assert p["max_joint_vel_desired"] <= 0.01 * (1 + 1e-9) and p["max_joint_acc_desired"] <= 0.01 * (1 + 1e-9)
        assert p["final_error_clarke"] < NOISE and p["final_error_joint"] < NOISE
        assert p["rmse_tracking_clarke"] < 10 * NOISE


def test_lockstep_demo_is_deterministic(demo_runs):
    """Same seed, same figures, whichever observer the summary is made from."""
    a, b = demo_runs
    assert (out := Path(b["recording"]).with_name("messages.msgpack")).stat().st_size > 0, out
    assert a["per_segment"] == b["per_segment"]
    assert a["checks"] == b["checks"]


# ---------------------------------------------------------------- (b) shuffled start

CHAIN = ["sim", "trajectory", "planner"] + [f"{s}-{k}" for s in ("encoder", "controller") for k in range(K)]


def shuffled(seed: int) -> list[str]:
    order = list(CHAIN)
    random.Random(seed).shuffle(order)
    return order


@pytest.mark.parametrize("order", [shuffled(31), ["planner", "controller-2", "sim", "encoder-0", "controller-0",
                                                  "encoder-3", "controller-1", "encoder-2", "controller-3",
                                                  "encoder-1", "trajectory"]],
                         ids=["seeded-shuffle", "planner-first-trajectory-last"])
def test_shuffled_start(services, recorder, endpoint, order):
    gaps = random.Random(7).uniform
    for name in order:
        service, _, seg = name.partition("-")
        args = ("--lockstep",) if service == "sim" else ()
        services.start(service, *args, segment=int(seg) if seg else None)
        time.sleep(gaps(0.02, 0.3))  # the scenario itself: services appear one by one
    wait_until(lambda: planner_done(recorder), RUN_TIMEOUT_S, what="planner done")
    stop_and_check_all(services, endpoint)
    recorder.wait_quiet(0.3, timeout=5.0)
    assert not recorder.invalid
    check_run(recorder)


# ---------------------------------------------------------------- (c) restart mid-move

def clock_at_least(rec: Recorder, t: float) -> bool:
    c = rec.latest("clock")
    return c is not None and c.t >= t


def restart_mid_move(services, recorder, endpoint, name: str, segment: int | None, fraction: float):
    """A lockstep move; SIGTERM ``name`` at ``fraction`` of it (it must exit 0), start it again, finish."""
    start_planner_first(services, recorder, ("--moves", "1"))
    plan = wait_until(lambda: recorder.latest("plan"), RUN_TIMEOUT_S, what="the plan")
    wait_until(lambda: clock_at_least(recorder, plan.t0 + fraction * plan.T), RUN_TIMEOUT_S,
               what=f"{fraction} of the move")
    victim = name if segment is None else f"{name}-{segment}"
    assert services.stop(process(services, victim)) == 0
    services.start(name, segment=segment)
    wait_until(lambda: planner_done(recorder), RUN_TIMEOUT_S, what="planner done")
    stop_and_check_all(services, endpoint)
    recorder.wait_quiet(0.3, timeout=5.0)
    assert not recorder.invalid
    check_run(recorder)
    return plan


def test_trajectory_restart_mid_move(services, recorder, endpoint, reference):
    plan = restart_mid_move(services, recorder, endpoint, "trajectory", None, 1 / 3)
    assert {(p.seq, p.goal_seq, p.t0, p.T) for p in recorder.get("plan")} == {(plan.seq, 1, plan.t0, plan.T)}, \
        "the restarted trajectory generator continued the plan instead of planning again"
    for k in range(K):  # no setpoint jump: every setpoint is the plan's trajectory at that tick
        traj = PointToPoint(plan.segments[k].start, plan.segments[k].goal, plan.T, plan.t0)
        for sp in recorder.get("setpoint", k):
            pos, vel, acc = traj.sample(sp.t)
            assert sp.rho == tuple(pos) and sp.rho_dot == tuple(vel), (k, sp.seq)
    end = run_end(recorder)
    assert assert_same_streams(streams(recorder, end), reference["streams"], end, "trajectory restart") > 0


def test_controller_restart_mid_move(services, recorder, endpoint, reference):
    """The control law is stateless and a restarted controller joins the planned motion: no trace."""
    restart_mid_move(services, recorder, endpoint, "controller", 2, 1 / 2)
    end = run_end(recorder)
    assert assert_same_streams(streams(recorder, end), reference["streams"], end, "controller restart") > 0


# ---------------------------------------------------------------- (d) bad input

def joints_wire(q, seq=INJECTED_SEQ, **extra):
    return {**msg.Joints(seq=seq, t=0.0, q=tuple(float(x) for x in q)).to_wire(), **extra}


GOOD_Q = LAYOUT.decode([1e-3, 0.0]).tolist()
OFF_MANIFOLD_Q = [2e-3] * 5  # sum != 0: 4.5 mm from the manifold
CLARKE = msg.Clarke(seq=INJECTED_SEQ, t=0.0, rho=(1e-3, 0.0)).to_wire()
SETPOINT = msg.Setpoint(seq=INJECTED_SEQ, t=0.0).to_wire()
TICK = msg.Tick(seq=INJECTED_SEQ, t=0.0, dt=0.01).to_wire()
PLAN = msg.Plan(seq=99, t=0.0, t0=0.0, T=1.0, mode=msg.PlanMode.PAPER, goal_seq=99,
                segments=(msg.PlanSegment((0.0, 0.0), (0.0, 0.0), 1.0),) * K).to_wire()
GARBAGE = b"\x00\xffnot msgpack"
SEG = 1


def cases():
    """(key, payload, [(reporter, reason substring)]) for every subscribed key of the chain."""
    ctrl = f"controller/{SEG}"
    v2 = lambda w: pack({**w, "v": 2})  # noqa: E731
    c = []
    # sim: joints/command
    key = KEYS.joints_command(SEG)
    c += [(key, GARBAGE, [("sim", "not msgpack")]), (key, v2(joints_wire(GOOD_Q)), [("sim", "version")]),
          (key, pack(joints_wire([0.0, math.nan, 0.0, 0.0, 0.0])), [("sim", "finite")]),
          # valid messages on a key controller/1 owns: a second live publisher's (common.runtime.owners)
          (key, pack(joints_wire([0.0] * 4)), [("sim", "second publisher")]),
          (key, pack(joints_wire(OFF_MANIFOLD_Q)), [("sim", "second publisher")]),
          (KEYS.joints_command(9), pack(joints_wire(GOOD_Q)), [("sim", "no segment 9")])]
    # encoder: joints/measured
    key = KEYS.joints_measured(SEG)
    enc = f"encoder/{SEG}"
    c += [(key, GARBAGE, [(enc, "not msgpack")]), (key, v2(joints_wire(GOOD_Q)), [(enc, "version")]),
          (key, pack(joints_wire([math.inf, 0.0, 0.0, 0.0, 0.0])), [(enc, "finite")]),
          (key, pack(joints_wire([0.0] * 6)), [(enc, "second publisher")]),  # the sim owns the key
          (key, pack(joints_wire(OFF_MANIFOLD_Q)), [(enc, "second publisher")])]
    # external encoder: joints/external
    key = KEYS.joints_external(SEG)
    ext = f"external/{SEG}"
    layout = {"psi": list(LAYOUT.psi), "d": list(LAYOUT.d)}
    c += [(key, GARBAGE, [(ext, "")]), (key, v2(joints_wire(GOOD_Q, layout=layout)), [(ext, "version")]),
          (key, pack(joints_wire([math.nan] * 5, layout=layout)), [(ext, "")]),
          (key, pack(joints_wire([0.0] * 4, layout=layout)), [(ext, "")]),
          (key, pack(joints_wire(OFF_MANIFOLD_Q, layout=layout)), [(ext, "")])]
    # controller: measured, setpoint, external/setpoint, source
    for key, wire in ((KEYS.measured(SEG), CLARKE), (KEYS.setpoint(SEG), SETPOINT),
                      (KEYS.external_setpoint(SEG), SETPOINT)):
        c += [(key, GARBAGE, [(ctrl, "not msgpack")]), (key, v2(wire), [(ctrl, "version")]),
              (key, pack({**wire, "rho": [math.nan, 0.0]}), [(ctrl, "finite")]),
              (key, pack({**wire, "rho": [0.0, 0.0, 0.0]}), [(ctrl, "expected 2 values")])]
    key = KEYS.source(SEG)
    c += [(key, GARBAGE, [(ctrl, "not msgpack")]), (key, pack({"v": 2, "source": "external"}), [(ctrl, "version")]),
          (key, pack({"v": 1, "source": "joystick"}), [(ctrl, "joystick")])]
    # the clock: the trajectory generator (encoders and controllers drop it after the first Tick)
    on_clock = ["trajectory"]
    key = KEYS.clock
    c += [(key, GARBAGE, [(r, "not msgpack") for r in on_clock]),
          (key, v2(TICK), [(r, "version") for r in on_clock]),
          (key, pack({**TICK, "dt": math.nan}), [(r, "finite") for r in on_clock])]
    # trajectory and planner: goal and plan
    both = ["trajectory", "planner"]
    key = KEYS.goal(SEG)
    c += [(key, GARBAGE, [(r, "not msgpack") for r in both]), (key, v2(CLARKE), [(r, "version") for r in both]),
          (key, pack({**CLARKE, "rho": [math.nan, 0.0]}), [(r, "finite") for r in both]),
          (key, pack({**CLARKE, "rho": [0.0]}), [(r, "expected 2 values") for r in both]),
          (key, pack({**CLARKE, "seq": INJECTED_SEQ, "rho": [0.05, 0.0]}), [(r, "exceeds phi_max") for r in both])]
    key = KEYS.plan
    c += [(key, GARBAGE, [(r, "not msgpack") for r in both]), (key, v2(PLAN), [(r, "version") for r in both]),
          (key, pack({**PLAN, "T": math.inf}), [(r, "finite") for r in both]),
          (key, pack({**PLAN, "segments": [{"start": [0.0], "goal": [0.0, 0.0], "T_own": 1.0}]}),
           [(r, "expected 2 values") for r in both])]
    return c


def test_bad_input_on_every_subscribed_key(services, recorder, session, endpoint, reference):
    errors = ErrorLog(session)
    services.start("encoder", "--external", segment=SEG)
    start_planner_first(services, recorder, ("--moves", "2"))
    plan = wait_until(lambda: recorder.latest("plan"), RUN_TIMEOUT_S, what="the first plan")
    wait_until(lambda: clock_at_least(recorder, plan.t0 + plan.T / 4), RUN_TIMEOUT_S, what="mid-move")
    sent = cases()
    for key, payload, _ in sent:
        session.put(key, payload)
        time.sleep(0.01)  # stay below the 20 Errors/s budget of each reporter
    t_after = recorder.latest("clock").t
    for key, _, expected in sent:
        for reporter, reason in expected:
            wait_until(lambda: errors.find(reporter, key, reason), 30,
                       what=f"an Error from {reporter} on {key} containing {reason!r}")
    assert not errors.invalid
    wait_until(lambda: planner_done(recorder), RUN_TIMEOUT_S, what="planner done")
    assert all(p.poll() is None for _, p in services.procs), "a service died"
    assert recorder.latest("clock").t > t_after, "the run did not go on"
    for st in (recorder.latest_status("controller", SEG), recorder.latest_status("sim")):
        assert st.detail.get("errors_suppressed", 0) == 0, st
    stop_and_check_all(services, endpoint)
    recorder.wait_quiet(0.3, timeout=5.0)
    check_run(recorder, moves=2)
    end = run_end(recorder)
    assert end == pytest.approx(run_end_of(reference))
    n = assert_same_streams(streams(recorder, end), reference["streams"], end, "bad input vs undisturbed")
    assert n > 0
    errors.close()


def run_end_of(reference) -> float:
    return reference["plans"][-1].t_end + CONFIG.planner.settle_s


# ---------------------------------------------------------------- clarkeflow up

def test_up_runs_the_chain_and_stops_it_cleanly(services, recorder, endpoint, tmp_path):
    """``clarkeflow up --lockstep``: every service its own process, alive, supervised; SIGTERM stops all."""
    launch = tmp_path / "launch.toml"
    launch.write_text("\n".join(f'[[service]]\nname = "{n}"' for n in
                                ("sim", "encoder", "controller", "trajectory", "planner")) + "\n")
    up = services.start("up", "--lockstep", "--launch", str(launch))
    wait_until(lambda: planner_done(recorder), RUN_TIMEOUT_S, what="planner done")
    launcher = recorder.latest_status("launcher")
    assert launcher is not None and launcher.state == msg.State.RUNNING
    children = {p["name"]: p["pid"] for p in launcher.detail["processes"]}
    assert set(children) == expected_services() and all(children.values()), children
    assert up.poll() is None
    assert services.stop(up) == 0
    assert not processes_connected_to(endpoint), "children of clarkeflow up left running"
    recorder.wait_quiet(0.3, timeout=5.0)
    assert not recorder.invalid
    check_run(recorder)


def up_lockstep_run(d: Path, seed: int) -> dict:
    """One ``clarkeflow up --lockstep --seed S --moves 1`` run (logger included) on its own router."""
    d.mkdir()
    launch = d / "launch.toml"
    launch.write_text("\n".join(f'[[service]]\nname = "{n}"' for n in
                                ("sim", "encoder", "controller", "trajectory", "planner")) +
                      f'\n[[service]]\nname = "logger"\nargs = ["--rrd", "{d / "up.rrd"}"]\n')
    with router(d) as ep, Recorder(ep) as rec:
        s = Services(ep, d)
        try:
            up = s.start("up", "--lockstep", "--launch", str(launch), "--seed", str(seed), "--moves", "1")
            wait_until(lambda: planner_done(rec), RUN_TIMEOUT_S, what="planner done")
            assert up.poll() is None
        finally:
            stop_and_check_all(s, ep)
        rec.wait_quiet(0.3, timeout=5.0)
        assert not rec.invalid
        check_run(rec)
        log = s.log("up")
        order = [log.index(f"[up] started {what}") for what in ("logger;", "planner;", f"{2 * K + 4} processes")]
        assert order == sorted(order), log
        return {"streams": streams(rec, run_end(rec)), "plans": rec.get("plan"),
                "goals": [rec.get("goal", k)[-1] for k in range(K)]}


def test_up_lockstep_is_deterministic(tmp_path):
    """``clarkeflow up`` starts the logger, then the planner until its goals are out, then the chain:
    two lockstep runs with one seed plan the move at tick 0 and agree bit for bit on every tick."""
    a, b = (up_lockstep_run(tmp_path / name, seed=4) for name in ("a", "b"))
    for run in (a, b):
        assert [(p.goal_seq, p.t0) for p in run["plans"]] == [(1, 0.0)], run["plans"]
    assert [g.rho for g in a["goals"]] == [g.rho for g in b["goals"]]
    end = a["plans"][-1].t_end + CONFIG.planner.settle_s
    assert assert_same_streams(a["streams"], b["streams"], end, "two clarkeflow up --lockstep runs") > 0
