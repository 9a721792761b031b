"""``clarkeflow demo``: the paper's four-segment demonstration, end to end, on one machine.

Starts an embedded Zenoh router on a free loopback port, every service of the launch descriptor
as its own process (supervised and started in order like ``clarkeflow up``), runs ``--moves``
point-to-point moves to goals sampled with the seed, stops everything, writes
``DIR/summary.json`` and ``DIR/demo.rrd`` and prints a short summary. Exit status 0 only when
every check in the summary holds. ``--lockstep`` makes the run deterministic for a seed.

The summary is computed from every message of the run: the logger's message log
(``DIR/messages.msgpack``), or, with ``--no-rrd`` (no logger), the demo's own recorder subscribed to
every stream. With the logger the demo itself follows only Status and the plan: one process, not
two, receives every stream.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from common.runtime.node import Node
from common.runtime.tls import SecureConfigError, check_identity, check_keystore
from common.wire.permissions import default_identity
from common.wire.config import BusSettings
from common.wire.config import ConfigError, default_config_path, load_config
from common.wire.messages import ClockMode, State
from services.tools.launcher import (SUPERVISOR_STOP_DEADLINE_S, ProcessSpec, Supervisor, default_launch_path,
                                     load_launch, secure_args)
from services.tools.host_cpu import STEAL_NOTE_PERCENT, HostMeter, speed_text
from services.tools.process_cpu import BUDGET_PERCENT, CpuMeter, budget_groups, role_of
from services.tools.recorder import MessageStore, Recorder
from services.tools.summary import summarize


MESSAGE_LOG = "messages.msgpack"
"""The logger's message log in the output directory (``clarkeflow logger --messages``): the summary's
source when the logger runs, so that only one process subscribes to every stream."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_router(config_path: str, endpoint: str, log_file, secure_dir: str | None = None,
                 realtime: bool = False) -> subprocess.Popen:
    """``clarkeflow router --listen endpoint`` (with ``--secure DIR``: on ``DIR/router.json5``;
    ``realtime``: at the chain's real-time scheduling, for a router the chain's traffic passes)."""
    from services.tools.launcher import _start_service
    secure = ["--secure", secure_dir] if secure_dir else []
    return subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--config", config_path,
                             "--listen", endpoint, *secure, *(["--realtime"] if realtime else [])],
                            stdin=subprocess.DEVNULL, stdout=log_file, stderr=log_file, preexec_fn=_start_service)


def wait_port(endpoint: str, timeout: float = 15.0) -> bool:
    """Wait until a ``tcp/host:port`` endpoint accepts connections."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def progress(rec: MessageStore, config, t_start: float) -> str:
    """The live line: sim time (the sim's Status), the move, the largest tracking error (the
    controllers' Status ``detail.error_m``)."""
    sim = rec.latest_status("sim")
    t = sim.t if sim else 0.0
    plan = rec.latest("plan")
    move = f"move {plan.goal_seq}, T = {plan.T:.2f} s" if plan else "waiting for the first plan"
    errs = [e for k in range(config.K) if (st := rec.latest_status("controller", k)) is not None
            and isinstance(e := (st.detail or {}).get("error_m"), float)]
    e = f"|e| max {max(errs) * 1e3:.3f} mm" if errs else ""
    return f"t = {t:6.2f} s  wall {time.monotonic() - t_start:5.1f} s  {move}  {e}"


def cpu_summary(meter: CpuMeter | None) -> dict | None:
    """The summary's ``cpu``: % of one core per process over the window of ``meter`` (stopped
    here), the chain's and the observers' sums and issue 11's budgets for them (judged by the
    reader: a budget of 100 Hz x 4 segments in realtime, not a check of the demo)."""
    if meter is None:
        return None
    percent = meter.stop()
    return {"window_s": round(meter.wall_s, 2), "percent": percent, **budget_groups(percent),
            "budget": dict(BUDGET_PERCENT)}


def logged_messages(out: Path, log_path: Path) -> MessageStore:
    """What the logger received over the run (its message log), once every process has stopped."""
    path = out / MESSAGE_LOG
    if not path.exists():
        raise RuntimeError(f"the logger left no message log at {path} (see {log_path})")
    return MessageStore.from_log(path)


def _window(by_tick: dict) -> str:
    """The ticks a steal window spans (``window_ticks``, :class:`~common.runtime.steal.StealWindows`), in words."""
    span = by_tick["window_ticks"]
    return "ticks k-1..k+1" if span == 3 else f"the {span} ticks around each"


def run_demo(config_path: str, out: Path, lockstep: bool, seed: int | None, moves: int | None,
             launch_path: str, rrd: bool = True, timeout_s: float = 600.0, quiet: bool = False,
             secure_dir: str | None = None) -> dict:
    """Run the demo; returns the summary (also written to ``out/summary.json``).

    With ``secure_dir`` (a keystore of ``clarkeflow secure init``) the router runs on its
    ``router.json5`` (mutual TLS, access control) and every process connects over TLS as a client
    with its own identity; the demo's own sessions are ``launcher`` and ``observer``.
    """
    config = load_config(config_path)
    mode = ClockMode.LOCKSTEP if lockstep else ClockMode.REALTIME
    if secure_dir:
        check_keystore(secure_dir, config.robot.name, config.K)
    seed = config.planner.seed if seed is None else seed
    moves = config.planner.moves if moves is None else moves
    if moves < 1:
        raise ConfigError("the demo needs --moves >= 1 (it ends after the last move)")
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"{'tls' if secure_dir else 'tcp'}/127.0.0.1:{free_port()}"
    log_path = out / "services.log"
    log_file = open(log_path, "w")
    specs = []
    for s in load_launch(launch_path, config.K):
        if s.host != "local" or (s.service == "logger" and not rrd):
            continue
        args = list(s.args)
        if s.service == "sim" and lockstep:
            args.append("--lockstep")
        if s.service == "planner":
            args += ["--seed", str(seed), "--moves", str(moves)]
        if s.service == "logger":  # the logger keeps every sample for the summary (MESSAGE_LOG)
            args += ["--rrd", str(out / "demo.rrd"), "--messages", str(out / MESSAGE_LOG)]
        spec = ProcessSpec(**{**s.__dict__, "args": tuple(args), "connect": (endpoint,)})
        if secure_dir:
            spec = replace(spec, args=spec.args + secure_args(spec, secure_dir))
        specs.append(spec)
    if secure_dir:  # every identity before anything starts: a clear error instead of a process that exits
        for name in ["router", "launcher", "observer"] + [default_identity(s.service, s.segment, "--external" in s.args)
                                                          for s in specs]:
            check_identity(secure_dir, name)
    t_start = time.monotonic()
    host = HostMeter(speed=True)
    say = (lambda text: None) if quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    # secure mode: every service is the router's client, so the chain's hops pass through it
    router = start_router(config_path, endpoint, log_file, secure_dir, realtime=bool(secure_dir) and not lockstep)
    sup = Supervisor(specs, config_path, log=lambda text: log_file.write(f"[up] {text}\n"),
                     stdout=log_file)
    processes = []
    try:
        if not wait_port(endpoint):
            raise RuntimeError(f"the router did not come up on {endpoint} (see {log_path})")
        # with the logger the recorder follows Status and the plan only (the logger's message log has
        # every stream for the summary), as the router's client; without it the recorder takes every
        # stream as a peer (direct links: the router relays none of them to it), unless secure mode
        # routes everything through the router
        with Recorder(endpoint, config.robot.name, mode="client" if secure_dir or rrd else "peer",
                      secure_dir=secure_dir, streams=not rrd) as rec, \
                Node("demo", BusSettings(mode="client", connect=(endpoint,), robot=config.robot.name,
                                         secure_dir=secure_dir, identity="launcher"),
                     handle_signals=True, watch_peers=False, stop_deadline_s=SUPERVISOR_STOP_DEADLINE_S) as node:
            sup.watch(node)  # the watchdog replaces a frozen service (launch key watchdog_s)
            try:  # the logger first (recording from tick 0), the planner until its first goals are out, the rest
                started = sup.start_ordered(node)
            except RuntimeError as e:
                raise RuntimeError(f"{e} (see {log_path})") from None
            if not started:
                raise RuntimeError("interrupted while starting the services")
            missing = sup.wait_alive(node, timeout=60.0)
            if missing:
                raise RuntimeError(f"services not alive after 60 s: {sorted(missing)} (see {log_path})")
            say(f"[demo] {len(specs)} services up on {endpoint} ({mode}), "
                f"{moves} move(s), seed {seed}")
            node.set_state(State.RUNNING)
            deadline = time.monotonic() + timeout_s
            cpu: CpuMeter | None = None  # from the first plan (the move) to the planner's done
            last_line = 0.0
            live = sys.stderr.isatty()  # one updating line on a terminal, a line every 2 s in a log
            while node.running:
                sup.poll()
                node.detail.update(sup.status_detail())
                if cpu is None and rec.latest("plan") is not None:
                    cpu = CpuMeter({**{p.spec.alive_name: p.popen.pid for p in sup.running()},
                                    "demo": os.getpid(), "router": router.pid}, threads=False)
                    cpu.start()
                status = rec.latest_status("planner")
                if status is not None and status.state == State.DONE:
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"demo did not finish within {timeout_s} s (see {log_path})")
                if not quiet and time.monotonic() - last_line > (0.5 if live else 2.0):
                    print(("\r" if live else "") + progress(rec, config, t_start), end="" if live else "\n",
                          file=sys.stderr, flush=True)
                    last_line = time.monotonic()
                time.sleep(0.05)
            if not quiet:
                print(("\r" if live else "") + progress(rec, config, t_start), file=sys.stderr, flush=True)
            cpu_figures = cpu_summary(cpu)
            sim_status = rec.latest_status("sim")
            sup.stop_all(order=("sim", "planner", "trajectory"))
            rec.wait_quiet(0.3, timeout=5.0)
            sim_status = rec.latest_status("sim") or sim_status
            missed = sim_status.missed if sim_status else 0
            processes = sup.report()
            wall = time.monotonic() - t_start
            summary = summarize(logged_messages(out, log_path) if rrd else rec, config, mode=mode, seed=seed,
                                moves=moves, wall_time_s=wall, processes=processes, missed=missed)
            sim_detail = (sim_status.detail or {}) if sim_status else {}
            summary["missed_at"] = sim_detail.get("missed_at", [])
            summary["late_commands"] = sim_detail.get("late_commands", [])
            summary["cpu"] = cpu_figures
            if "steal" in sim_detail:
                summary["steal_by_tick"] = sim_detail["steal"]
    finally:
        sup.stop_all()
        router.terminate()
        try:
            code = router.wait(5.0)
        except subprocess.TimeoutExpired:
            router.kill()
            code = router.wait()
        log_file.close()
    summary["processes"].append({"service": "router", "segment": None, "pid": router.pid, "exit": code,
                                 "restart": 0})
    summary["checks"]["processes_exited_0"] = all(r["exit"] == 0 for r in summary["processes"])
    summary["ok"] = all(summary["checks"].values())
    summary["machine"] = host.figures()
    summary["endpoint"] = endpoint
    summary["secure"] = bool(secure_dir)
    if rrd and (out / "demo.rrd").exists():
        summary["recording"] = str(out / "demo.rrd")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def print_summary(summary: dict, out: Path) -> None:
    print(f"clarkeflow demo: {'OK' if summary['ok'] else 'FAILED'}  ({summary['mode']}, {summary['segments']} segments "
          f"x n = {summary['n']}, {summary['moves']} move(s), seed {summary['seed']})")
    print(f"  sim time {summary['sim_time_s']:.2f} s in {summary['wall_time_s']:.1f} s wall, {summary['ticks']} ticks, "
          f"{summary['missed_deadlines']} missed deadlines")
    print(f"  {'seg':>3} {'T [s]':>7} {'max v_d':>9} {'max a_d':>9} {'final |e| [mm]':>15} {'rmse [mm]':>10}")
    for p in summary["per_segment"]:
        if p["T"] is None:
            print(f"  {p['segment']:>3}  no data")
            continue
        print(f"  {p['segment']:>3} {p['T']:7.3f} {p['max_joint_vel_desired']:9.5f} {p['max_joint_acc_desired']:9.5f} "
              f"{p['final_error_clarke'] * 1e3:15.5f} {p['rmse_tracking_clarke'] * 1e3:10.4f}")
    print(f"  limits v_max = {summary['v_max']} m/s, a_max = {summary['a_max']} m/s^2; "
          f"max constraint residual {summary['max_constraint_residual']:.2e} m")
    failed = [k for k, v in summary["checks"].items() if not v]
    if failed:
        print(f"  failed checks: {', '.join(failed)}")
    mach = summary.get("machine", {})
    if mach:
        load, steal = mach["load_avg_1min"], mach["steal_percent"]
        speed = speed_text(mach.get("speed_ns_per_op"))
        print(f"  machine: {mach['cpus']} CPUs, load {load[0]} -> {load[1]}, "
              f"host steal {'unknown' if steal is None else f'{steal} %'} of its CPU time"
              + (f", {speed}" if speed else ""))
        by_tick = summary.get("steal_by_tick")
        if summary["missed_deadlines"] and by_tick and by_tick["missed_ticks"]:
            print(f"  {by_tick['missed_ticks_with_steal']} of the {by_tick['missed_ticks']} ticks with a missed deadline "
                  f"had host steal around them ({_window(by_tick)}), against "
                  f"{100.0 * by_tick['ticks_with_steal'] / max(1, by_tick['ticks']):.1f} % of all ticks")
        late_setpoints = sum((summary.get("late_setpoint_ticks") or {}).values())
        if late_setpoints:
            print(f"  {late_setpoints} segment-tick(s) commanded before their setpoint arrived (the newest extrapolated; "
                  f"summary.json late_setpoint_ticks)")
        late = summary.get("late_commands") or []
        if late:
            total = sorted(c[2] for c in late)
            stamped = sorted(c[3] for c in late if c[3] is not None) or [math.nan]
            print(f"  {len(late)} late command(s) timed: {total[len(total) // 2]:.1f} ms (median) from the tick's "
                  f"measurement to the sim, {stamped[len(stamped) // 2]:.1f} ms of it until the controller published "
                  f"(max {total[-1]:.1f} / {stamped[-1]:.1f} ms; summary.json late_commands)")
        print_cpu(summary)
        if summary["missed_deadlines"] and (steal or 0.0) >= STEAL_NOTE_PERCENT:
            print(f"  the hypervisor took {steal} % of this machine's CPU time during the run: "
                  f"with that much taken, missed deadlines say more about the host than about the chain (README, Benchmarks)")
    print(f"  summary: {out / 'summary.json'}")
    if "recording" in summary:
        viewer = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
        print(f"  recording: {summary['recording']}   (view it with: {viewer} {summary['recording']})")


def print_cpu(summary: dict) -> None:
    """One line: the chain's and the observers' CPU over the move (per role), against issue 11's budgets."""
    cpu = summary.get("cpu")
    if not cpu or cpu.get("chain") is None:
        return
    roles: dict[str, list[float]] = {}
    for name, v in cpu["percent"].items():
        if name != "total":
            roles.setdefault(role_of(name), []).append(v)
    per = ", ".join(f"{role} {sum(vs):.1f}" + (f" ({len(vs)})" if len(vs) > 1 else "")
                    for role, vs in sorted(roles.items(), key=lambda kv: -sum(kv[1])))
    budget = (f" (budgets at 100 Hz x 4: {cpu['budget']['chain']:g} / {cpu['budget']['observers']:g})"
              if summary["mode"] == ClockMode.REALTIME else "")
    print(f"  CPU over the move, % of one core: chain {cpu['chain']:g}, observers {cpu['observers']:g}{budget}")
    print(f"    {per}")


def main(argv: list[str], prog: str = "clarkeflow demo") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(default_config_path()), help="system configuration TOML")
    p.add_argument("--launch", default=str(default_launch_path()), help="launch descriptor")
    p.add_argument("--lockstep", action="store_true", help="deterministic lockstep run")
    p.add_argument("--out", default="out", help="output directory (summary.json, demo.rrd, services.log)")
    p.add_argument("--seed", type=int, help="goal sampler seed (default [planner] seed)")
    p.add_argument("--moves", type=int, help="point-to-point moves (default [planner] moves = 1)")
    p.add_argument("--no-rrd", action="store_true", help="do not start the Rerun logger")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many wall seconds")
    p.add_argument("--secure", metavar="DIR",
                   help="secure mode: mutual TLS and access control with the keystore DIR (clarkeflow secure init)")
    args = p.parse_args(argv)
    out = Path(args.out)
    try:
        summary = run_demo(args.config, out, args.lockstep, args.seed, args.moves, args.launch,
                           rrd=not args.no_rrd, timeout_s=args.timeout, secure_dir=args.secure)
    except (ConfigError, RuntimeError, SecureConfigError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    print_summary(summary, out)
    return 0 if summary["ok"] else 1
