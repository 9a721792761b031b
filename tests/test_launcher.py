"""Tests for services.tools.launcher without Zenoh: descriptor validation, per-segment expansion,
``clarkeflow up --check``, and the supervisor's restart/stop logic on stand-in processes."""

import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from common.wire.config import ConfigError
from services.tools import launcher
from services.tools.launcher import ProcessSpec, Supervisor, load_launch, parse_launch

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "deploy" / "launch.toml"
DEMO = ROOT / "deploy" / "demo.toml"


def entries(*services, **defaults):
    raw = {"service": [dict(s) for s in services]}
    if defaults:
        raw["defaults"] = defaults
    return raw


def test_deploy_launch_toml_expands_per_segment():
    specs = load_launch(LAUNCH, 4)
    names = [s.name for s in specs]
    assert names[:1] == ["sim"]
    for k in range(4):
        assert f"encoder/{k}" in names and f"controller/{k}" in names
    assert {"trajectory", "planner"} <= set(names)
    assert len(names) == len(set(names))
    assert all(s.host == "local" and s.restart == "on-failure" for s in specs)


def test_per_segment_expansion_follows_K_and_lists():
    raw = entries({"name": "encoder"}, {"name": "controller", "segments": [0, 2]}, {"name": "sim"})
    specs = parse_launch(raw, 3)
    assert [s.name for s in specs] == ["encoder/0", "encoder/1", "encoder/2", "controller/0", "controller/2", "sim"]
    assert [s.segment for s in specs] == [0, 1, 2, 0, 2, None]


def test_defaults_and_entry_overrides():
    raw = entries({"name": "sim", "restart": "never", "connect": ["tcp/10.0.0.2:7447"], "host": "hal"},
                  {"name": "planner", "args": ["--moves", "3"]},
                  restart="always", max_restarts=2, backoff_s=0.25, host="ctl")
    sim, planner = parse_launch(raw, 4)
    assert (sim.restart, sim.host, sim.connect, sim.max_restarts) == ("never", "hal", ("tcp/10.0.0.2:7447",), 2)
    assert (planner.restart, planner.host, planner.args, planner.backoff_s) == ("always", "ctl", ("--moves", "3"), 0.25)


def test_watchdog_s_defaults_to_five_heartbeat_timeouts_except_for_the_sim_and_0_turns_it_off():
    sim, planner, logger = parse_launch(entries({"name": "sim"}, {"name": "planner", "watchdog_s": 0},
                                                {"name": "logger", "watchdog_s": 7}), 4)
    assert sim.watchdog_s == 0.0  # a restarted sim halts: only its own entry arms the watchdog
    assert (planner.watchdog_s, logger.watchdog_s) == (0.0, 7.0)
    assert parse_launch(entries({"name": "sim", "watchdog_s": 3}), 4)[0].watchdog_s == 3.0
    assert parse_launch(entries({"name": "sim"}, {"name": "logger"}, watchdog_s=1.5), 4)[1].watchdog_s == 1.5
    assert {s.name: s.watchdog_s for s in load_launch(LAUNCH, 4)}["trajectory"] == launcher.WATCHDOG_S \
        == 5 * launcher.HEARTBEAT_TIMEOUT_S == 5.0


def test_external_encoder_is_its_own_instance():
    raw = entries({"name": "encoder"}, {"name": "encoder", "external": True, "segments": [1]})
    specs = parse_launch(raw, 2)
    assert [s.alive_name for s in specs] == ["encoder/0", "encoder/1", "external/1"]
    assert specs[-1].args == ("--external",)


@pytest.mark.parametrize("raw,expected", [
    ({"services": []}, r"unknown table\(s\) \['services'\]"),
    ({"defaults": {"retry": 1}}, r"\[defaults\] unknown key\(s\) \['retry'\]"),
    ({"defaults": 3}, r"\[defaults\] must be a table"),
    ({"service": {"name": "sim"}}, "array of tables"),
    ({"service": ["sim"]}, "array of tables"),
    (entries({"name": "sim", "color": "red"}), r"#1 unknown key\(s\) \['color'\]"),
    (entries({"name": "simulator"}), "name: 'simulator' is not one of"),
    (entries({"segments": "all"}), "name: None is not one of"),
    (entries({"name": "sim", "restart": "sometimes"}), "restart: 'sometimes' is not one of"),
    (entries({"name": "sim", "max_restarts": -1}), "max_restarts: expected an int >= 0"),
    (entries({"name": "sim", "max_restarts": True}), "max_restarts: expected an int >= 0"),
    (entries({"name": "sim", "backoff_s": -0.5}), "backoff_s: expected a number >= 0"),
    (entries({"name": "sim", "backoff_s": "1"}), "backoff_s: expected a number >= 0"),
    (entries({"name": "sim", "watchdog_s": -1}), r"watchdog_s: expected a number >= 0 \(0 = off\)"),
    (entries({"name": "sim", "watchdog_s": "2"}), "watchdog_s: expected a number >= 0"),
    (entries({"name": "sim", "watchdog_s": float("inf")}), "watchdog_s: expected a number >= 0"),
    (entries({"name": "sim", "args": "--lockstep"}), "args: expected a list of strings"),
    (entries({"name": "sim", "args": [1]}), "args: expected a list of strings"),
    (entries({"name": "sim", "connect": "tcp/127.0.0.1:7447"}), "connect: expected a list of strings"),
    (entries({"name": "sim", "host": ""}), "host: expected a non-empty string"),
    (entries({"name": "sim", "segments": [0]}), "segments: sim is one process for the whole robot"),
    (entries({"name": "encoder", "segments": [0, 4]}), r"segments: expected \"all\" or a list of indices in 0..3"),
    (entries({"name": "encoder", "segments": "some"}), "segments: expected"),
    (entries({"name": "encoder", "segments": [True]}), "segments: expected"),
    (entries({"name": "controller", "external": True}), "only an encoder can be external"),
    (entries({"name": "encoder", "external": "yes"}), "external: expected true or false"),
    (entries({"name": "sim"}, {"name": "sim"}), r"service\(s\) \['sim'\] listed twice"),
    (entries({"name": "encoder"}, {"name": "encoder", "segments": [2]}), r"\['encoder/2'\] listed twice"),
])
def test_invalid_descriptors(raw, expected):
    with pytest.raises(ConfigError, match=expected) as e:
        parse_launch(raw, 4, "x.toml")
    assert str(e.value).startswith("x.toml")


def test_load_launch_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such launch descriptor"):
        load_launch(tmp_path / "none.toml", 4)
    bad = tmp_path / "bad.toml"
    bad.write_text("[[service]\nname = 'sim'\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_launch(bad, 4)


def test_command_line_is_what_a_user_types():
    spec = ProcessSpec("controller", 2, args=("--foo",), connect=("tcp/127.0.0.1:9",))
    cmd = spec.command("deploy/demo.toml", "arm")
    assert cmd[:3] == [sys.executable, "-m", "services.cli"]
    assert cmd[3:] == ["controller", "--config", "deploy/demo.toml", "--segment", "2",
                       "--connect", "tcp/127.0.0.1:9", "--robot", "arm", "--foo"]


def write_launch(tmp_path, text: str) -> Path:
    p = tmp_path / "launch.toml"
    p.write_text(text)
    return p


def run_check(*args):
    return subprocess.run([sys.executable, "-m", "services.cli", "up", "--check", "--config", str(DEMO), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_check_prints_one_command_per_process(tmp_path):
    lt = write_launch(tmp_path, '[[service]]\nname = "sim"\n[[service]]\nname = "encoder"\n'
                                '[[service]]\nname = "controller"\nsegments = [1]\nhost = "other"\n'
                                '[[service]]\nname = "planner"\nargs = ["--moves", "2"]\n')
    r = run_check("--launch", str(lt), "--lockstep", "--connect", "tcp/127.0.0.1:17447")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    ep = "--connect tcp/127.0.0.1:17447"
    assert lines == [f"clarkeflow sim --config {DEMO} {ep} --lockstep"] + \
        [f"clarkeflow encoder --config {DEMO} --segment {k} {ep}" for k in range(4)] + \
        [f"clarkeflow planner --config {DEMO} {ep} --moves 2"]
    assert "valid: 6 process(es) on host 'local'" in r.stderr
    r = run_check("--launch", str(lt), "--host", "other")
    assert r.returncode == 0 and r.stdout.splitlines() == [f"clarkeflow controller --config {DEMO} --segment 1"]


def test_check_rejects_a_bad_descriptor_with_status_2(tmp_path):
    lt = write_launch(tmp_path, '[[service]]\nname = "sim"\nrestart = "maybe"\n')
    r = run_check("--launch", str(lt))
    assert r.returncode == 2 and "restart: 'maybe' is not one of" in r.stderr and not r.stdout


def test_check_rejects_a_bad_config_with_status_2(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[sim]\ndt = -1.0\n")
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--check", "--config", str(cfg)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "[sim] dt: impossible value" in r.stderr


def test_check_reports_services_that_are_not_installed(tmp_path, monkeypatch, capsys):
    from services import cli
    lt = write_launch(tmp_path, '[[service]]\nname = "sim"\n[[service]]\nname = "planner"\n')
    assert launcher.main(["--check", "--config", str(DEMO), "--launch", str(lt)]) == 0
    monkeypatch.setitem(cli.COMMANDS, "planner", ("services.no_such_module", "missing"))
    with pytest.raises(SystemExit) as e:
        launcher.main(["--check", "--config", str(DEMO), "--launch", str(lt)])
    assert e.value.code == 2
    assert "service(s) ['planner'] are not installed" in capsys.readouterr().err


# ---------------------------------------------------------------- supervisor on stand-in processes

class FakeSpec(ProcessSpec):
    """Runs a tiny Python script instead of a service (it leaves SIGINT/SIGTERM as they are)."""

    unblocks_signals = False

    def command(self, config_path, robot):  # noqa: D401 - same signature as ProcessSpec.command
        return [sys.executable, "-c", *self.args]  # the script, then its sys.argv[1:]


def fake(name, script, *argv, **kw):
    return FakeSpec(service=name, segment=None, args=(script, *argv), **kw)


SLEEP_TERM_0 = ("import signal, sys, time\n"
                "from common.runtime.stop_deadline import dump_stacks_on_signal\n"
                "signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))\n"
                "dump_stacks_on_signal()  # as every service's Node does before it has a token\n"
                "print('ready', flush=True)\n"
                "time.sleep(60)\n")


def wait(pred, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_supervisor_restarts_a_crash_with_backoff_and_reports_it():
    lines = []
    sup = Supervisor([fake("crasher", "import sys; sys.exit(3)", restart="on-failure", max_restarts=2,
                           backoff_s=0.01)], "unused.toml", log=lines.append)
    sup.start_all()
    proc = sup.procs[0]
    try:
        wait(lambda: (sup.poll() or True) and proc.given_up)
    finally:
        sup.stop_all(grace_s=2.0)
    assert proc.restarts == 2 and proc.exits == [3, 3, 3] and len(proc.pids) == 3
    assert any("exited with 3; restart in" in ln for ln in lines)
    assert any("exited with 3; not restarted" in ln for ln in lines)
    assert [r["exit"] for r in sup.report()] == [3, 3, 3]


def test_supervisor_does_not_restart_a_clean_exit_on_failure_policy():
    sup = Supervisor([fake("oneshot", "pass", restart="on-failure", backoff_s=0.0)], "unused.toml",
                     log=lambda text: None)
    sup.start_all()
    wait(lambda: (sup.poll() or True) and sup.procs[0].given_up)
    sup.stop_all(grace_s=1.0)
    assert sup.procs[0].exits == [0] and sup.procs[0].restarts == 0


def test_supervisor_stops_the_logger_once_everything_else_has_exited(tmp_path):
    """The logger is stopped last: it records the others' last messages and writes its footer with the
    machine to itself. A slow stopper (0.5 s) must have exited before the logger gets its SIGTERM."""
    slow = ("import signal, sys, time\n"
            "def stop(*a):\n    time.sleep(0.5)\n    open(sys.argv[1], 'w').write(repr(time.time()))\n    sys.exit(0)\n"
            "signal.signal(signal.SIGTERM, stop)\nprint('ready', flush=True)\ntime.sleep(60)\n")
    logger = ("import signal, sys, time\n"
              "def stop(*a):\n    open(sys.argv[1], 'w').write(repr(time.time()))\n    sys.exit(0)\n"
              "signal.signal(signal.SIGTERM, stop)\nprint('ready', flush=True)\ntime.sleep(60)\n")
    sup = Supervisor([fake("logger", logger, str(tmp_path / "logger")),
                      fake("sim", SLEEP_TERM_0), fake("encoder", slow, str(tmp_path / "encoder"))],
                     "unused.toml", log=lambda text: None, stdout=subprocess.PIPE)
    sup.start_all()
    for proc in sup.procs:
        assert proc.popen.stdout.readline().strip() == b"ready"
    sup.stop_all(grace_s=5.0, order=("sim",))
    assert {r["service"]: r["exit"] for r in sup.report()} == {"logger": 0, "sim": 0, "encoder": 0}
    encoder_exit, logger_stop = (float((tmp_path / name).read_text()) for name in ("encoder", "logger"))
    assert logger_stop > encoder_exit, (encoder_exit, logger_stop)
    for proc in sup.procs:
        if proc.popen is not None and proc.popen.stdout:
            proc.popen.stdout.close()


def test_supervisor_stops_everything_sigkills_the_stubborn_once_it_showed_where_it_hung():
    """A process that ignores its SIGTERM is SIGKILLed after the grace, and first writes every
    thread's stack to its log (the supervisor's DUMP_SIGNAL; the stack shows the script's sleep)."""
    stubborn = ("import signal, time\nfrom common.runtime.stop_deadline import dump_stacks_on_signal\n"
                "signal.signal(signal.SIGTERM, signal.SIG_IGN)\ndump_stacks_on_signal()\n"
                "print('ready', flush=True)\ntime.sleep(60)\n")
    lines = []
    sup = Supervisor([fake("polite", SLEEP_TERM_0), fake("stubborn", stubborn)], "unused.toml",
                     log=lines.append, stdout=subprocess.PIPE)
    sup.start_all()
    for proc in sup.procs:  # both have set up their SIGTERM handling
        assert proc.popen.stdout.readline().strip() == b"ready"
    stubborn_err = sup.procs[1].popen.stderr  # the fake children write stdout and stderr to two pipes
    sup.stop_all(grace_s=0.5, order=("polite",))
    for proc in sup.procs:
        proc_pid = proc.pids[0]
        assert proc.popen is None or proc.popen.poll() is not None, f"{proc.spec.name} (pid {proc_pid}) left running"
    codes = {r["service"]: r["exit"] for r in sup.report()}
    assert codes == {"polite": 0, "stubborn": -9}
    assert any("ignored SIGTERM" in ln and "its stacks, then SIGKILL" in ln for ln in lines)
    stubborn_log = stubborn_err.read().decode()
    stubborn_err.close()
    assert "most recent call first" in stubborn_log and 'File "<string>", line 6 in <module>' in stubborn_log, \
        stubborn_log
    for proc in sup.procs:
        if proc.popen is not None and proc.popen.stdout:
            proc.popen.stdout.close()


class Silent:
    """A stand-in for the supervisor's PeerHealth: every process silent for 100 s."""

    def silent_s(self, name, now):
        return 100.0


@pytest.mark.parametrize("stopped", [False, True])
def test_the_watchdog_kills_a_frozen_process_once_it_showed_where_it_hung_unless_it_is_stopped(stopped):
    """A frozen process that can still run (its main thread blocked, the GIL held) writes its stacks
    before the watchdog's SIGKILL; a stopped one (SIGSTOP) cannot, and is killed at once."""
    frozen = ("import time\nfrom common.runtime.stop_deadline import dump_stacks_on_signal\n"
              "dump_stacks_on_signal()\nprint('ready', flush=True)\ntime.sleep(60)\n")
    sup = Supervisor([fake("frozen", frozen, watchdog_s=0.1)], "unused.toml", log=lambda text: None,
                     stdout=subprocess.PIPE)
    sup.health = Silent()
    sup.start_all()
    proc = sup.procs[0]
    try:
        assert proc.popen.stdout.readline().strip() == b"ready"
        if stopped:
            os.kill(proc.popen.pid, signal.SIGSTOP)
            wait(lambda: launcher.process_stopped(proc.popen.pid))
        err, pid = proc.popen.stderr, proc.popen.pid
        time.sleep(0.2)  # past watchdog_s since the start
        events, t0 = [], time.monotonic()
        sup._watchdog(proc, time.monotonic(), time.monotonic() - 100.0, events)
        took = time.monotonic() - t0
        assert proc.popen.returncode == -signal.SIGKILL and proc.watchdog_kills == 1
        log = err.read().decode()
        err.close()
        proc.popen.stdout.close()
    finally:
        sup.stop_all(grace_s=1.0)
    assert len(events) == 1 and f"frozen (pid {pid}) sent no Status" in events[0], events
    if stopped:
        assert events[0].endswith("): SIGKILL") and took < launcher.DUMP_WAIT_S and "most recent call" not in log
    else:
        assert events[0].endswith("): its stacks (in its log), then SIGKILL"), events
        assert "most recent call first" in log and 'File "<string>", line 5 in <module>' in log, log


def test_process_stopped_reads_the_state_of_a_process():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert not launcher.process_stopped(child.pid)
        os.kill(child.pid, signal.SIGSTOP)
        wait(lambda: launcher.process_stopped(child.pid))
        os.kill(child.pid, signal.SIGCONT)
        wait(lambda: not launcher.process_stopped(child.pid))
    finally:
        child.kill()
        child.wait()
    assert not launcher.process_stopped(child.pid)  # gone


def test_children_die_with_the_launcher(tmp_path):
    """PR_SET_PDEATHSIG: a child of a SIGKILLed launcher gets SIGTERM (no orphans)."""
    pidfile = tmp_path / "child.pid"
    script = (
        "import subprocess, sys, time\n"
        "from services.tools.launcher import _die_with_parent\n"
        f"c = subprocess.Popen([sys.executable, '-c', {SLEEP_TERM_0!r}], preexec_fn=_die_with_parent)\n"
        f"open({str(pidfile)!r}, 'w').write(str(c.pid))\n"
        "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT)
    try:
        wait(lambda: pidfile.exists() and pidfile.read_text())
        child = int(pidfile.read_text())
        parent.kill()
        parent.wait(10)
        wait(lambda: not _alive(child), timeout=10)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_deploy_launch_toml_parses_as_toml():
    raw = tomllib.loads(LAUNCH.read_text())
    assert set(raw) <= {"defaults", "service"}
    assert launcher.SERVICES


# ---------------------------------------------------------------- start order (logger, planner, the rest)

def test_start_stages_logger_then_planner_then_the_rest():
    specs = parse_launch(entries({"name": "sim"}, {"name": "encoder"}, {"name": "planner"},
                                 {"name": "trajectory"}, {"name": "logger"}), 2)
    stages = launcher.start_stages([launcher.Proc(s) for s in specs])
    assert [(stage, [p.spec.name for p in procs]) for stage, procs in stages] == [
        ("logger", ["logger"]), ("planner", ["planner"]),
        (None, ["sim", "encoder/0", "encoder/1", "trajectory"])]
    no_gates = launcher.start_stages([launcher.Proc(s) for s in parse_launch(entries({"name": "sim"}), 2)])
    assert [(stage, [p.spec.name for p in procs]) for stage, procs in no_gates] == [(None, ["sim"])]
    assert launcher.start_stages([]) == []


def ordered_supervisor(planner_script=SLEEP_TERM_0, **planner_kw):
    return Supervisor([fake("sim", SLEEP_TERM_0), fake("planner", planner_script, **planner_kw),
                       fake("trajectory", SLEEP_TERM_0), fake("logger", SLEEP_TERM_0)],
                      "unused.toml", log=lambda text: None)


def started(sup):
    return {p.spec.service for p in sup.procs if p.pids}


def test_start_in_stages_waits_for_each_gate_before_the_next():
    sup = ordered_supervisor()
    seen = []

    def ready(stage, procs):
        seen.append((stage, started(sup)))
        return sum(s == stage for s, _ in seen) >= 3  # ready on the third look

    try:
        assert sup.start_in_stages(ready, timeout=10.0) is True
        assert seen == [("logger", {"logger"})] * 3 + [("planner", {"logger", "planner"})] * 3
        assert started(sup) == {"sim", "planner", "trajectory", "logger"}
    finally:
        sup.stop_all(grace_s=2.0)


def test_start_in_stages_times_out_with_a_clear_error_and_starts_nothing_more():
    sup = ordered_supervisor()
    try:
        with pytest.raises(RuntimeError, match=r"planner: not ready after 0.2 s \(waiting until the first goal set "
                                               r"is out\): the rest not started"):
            sup.start_in_stages(lambda stage, procs: stage == "logger", timeout=0.2)
        assert started(sup) == {"logger", "planner"}
    finally:
        sup.stop_all(grace_s=2.0)


def test_start_in_stages_fails_fast_when_a_gated_process_exits_for_good():
    sup = ordered_supervisor("import sys; sys.exit(4)", restart="never")
    t0 = time.monotonic()
    try:
        with pytest.raises(RuntimeError, match="planner exited and is not restarted before the first goal set"):
            sup.start_in_stages(lambda stage, procs: stage == "logger", timeout=30.0)
        assert time.monotonic() - t0 < 15.0 and started(sup) == {"logger", "planner"}
    finally:
        sup.stop_all(grace_s=2.0)
    assert sup.procs[1].exits == [4]


def test_start_in_stages_stops_waiting_when_the_launcher_is_stopped():
    sup = ordered_supervisor()
    try:
        assert sup.start_in_stages(lambda stage, procs: False, timeout=30.0, running=lambda: False) is False
        assert started(sup) == {"logger"}
    finally:
        sup.stop_all(grace_s=2.0)


def test_up_passes_seed_and_moves_on_to_the_planner(tmp_path):
    lt = write_launch(tmp_path, '[[service]]\nname = "sim"\n[[service]]\nname = "planner"\nargs = ["--moves", "2"]\n')
    r = run_check("--launch", str(lt), "--seed", "7", "--moves", "1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [f"clarkeflow sim --config {DEMO}",
                                     f"clarkeflow planner --config {DEMO} --moves 2 --seed 7 --moves 1"]


# ---------------------------------------------------------------- watchdog (heartbeats stood in for)

class SilentHealth:
    """Stands in for PeerHealth: every named peer has been silent for ``silent`` s."""

    def __init__(self, silent):
        self.silent = silent

    def silent_s(self, name, now=None):
        return self.silent.get(name)


class Info:
    def __init__(self, routers):
        self.routers = routers

    def routers_zid(self):
        return self.routers

    def peers_zid(self):
        return []


class LinkedSession:
    """Stands in for the watching session: linked to a router (``routers``) or not."""

    def __init__(self, linked=True):
        self.info = Info(["router"] if linked else [])


def armed(sup, silent, linked=True, linked_for=60.0):
    """Give ``sup`` a stand-in watch: these silences, a session linked for ``linked_for`` s."""
    sup.health, sup._session = SilentHealth(silent), LinkedSession(linked)
    sup._linked_since = time.monotonic() - linked_for if linked else None


def test_watchdog_sigkills_a_silent_process_and_restarts_it_under_its_policy():
    lines = []
    sup = Supervisor([fake("frozen", SLEEP_TERM_0, watchdog_s=1.0, backoff_s=0.0),
                      fake("beating", SLEEP_TERM_0, watchdog_s=1.0),  # heard: the supervisor hears
                      fake("unwatched", SLEEP_TERM_0, watchdog_s=0.0),
                      fake("never", SLEEP_TERM_0, watchdog_s=1.0, restart="never")], "unused.toml", log=lines.append,
                     stdout=subprocess.PIPE)
    sup.start_all()
    frozen, beating, unwatched, never = sup.procs
    pipes = [pipe for p in sup.procs for pipe in (p.popen.stdout, p.popen.stderr)]
    try:
        for pipe in pipes[::2]:  # running, as a process with a token is (its stack dump handler installed)
            assert pipe.readline().strip() == b"ready"
        for proc in sup.procs:  # pretend every process started long ago
            proc.started_at[-1] -= 10.0
        armed(sup, {"frozen": 3.0, "beating": 0.5, "unwatched": 30.0, "never": 3.0})
        sup.poll()
        assert frozen.exits == [-9] and frozen.watchdog_kills == 1 and frozen.restarts == 0
        assert never.exits == [-9] and never.given_up
        assert beating.exits == [] and unwatched.exits == [] and beating.popen.poll() is None
        wait(lambda: (sup.poll() or True) and frozen.restarts == 1)
        pipes += [frozen.popen.stdout, frozen.popen.stderr]
        first_pid = frozen.pids[0]
        # the restarted process inherits the stale silence, but its own age bounds it: not killed again
        sup.poll()
        assert frozen.watchdog_kills == 1 and frozen.popen.poll() is None and frozen.pids[1] != first_pid
        detail = sup.status_detail()
        assert detail["watchdog_kills"] == 2
        assert [e["name"] for e in detail["watchdog"]] == ["frozen", "never"]
        assert detail["watchdog"][0]["pid"] == first_pid and detail["watchdog"][0]["silent_s"] == 3.0
        rows = {r["name"]: r for r in detail["processes"]}
        assert rows["frozen"]["watchdog_kills"] == 1 and rows["frozen"]["restarts"] == 1
        assert rows["never"]["pid"] is None and rows["beating"]["watchdog_kills"] == 0
        assert any(f"watchdog: frozen (pid {first_pid}) sent no Status for 3.00 s (watchdog_s 1): "
                   f"its stacks (in its log), then SIGKILL" in ln for ln in lines), lines
    finally:
        sup.stop_all(grace_s=2.0)
        for pipe in pipes:
            pipe.close()
    assert sup.health is None


def test_watchdog_leaves_processes_alone_without_a_token_unlinked_and_while_stopping():
    sup = Supervisor([fake("starting", SLEEP_TERM_0, watchdog_s=0.5)], "unused.toml", log=lambda text: None)
    sup.start_all()
    try:
        sup.procs[0].started_at[-1] -= 10.0
        armed(sup, {})  # no token yet (still importing) or dead: silent_s is None
        sup.poll()
        assert sup.procs[0].exits == []
        armed(sup, {"starting": 30.0}, linked=False)  # our router is down: nobody can be heard
        sup.poll()
        assert sup.procs[0].exits == [] and sup._linked_since is None
        armed(sup, {"starting": 30.0})  # linked, but it hears none of its processes (starved itself)
        sup.poll()
        assert sup.procs[0].exits == [] and sup._linked_since is None
        sup.stopping = True
        sup.poll()
        assert sup.procs[0].exits == [] and sup.procs[0].popen.poll() is None
    finally:
        sup.stop_all(grace_s=2.0)
    assert sup.watchdog_kills == 0 and sup.procs[0].exits != [-9]
