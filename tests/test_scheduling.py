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


def test_the_chain_runs_at_the_priority_and_the_trajectory_one_below():
    r = CONFIG.realtime
    chain, preview = Scheduling.from_config(CONFIG, "chain"), Scheduling.from_config(CONFIG, "preview")
    assert (chain.policy, chain.priority) == (r.policy, r.priority)
    assert (preview.policy, preview.priority) == (r.policy, r.priority - 1)
    assert chain.realtime_only and preview.realtime_only  # both wait for a realtime clock
    assert (preview.cpus, preview.mlockall) == (chain.cpus, chain.mlockall)


def test_priority_one_has_nothing_below_it_and_other_has_no_priority():
    assert Scheduling.from_config(with_realtime(priority=1), "preview").priority == 1
    other = Scheduling.from_config(with_realtime(policy="other"), "preview")
    assert (other.policy, other.priority, other.realtime_only) == ("other", 0, False)


def test_observers_are_niced_and_unknown_roles_are_refused():
    observer = Scheduling.from_config(CONFIG, "observer")
    assert (observer.policy, observer.nice) == ("other", CONFIG.realtime.observer_nice)
    with pytest.raises(ValueError, match="preview"):
        Scheduling.from_config(CONFIG, "router")
