"""services.tools.summary: the demo's checks on what the recorder holds (a recording stand-in)."""

from __future__ import annotations

import collections

from common.wire import messages as msg
from common.wire.config import load_config
from services.tools.summary import summarize
from tests.integration.harness import DEMO_CONFIG


class Recording:
    """What :func:`summarize` reads of a :class:`services.tools.recorder.Recorder`: clock ticks only."""

    def __init__(self, ticks: list[int]) -> None:
        self.data = collections.defaultdict(list)
        self.data[("clock", None)] = [msg.Tick(seq=k, t=0.01 * k) for k in ticks]
        self.invalid, self.invalid_foreign, self.foreign = [], [], collections.Counter()

    def get(self, kind: str, segment: int | None = None, services_only: bool = False) -> list:
        return self.data[(kind, segment)]

    def latest_status(self, service: str, segment: int | None = None) -> None:
        return None


def summary_of(ticks: list[int]) -> dict:
    return summarize(Recording(ticks), load_config(DEMO_CONFIG), mode=msg.ClockMode.LOCKSTEP, seed=1, moves=1,
                     wall_time_s=1.0, processes=[], missed=0)


def test_a_recording_that_lacks_ticks_of_the_clock_fails_the_demo():
    whole, holey = summary_of(list(range(10))), summary_of([0, 1, 2, 3, 4, 6, 7, 8, 9])
    assert whole["checks"]["recording_complete"] and whole["recorded_ticks_missing"] == 0
    assert not holey["checks"]["recording_complete"] and holey["recorded_ticks_missing"] == 1
    assert not holey["ok"]
