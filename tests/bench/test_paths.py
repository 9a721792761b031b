"""The per-piece instruction counter (services.tools.bench.paths): sane counts where the kernel allows it."""

import pytest

from services.tools.bench import paths


@pytest.fixture
def counter():
    try:
        c = paths.ThreadInstructions()
    except OSError as e:
        pytest.skip(f"no instruction counter here: {e}")
    yield c
    c.close()


def test_an_empty_call_costs_nothing_and_work_costs_in_proportion(counter):
    assert abs(counter.per_call(lambda: None, 2000)) < 100  # the loop's own cost is subtracted
    xs, ys = [0.5] * 100, [0.5] * 1000
    small = counter.per_call(lambda: sum(xs), 2000)
    large = counter.per_call(lambda: sum(ys), 2000)
    assert small > 500 and 4 < large / small < 11  # ten times the additions: up to ten times the count


def test_every_piece_of_the_path_is_counted(counter):
    figures = paths.run(calls=300)
    assert set(figures) >= {"decode Clarke", "Input: take a Clarke sample (decode, owner rule)",
                            "ControllerCore.command", "Sim.publish_tick (4 segments)"}
    assert all(k > 0.5 for k in figures.values()), figures  # thousands of instructions: every piece does work
    # a take is a decode and more (the sample's payload, the owner rule)
    assert figures["Input: take a Clarke sample (decode, owner rule)"] > figures["decode Clarke"]
