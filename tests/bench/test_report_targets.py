"""The bench report's targets (issue 11) from given figures: which are met, which are not, which are missing."""

from services.tools.bench.realtime import chain_cpu_percent
from services.tools.bench.report import missed_percent, table, targets


def realtime_row(rate: int, segments: int, ticks: int, missed: int, **extra) -> dict:
    return {"rate_hz": rate, "segments": segments, "ticks": ticks, "missed": missed, **extra}


def test_targets_judge_the_figures_given():
    report = {
        "realtime": [
            realtime_row(100, 4, 6000, 0, latency_ms={"p50": 1.0, "p99": 1.9, "max": 6.0},
                         cpu_percent={"sim": 12.0, "encoder/0": 4.0, "controller/0": 8.0, "trajectory": 5.0,
                                      "planner": 9.0, "router": 9.0, "total": 47.0}),
            realtime_row(250, 4, 7500, 2),
            realtime_row(500, 4, 15000, 300),
            realtime_row(1000, 1, 30000, 100),
        ],
        "lockstep": [{"segments": 4, "n": 5, "speedup": 8.5, "vs_minimal": 1.6}],
    }
    got = {t["target"]: (t["value"], t["met"]) for t in targets(report)}
    assert got["realtime 100 Hz missed deadlines"] == (0, True)
    assert got["realtime 100 Hz p99 latency [ms]"] == (1.9, True)
    assert got["realtime 100 Hz max latency [ms]"] == (6.0, False)
    assert got["realtime 100 Hz chain CPU [% of a core]"] == (29.0, True)  # planner, router, total left out
    assert got["realtime 250 Hz missed deadlines"] == (2, False)
    assert got["realtime 500 Hz x 4 missed [%]"] == (0.5, True)
    assert got["realtime 1000 Hz x 1 missed [%]"] == (0.33, True)
    assert got["lockstep 4x5 speed-up over real time"] == (8.5, True)
    assert got["lockstep 4x5 vs minimal chain"] == (1.6, False)
    assert got["JointLayout.encode batch 1 [us]"] == (None, None)  # not measured in this report


def test_helpers_without_figures():
    assert chain_cpu_percent({}) is None
    assert chain_cpu_percent({"cpu_percent": {"router": 3.0, "total": 3.0}}) is None
    assert missed_percent({"missed": 0}) is None


def test_targets_carry_the_host_steal_of_their_section():
    report = {
        "machine": {"cores": 2, "sections": {"realtime": {"steal_percent": 21.4}, "lockstep": {"steal_percent": 0.1}}},
        "realtime": [realtime_row(100, 4, 6000, 900)],
        "lockstep": [{"segments": 4, "n": 5, "speedup": 5.6, "vs_minimal": 2.8}],
    }
    rows = {t["target"]: t for t in targets(report)}
    assert rows["realtime 100 Hz missed deadlines"]["host_steal_percent"] == 21.4
    assert rows["lockstep 4x5 speed-up over real time"]["host_steal_percent"] == 0.1
    assert rows["JointLayout.encode batch 1 [us]"]["host_steal_percent"] is None  # math has no wall-time deadline
    text = table({"machine": report["machine"], "targets": list(rows.values())})
    line = next(x for x in text.splitlines() if "realtime 100 Hz missed deadlines" in x)
    assert "host steal 21.4 %" in line
    assert "host steal" not in next(x for x in text.splitlines() if "lockstep 4x5 speed-up" in x)
    assert "core speed" not in text  # no section timed the core


def test_the_table_gives_the_core_speed_of_each_section_that_timed_it():
    speed = {"p50": 131.0, "min": 128.0, "max": 259.0, "n": 60}
    machine = {"cores": 2, "sections": {"math": {"steal_percent": 0.0, "speed_ns_per_op": None},
                                        "realtime": {"steal_percent": 0.0, "speed_ns_per_op": speed}}}
    line = next(x for x in table({"machine": machine}).splitlines() if x.startswith("core speed"))
    assert line == ("core speed per section (the host may slow a core without steal): "
                    "realtime: a Python loop at 131 ns/iteration (p50; 128-259 over 60 probes)")


def test_a_realtime_row_prints_its_minimal_chain_baseline():
    base = {"ticks": 6000, "missed": 3, "latency_ms": {"p50": 1.2, "p99": 1.8, "max": 2.5}, "cpu_percent": 28.0}
    row = realtime_row(100, 4, 6000, 0, seconds=60.0, latency_over_rtt=9.0,
                       latency_ms={"p50": 3.0, "p99": 4.5, "max": 6.7},
                       cpu_percent={"sim": 20.0, "encoder/0": 10.0, "controller/0": 12.0, "trajectory": 8.0,
                                    "router": 1.0, "total": 51.0},
                       minimal_chain_same_messages=base, chain_cpu_vs_minimal=1.79)
    text = table({"realtime": [row, realtime_row(500, 4, 15000, 300, seconds=30.0, latency_over_rtt=None,
                                                 latency_ms={"p50": 3.0, "p99": 11.0, "max": 59.0},
                                                 cpu_percent={"total": 196.0})]})
    lines = [x for x in text.splitlines() if "minimal chain (same messages" in x]
    assert len(lines) == 1, text  # the row without a baseline prints none
    assert "100 Hz x 4" in lines[0] and "missed 3" in lines[0] and "1.20 / 1.80 / 2.50" in lines[0]
    assert "CPU 28.00 %" in lines[0] and "the chain's CPU 50.00 % = x 1.79" in lines[0]


def test_the_demo_section_judges_the_chain_and_the_observers_budgets(capsys):
    report = {"machine": {"cores": 2, "sections": {"demo": {"steal_percent": 3.5}}},
              "demo": {"ok": True, "ticks": 600, "missed": 0, "steal_percent": 3.5, "load_avg_1min": [1.0, 2.0],
                       "cpu": {"window_s": 5.5, "chain": 33.0, "observers": 26.5, "budget": {"chain": 35.0, "observers": 25.0},
                               "percent": {"sim": 13.0, "controller/0": 20.0, "logger": 12.0, "demo": 11.0,
                                           "router": 2.5, "planner": 1.0, "total": 59.5}}}}
    got = {t["target"]: t for t in targets(report)}
    assert (got["demo chain CPU [% of a core]"]["value"], got["demo chain CPU [% of a core]"]["met"]) == (33.0, True)
    observers = got["demo observers CPU [% of a core]"]
    assert (observers["value"], observers["met"], observers["host_steal_percent"]) == (26.5, False, 3.5)
    text = table(report)
    assert "demo (realtime, logger included, 600 ticks, missed 0): CPU % of one core over the move: chain 33" in text
    failed = {t["target"]: t for t in targets({"demo": {"error": "Traceback ..."}})}
    assert failed["demo observers CPU [% of a core]"]["met"] is None  # a failed section is not measured
