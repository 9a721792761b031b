"""common.runtime.scheduling: what each role asks for from the [realtime] settings."""

from __future__ import annotations

import dataclasses

import pytest

from common.runtime.scheduling import Scheduling
from common.wire.config import load_config
from tests.integration.harness import DEMO_CONFIG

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
