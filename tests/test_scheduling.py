"""common.runtime.scheduling: what each role asks for from the [realtime] settings."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest

from common.runtime.scheduling import Scheduling
from common.wire.config import load_config
from tests.integration.harness import DEMO_CONFIG, ROOT

CONFIG = load_config(DEMO_CONFIG)


def with_realtime(**values) -> object:
    return dataclasses.replace(CONFIG, realtime=dataclasses.replace(CONFIG.realtime, **values))


def test_the_chain_runs_real_time_once_the_clock_is_known_to_be_realtime():
    r = CONFIG.realtime
    chain = Scheduling.from_config(CONFIG, "chain")
    assert (chain.policy, chain.priority, chain.cpus, chain.mlockall) == (r.policy, r.priority, tuple(r.cpus), r.mlockall)
    assert chain.realtime_only  # applied at the first realtime Tick, never in lockstep


def test_policy_other_has_no_priority_and_is_applied_at_once():
    other = Scheduling.from_config(with_realtime(policy="other"), "chain")
    assert (other.policy, other.priority, other.realtime_only) == ("other", 0, False)


def test_observers_are_niced_and_unknown_roles_are_refused():
    observer = Scheduling.from_config(CONFIG, "observer")
    assert (observer.policy, observer.nice) == ("other", CONFIG.realtime.observer_nice)
    with pytest.raises(ValueError, match="observer"):
        Scheduling.from_config(CONFIG, "router")


RENICE_PROBE = """
import json, os, threading
from common.runtime.scheduling import Scheduling, apply_scheduling, renice, _threads
assert not apply_scheduling(Scheduling.observer(10)).warning
started = threading.Event()
threading.Thread(target=lambda: (started.set(), threading.Event().wait(5)), daemon=True).start()
started.wait()
before = sorted({os.getpriority(os.PRIO_PROCESS, t) for t in _threads()})
why = renice(0)
after = sorted({os.getpriority(os.PRIO_PROCESS, t) for t in _threads()})
print(json.dumps([before, after, why]))
"""


def test_renice_sets_every_thread_or_says_why_not():
    """An observer's stop runs at nice 0 (``Node.default_priority``): every thread, the ones started
    after the observer's nice included; without the right to raise a priority, all stay and the
    reason is given."""
    out = subprocess.run([sys.executable, "-c", RENICE_PROBE], capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout
    before, after, why = json.loads(out)
    assert before == [10]
    assert (after, why) == ([0], "") or (after == [10] and "Permission denied" in why), (after, why)
